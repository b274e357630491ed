"""launch/register.launch.py read as source (the launch packages are not installed here): its
arguments are the ones docs/ROS.md lists, each one is used, and what it sets exists on the node."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import yaml

from dbenet_ros.params import PARAMETERS

REPO = Path(__file__).resolve().parents[1]
LAUNCH = REPO / "launch" / "register.launch.py"
NODE_TOPICS = {"points", "source_points", "target_points"}  # the node's input topics (docs/ROS.md, Topics)
STANDARD_PARAMETERS = {"use_sim_time"}


def _calls(tree: ast.AST, name: str) -> list[ast.Call]:
    return [node for node in ast.walk(tree) if isinstance(node, ast.Call)
            and getattr(node.func, "id", getattr(node.func, "attr", None)) == name]


def _first_string(call: ast.Call) -> str:
    return ast.literal_eval(call.args[0])


def _launch_tree() -> ast.Module:
    return ast.parse(LAUNCH.read_text(), str(LAUNCH))


def _documented_arguments() -> set[str]:
    """The launch arguments the ROS.md paragraph on launch/register.launch.py names."""
    text = " ".join((REPO / "docs" / "ROS.md").read_text().split())
    match = re.search(r"`launch/register\.launch\.py` loads it \(`(\w+):=` to use another\) and takes (.+?) as launch arguments",
                      text)
    assert match, "docs/ROS.md no longer describes the launch file's arguments in the expected sentence"
    return {match.group(1), *re.findall(r"`(\w+)`", match.group(2))}


def test_the_launch_arguments_are_the_documented_ones_and_each_is_used():
    tree = _launch_tree()
    declared = [_first_string(call) for call in _calls(tree, "DeclareLaunchArgument")]
    used = {_first_string(call) for call in _calls(tree, "LaunchConfiguration")}
    assert len(declared) == len(set(declared)), f"an argument is declared twice: {declared}"
    assert set(declared) == _documented_arguments()
    assert used == set(declared), f"declared but unused: {set(declared) - used}; used but undeclared: {used - set(declared)}"


def test_what_the_launch_file_sets_exists_on_the_node():
    tree = _launch_tree()
    (node,) = _calls(tree, "Node")
    keywords = {keyword.arg: keyword.value for keyword in node.keywords}
    assert ast.literal_eval(keywords["executable"]) == "register_node"
    parameter_keys = {ast.literal_eval(key) for item in keywords["parameters"].elts if isinstance(item, ast.Dict)
                      for key in item.keys}
    assert parameter_keys and parameter_keys <= set(PARAMETERS) | STANDARD_PARAMETERS
    remapped = {ast.literal_eval(pair.elts[0]) for pair in keywords["remappings"].elts}
    assert remapped == NODE_TOPICS
    name = ast.literal_eval(keywords["name"])
    shipped = yaml.safe_load((REPO / "config" / "register_node.yaml").read_text())
    assert list(shipped) == [name], "the default params_file must address the launched node by its name"
    default = next(call for call in _calls(tree, "DeclareLaunchArgument") if _first_string(call) == "params_file")
    assert "register_node.yaml" in ast.unparse(default)


def test_the_shipped_params_file_sets_only_what_differs_from_the_code():
    """A value the YAML restates drifts from the code's default unnoticed, and a ``mode`` in it would
    fight the launch file's ``mode`` argument: the file keeps the preset's name and real overrides."""
    from dbenet_ros.params import parameter_defaults

    values = yaml.safe_load((REPO / "config" / "register_node.yaml").read_text())["dbenet_register"]["ros__parameters"]
    defaults = parameter_defaults(values.get("preset", "outdoor"))
    restated = sorted(name for name, value in values.items() if name in defaults and defaults[name] == value)
    assert restated == [], f"config/register_node.yaml restates code defaults: {restated}"
    assert "mode" not in values, "the launch file's mode argument sets the mode"
