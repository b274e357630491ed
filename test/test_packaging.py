"""The repository is a real ament_python package: colcon builds it and the ament index finds it."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE_ITEMS = ["setup.py", "setup.cfg", "package.xml", "resource", "dbenet_core", "msg_tools", "dbenet_ros", "launch", "config"]
EXECUTABLES = ["register_node", "replay", "play_bag", "dbenet", "kitti2bag"]


def test_package_xml_declares_ament_python_and_run_dependencies() -> None:
    root = ET.parse(REPO / "package.xml").getroot()
    assert root.get("format") == "3"
    assert root.findtext("name") == "dbenet_ros"
    assert root.find("export/build_type").text == "ament_python"
    run_deps = {e.text for e in root.findall("exec_depend")}
    for dep in ["rclpy", "std_msgs", "sensor_msgs", "geometry_msgs", "nav_msgs", "visualization_msgs",
                "diagnostic_msgs", "tf2_msgs", "python3-numpy", "python3-scipy"]:
        assert dep in run_deps, dep


@pytest.fixture(scope="module")
def colcon_workspace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    colcon = shutil.which("colcon", path=str(Path(sys.executable).parent))
    if colcon is None:
        pytest.skip("colcon is not installed in this environment (pip install colcon-common-extensions)")
    ws = tmp_path_factory.mktemp("colcon_ws")
    src = ws / "src" / "dbenet_ros"
    src.mkdir(parents=True)
    for item in PACKAGE_ITEMS:
        (src / item).symlink_to(REPO / item)
    proc = subprocess.run([colcon, "build", "--base-paths", "src"], cwd=ws, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return ws


def test_colcon_build_installs_executables_and_index_marker(colcon_workspace: Path) -> None:
    prefix = colcon_workspace / "install" / "dbenet_ros"
    for name in EXECUTABLES:
        exe = prefix / "lib" / "dbenet_ros" / name
        assert exe.is_file() and os.access(exe, os.X_OK), exe
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "dbenet_ros").is_file()
    assert (prefix / "share" / "dbenet_ros" / "package.xml").is_file()
    assert (prefix / "share" / "dbenet_ros" / "config" / "register_node.yaml").is_file()
    assert (prefix / "share" / "dbenet_ros" / "launch" / "register.launch.py").is_file()


def test_ament_index_finds_the_package_like_ros2_run(colcon_workspace: Path) -> None:
    """`ros2 run dbenet_ros register_node` resolves get_package_prefix()/lib/dbenet_ros/register_node."""
    script = (
        "from ament_index_python import get_package_prefix; import os; "
        "p = os.path.join(get_package_prefix('dbenet_ros'), 'lib', 'dbenet_ros', 'register_node'); "
        "print(p); assert os.access(p, os.X_OK)"
    )
    cmd = f"source install/setup.bash && {sys.executable} -c \"{script}\""
    proc = subprocess.run(["bash", "-c", cmd], cwd=colcon_workspace, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert Path(proc.stdout.strip()).resolve().is_relative_to(colcon_workspace.resolve())


def test_installed_dbenet_cli_runs(colcon_workspace: Path) -> None:
    exe = colcon_workspace / "install" / "dbenet_ros" / "lib" / "dbenet_ros" / "dbenet"
    proc = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "register" in proc.stdout

pytestmark = pytest.mark.ros  # rclpy over DDS or a colcon build: `pytest -m "not ros"` leaves these out
