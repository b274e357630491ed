"""replay keeps what it processed: damaged bags, signals, --out and --gt checked before the work,
ground truth from PoseStamped / Odometry / a /tf child frame."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bag_helpers import write_drive_bag
from dbenet_core.synthetic import generate_drive, write_kitti_sequence
from dbenet_core.trajectory import Trajectory
from dbenet_ros.ground_truth import ground_truth_at
from dbenet_ros.kitti2bag import POINTCLOUD_TOPIC, POSE_TOPIC, convert
from dbenet_ros.replay import main as replay_main
from dbenet_ros.sequential import SequentialStep
from msg_tools.bags import BagWriter, iter_messages
from msg_tools.poses import pose_msg_to_matrix, tf_message, transform_stamped

FAST = ["--descriptor", "fpfh", "-p", "voxel_size:=0.5", "-p", "publish_markers:=false"]
REPO = Path(__file__).resolve().parents[1]


def assert_outputs_written(out: Path, poses: int) -> dict:
    assert (out / "bag" / "metadata.yaml").is_file(), "the output bag is closed"
    assert len(list(iter_messages(out / "bag", ["/diagnostics"]))) >= 1
    assert (out / "trajectory.png").read_bytes()[:4] == b"\x89PNG"
    assert len(np.loadtxt(out / "trajectory_tum.txt", ndmin=2)) == poses
    return json.loads((out / "metrics.json").read_text())


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_bag_cut_short_is_replayed_up_to_the_cut_and_the_loss_reported(tmp_path: Path, storage: str, capsys) -> None:
    bag = tmp_path / "bag"
    write_drive_bag(bag, 4, storage=storage)
    (file,) = (child for child in bag.iterdir() if child.suffix in (".mcap", ".db3"))
    os.truncate(file, int(file.stat().st_size * 0.6))
    out = tmp_path / "out"
    assert replay_main([str(bag), "--out", str(out), *FAST]) == 0
    metrics = assert_outputs_written(out, poses=2)
    assert metrics["counts"]["frames"] == 2 and metrics["bag_damage"]["skipped"] == 2
    captured = capsys.readouterr()
    assert "2 lost to bag damage" in captured.out and "replay: warning:" in captured.err


def test_gt_shorter_than_the_clouds_is_refused_before_any_work(tmp_path: Path, capsys) -> None:
    bag, out = tmp_path / "bag", tmp_path / "out"
    write_drive_bag(bag, 3)
    poses = tmp_path / "poses.txt"
    poses.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 2)
    assert replay_main([str(bag), "--out", str(out), "--gt", str(poses), *FAST]) == 2
    assert "--gt has 2 poses, the selection reaches cloud 2" in capsys.readouterr().err
    assert not (out / "bag").exists()
    assert replay_main([str(bag), "--out", str(out), "--gt", str(poses), "--end", "2", *FAST]) == 0


def test_out_is_checked_before_any_work_and_never_overwritten_silently(tmp_path: Path, capsys) -> None:
    bag = tmp_path / "bag"
    write_drive_bag(bag, 2)
    a_file = tmp_path / "file.txt"
    a_file.write_text("keep")
    for out, message in [(a_file, "is a file"), (a_file / "sub", "cannot be written")]:
        assert replay_main([str(bag), "--out", str(out), *FAST]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err and err.count("\n") == 1, err
    earlier = tmp_path / "earlier"
    earlier.mkdir()
    (earlier / "metrics.json").write_text("{}")
    (earlier / "notes.txt").write_text("mine")
    assert replay_main([str(bag), "--out", str(earlier), *FAST]) == 2
    assert "--overwrite" in capsys.readouterr().err and (earlier / "metrics.json").read_text() == "{}"
    assert replay_main([str(tmp_path / "missing"), "--out", str(earlier), "--overwrite", *FAST]) == 2
    assert (earlier / "metrics.json").read_text() == "{}", "bad input found before earlier outputs are replaced"
    assert replay_main([str(bag), "--out", str(earlier), "--overwrite", *FAST]) == 0
    assert json.loads((earlier / "metrics.json").read_text())["counts"]["frames"] == 2
    assert (earlier / "notes.txt").read_text() == "mine", "--overwrite replaces only replay's outputs"


def test_a_programming_error_surfaces_with_its_traceback_after_the_outputs_are_written(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 16 item 11: only the InputError family is a refused cloud; a bug (injected here) propagates."""
    bag, out = tmp_path / "bag", tmp_path / "out"
    write_drive_bag(bag, 3)
    process = SequentialStep.process
    calls = []

    def buggy(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise ZeroDivisionError("a bug")
        return process(self, *args, **kwargs)

    monkeypatch.setattr(SequentialStep, "process", buggy)
    with pytest.raises(ZeroDivisionError, match="a bug"):
        replay_main([str(bag), "--out", str(out), *FAST])
    metrics = assert_outputs_written(out, poses=1)
    assert metrics["counts"]["frames"] == 2 and metrics["counts"]["refused"] == 0


@pytest.fixture(scope="module")
def ten_scan_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    bag = tmp_path_factory.mktemp("ten_scans") / "bag"
    write_drive_bag(bag, 10)
    return bag


def test_ctrl_c_mid_run_stops_after_the_cloud_in_progress_and_writes_the_outputs(ten_scan_bag: Path, tmp_path: Path,
                                                                                 capsys, monkeypatch) -> None:
    out = tmp_path / "out"
    handler_before = signal.getsignal(signal.SIGINT)  # not always Python's default: earlier tests start rclpy
    process = SequentialStep.process
    calls = []

    def interrupted_at_the_third_cloud(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 3:  # a real SIGINT while a cloud is in progress (not a timer: replay may finish first)
            os.kill(os.getpid(), signal.SIGINT)
        return process(self, *args, **kwargs)

    monkeypatch.setattr(SequentialStep, "process", interrupted_at_the_third_cloud)
    assert replay_main([str(ten_scan_bag), "--out", str(out), *FAST]) == 130
    assert "stopped: interrupted" in capsys.readouterr().out
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["counts"]["frames"] == 3 and metrics["stopped"].startswith("interrupted")
    assert_outputs_written(out, poses=len(np.loadtxt(out / "trajectory_tum.txt", ndmin=2)))
    assert signal.getsignal(signal.SIGINT) is handler_before, "the handler is restored"


@pytest.fixture(scope="module")
def forty_scan_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Long enough that a signal 1.5 s in lands mid-run (replay takes about 0.1-0.5 s a cloud)."""
    bag = tmp_path_factory.mktemp("forty_scans") / "bag"
    write_drive_bag(bag, 40)
    return bag


def test_sigterm_mid_run_closes_the_bag_and_writes_the_outputs_without_a_traceback(forty_scan_bag: Path,
                                                                                   tmp_path: Path) -> None:
    bag, out, number, code = forty_scan_bag, tmp_path / "out", signal.SIGTERM, 143
    process = subprocess.Popen([sys.executable, "-m", "dbenet_ros.replay", str(bag), "--out", str(out), *FAST],
                               cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.monotonic() + 120
    while not (out / "bag").exists() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(1.5)  # a few clouds into the 40
    process.send_signal(number)
    stdout, stderr = process.communicate(timeout=120)
    assert process.returncode == code, stderr
    assert "Traceback" not in stderr and "stopped: interrupted" in stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert 1 <= metrics["counts"]["frames"] < 40 and metrics["stopped"].startswith("interrupted")
    assert_outputs_written(out, poses=len(np.loadtxt(out / "trajectory_tum.txt", ndmin=2)))


@pytest.fixture(scope="module")
def kitti_bag_with_tf(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A synthetic drive through kitti2bag (PoseStamped + Odometry ground truth of velo_link), and the
    same clouds with the truth only in /tf (world -> base_link) and /tf_static (base_link -> velo_link),
    as the ROS 1 KITTI converters write it (Jazzy typestore, tf2_msgs)."""
    root = tmp_path_factory.mktemp("kitti_tf")
    sequence = write_kitti_sequence(generate_drive(num_scans=3, seed=5), root)
    kitti = root / "kitti"
    convert(sequence, kitti)
    T_base_velo = np.eye(4)
    T_base_velo[:3, 3] = (0.8, 0.0, 1.7)
    T_base_velo[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    with_tf = root / "with_tf"
    static_written = False
    with BagWriter(with_tf) as writer:
        store = writer.typestore
        for topic, _, stamp, msg in iter_messages(kitti, [POINTCLOUD_TOPIC, POSE_TOPIC]):
            if topic == POINTCLOUD_TOPIC:
                writer.write(topic, msg, stamp)
                continue
            if not static_written:
                static = transform_stamped(T_base_velo, stamp_ns=stamp, frame_id="base_link",
                                           child_frame_id="velo_link", flavour=store)
                writer.write("/tf_static", tf_message([static], flavour=store), stamp)
                static_written = True
            T_world_velo = pose_msg_to_matrix(msg.pose)
            base = transform_stamped(T_world_velo @ np.linalg.inv(T_base_velo), stamp_ns=stamp, frame_id="world",
                                     child_frame_id="base_link", flavour=store)
            writer.write("/tf", tf_message([base], flavour=store), stamp)
    return kitti, with_tf


def test_ground_truth_from_posestamped_odometry_and_a_tf_frame_agree(kitti_bag_with_tf, tmp_path: Path) -> None:
    kitti, with_tf = kitti_bag_with_tf
    runs = {
        "pose": [str(kitti)],
        "odometry": [str(kitti), "--gt-topic", "/kitti/ground_truth/odometry"],
        "tf": [str(with_tf), "--gt-frame", "base_link"],
    }
    metrics = {}
    for name, arguments in runs.items():
        assert replay_main([*arguments, "--out", str(tmp_path / name), *FAST]) == 0, name
        metrics[name] = json.loads((tmp_path / name / "metrics.json").read_text())
    assert metrics["tf"]["ground_truth"] == "bag /tf world -> base_link"
    assert metrics["odometry"]["ground_truth"] == "bag topic /kitti/ground_truth/odometry"
    ate = {name: values["ate_m"]["rmse"] for name, values in metrics.items()}
    assert ate["pose"] < 0.3 and ate["odometry"] == pytest.approx(ate["pose"], abs=1e-6)
    assert ate["tf"] == pytest.approx(ate["pose"], abs=1e-6), "base_link truth moved to velo_link through /tf_static"


def test_an_unusable_ground_truth_source_is_refused_before_the_work(kitti_bag_with_tf, tmp_path: Path, capsys) -> None:
    kitti, with_tf = kitti_bag_with_tf
    cases = [
        ([str(kitti), "--gt-topic", "/kitti/velo/pointcloud"], "carries sensor_msgs/msg/PointCloud2"),
        ([str(kitti), "--gt-topic", "/missing"], "no ground-truth topic '/missing'"),
        ([str(with_tf), "--gt-frame", "odom"], "no /tf transform has the child frame 'odom'"),
        ([str(kitti), "--gt-frame", "base_link"], "needs a /tf topic"),
    ]
    for index, (arguments, message) in enumerate(cases):
        out = tmp_path / str(index)
        assert replay_main([*arguments, "--out", str(out), *FAST]) == 2
        assert message in capsys.readouterr().err
        assert not (out / "bag").exists()


def test_ground_truth_is_matched_within_1_ms_and_interpolated_across_at_most_half_a_second() -> None:
    """Replay's matching of the truth to the cloud stamps (the interpolation itself: test_trajectory)."""
    def at_x(x: float) -> np.ndarray:
        T = np.eye(4)
        T[0, 3] = x
        return T

    truth = Trajectory([0, 4 * 10**8, 14 * 10**8], [at_x(0.0), at_x(1.0), at_x(2.0)])
    matched = ground_truth_at(np.array([-10**6, 10**8, 4 * 10**8 + 10**6]), truth)
    np.testing.assert_allclose(matched[:, 0, 3], [0.0, 0.25, 1.0])
    assert ground_truth_at(np.array([-2 * 10**6]), truth) is None, "before the first truth pose"
    assert ground_truth_at(np.array([9 * 10**8]), truth) is None, "truth 1 s apart is not interpolated"
