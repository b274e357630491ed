"""docs/ROS.md's parameter tables against the node's parameters (dbenet_ros.params.PARAMETERS):
every parameter has one row, every row names a parameter, and where a table has a "default"
column it says the code's default (outdoor preset), so the doc cannot drift from the code."""

from __future__ import annotations

import ast
import math
import re
from pathlib import Path

from dbenet_ros.params import DEFAULT_PRESET, PARAMETERS, PRESET_PARAMETER, parameter_defaults

ROS_MD = Path(__file__).resolve().parents[1] / "docs" / "ROS.md"
# Node parameters that are not PARAMETERS' fields: the preset itself, and ROS's own.
OTHER_PARAMETERS = {PRESET_PARAMETER.name: DEFAULT_PRESET, "use_sim_time": False}
ROW = re.compile(r"^\| `([\w.]+)` \|(.*)\|\s*$")


def parameter_rows() -> list[tuple[str, dict[str, str]]]:
    """(name, {column: cell}) of each row of the tables whose header starts with ``| name |``."""
    rows, header = [], None
    for line in ROS_MD.read_text().splitlines():
        if line.startswith("| name |"):
            header = [cell.strip() for cell in line.strip().strip("|").split("|")]
        elif header and (match := ROW.match(line)):
            cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
            rows.append((match.group(1), dict(zip(header, cells))))
        elif not line.startswith("|"):
            header = None
    return rows


def documented_value(cell: str):
    """A table cell as a value: true / false, a number, a list, "" (the empty string), else the text."""
    if cell in ("true", "false"):
        return cell == "true"
    if cell == '""':
        return ""
    try:
        return ast.literal_eval(cell) if cell.startswith("[") else float(cell)
    except (ValueError, SyntaxError):
        return cell


def test_every_parameter_has_one_row_and_every_row_is_a_parameter():
    names = [name for name, _ in parameter_rows()]
    assert sorted(set(PARAMETERS) - set(names)) == [], "parameters without a row in docs/ROS.md"
    assert sorted(set(names) - set(PARAMETERS) - set(OTHER_PARAMETERS)) == [], "rows in docs/ROS.md that are no parameter"
    assert len(names) == len(set(names)), "a parameter documented twice"


def test_the_documented_defaults_are_the_codes():
    """A "default" column holds the default preset's value, "indoor" / "outdoor" columns each
    preset's (cells such as "0.7 x voxel" are checked against the preset's voxel)."""
    columns = {"default": DEFAULT_PRESET, "indoor": "indoor", "outdoor": "outdoor"}
    defaults = {preset: {**parameter_defaults(preset), **OTHER_PARAMETERS} for preset in set(columns.values())}
    wrong = {}
    for name, cells in parameter_rows():
        if name == PRESET_PARAMETER.name:  # its row names the presets, it has no per-preset value
            continue
        for column in set(columns) & set(cells):
            actual = defaults[columns[column]][name]
            if not same_value(cells[column], actual, defaults[columns[column]]["voxel_size"]):
                wrong[f"{name} ({column})"] = (cells[column], actual)
    assert wrong == {}, f"docs/ROS.md against the code's defaults: {wrong}"


def same_value(cell: str, actual, voxel: float) -> bool:
    """Whether a table cell says ``actual``; "F x voxel" means F times the preset's ``voxel``; a
    remark in parentheses after the value (the shipped YAML's) is not the default."""
    cell = re.sub(r" \(.*\)$", "", cell)
    if (scaled := re.fullmatch(r"([\d.]+) x voxel", cell)) is not None:
        return math.isclose(float(scaled.group(1)) * voxel, float(actual))
    documented = documented_value(cell)
    if isinstance(documented, float) and not isinstance(actual, (bool, str)):
        return math.isclose(documented, float(actual))
    return documented == actual
