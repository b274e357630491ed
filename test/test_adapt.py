"""``dbenet adapt`` on tiny synthetic bags: a real adaptation (a few steps) and every bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dbenet_core.cli import main as dbenet
from dbenet_core.config import DescriptorConfig
from dbenet_core.presets import preset
from dbenet_core.registration import register
from dbenet_core.synthetic import generate_drive
from dbenet_core.training.adapt_report import compare
from dbenet_core.training.adapt_inputs import poses_at_scans, read_pose_file, read_pose_topic, read_scans
from msg_tools.bags import BagWriter
from msg_tools.messages import jazzy_typestore
from msg_tools.pointcloud2 import encode_pointcloud2
from msg_tools.poses import pose_stamped
from msg_tools.quaternions import rotation_to_quaternion

# A sparse 16-beam sensor, 2 m between scans: about 4,000 points a scan keep registration fast.
SENSOR = {"num_beams": 16, "elevation_max_deg": 15.0, "elevation_min_deg": -15.0, "azimuth_resolution_deg": 1.0,
          "rate_hz": 5.0, "sensor_height": 1.0, "max_range": 60.0}
FAST = ["--steps", "2", "--crop-voxels", "300", "--max-distance", "6", "--threads", "1", "--no-progress"]
START_NS = 10**9


def write_bag(path: Path, scans: list[np.ndarray], poses: np.ndarray | None = None, pose_offset_s: float = 0.0,
              clouds: bool = True) -> Path:
    """Scans on /points (frame lidar) at 0.2 s steps; poses on /pose (PoseStamped) shifted by ``pose_offset_s``."""
    store = jazzy_typestore()
    with BagWriter(path) as bag:
        for index, scan in enumerate(scans):
            stamp = START_NS + index * 200_000_000
            if clouds:
                bag.write("/points", encode_pointcloud2(scan[:, :3], stamp_ns=stamp, frame_id="lidar", flavour=store),
                          stamp)
            if poses is not None:
                pose_stamp = stamp + round(pose_offset_s * 1e9)
                bag.write("/pose", pose_stamped(poses[index], stamp_ns=pose_stamp, frame_id="world", flavour=store),
                          pose_stamp)
    return path


@pytest.fixture(scope="module")
def drive():
    return generate_drive(num_scans=10, seed=3, **SENSOR)


@pytest.fixture(scope="module")
def adapted(drive, tmp_path_factory):
    """One adaptation of the drive bag: (exit code, output folder, work folder parent)."""
    root = tmp_path_factory.mktemp("adapt")
    bag = write_bag(root / "drive", drive.scans)
    code = dbenet(["adapt", str(bag), "--out", str(root / "adapted"), *FAST])
    return code, root / "adapted", root


def test_adapt_writes_a_model_that_register_loads(adapted, drive):
    code, out, root = adapted
    assert code in (0, 1)
    assert sorted(p.name for p in out.iterdir()) == ["curves.png", "model.json", "model.safetensors", "report.json",
                                                     "report.md"]
    assert [p.name for p in root.iterdir() if p.name.startswith(".")] == []
    config = preset("outdoor").replace(descriptor=DescriptorConfig(model=str(out / "model.safetensors"), threads=1))
    truth = np.linalg.inv(drive.poses[0]) @ drive.poses[1]
    result = register(drive.scans[1][:, :3], drive.scans[0][:, :3], config, prior=truth)
    assert result.num_correspondences > 0 and np.isfinite(result.transformation).all()


def test_adapt_report_and_provenance(adapted):
    code, out, root = adapted
    report = json.loads((out / "report.json").read_text())
    for part in ("before", "after"):
        assert set(report[part]) >= {"inlier_ratio", "success", "ate_m", "registrations", "odometry_scans", "odometry_accepted"}
        assert report[part]["registrations"] > 0
    assert report["pairs"]["training"] >= 4 and report["pairs"]["held_out"] >= 1
    assert report["training"]["steps"] == 2
    assert report["verdict"] in ("improved", "unchanged", "worse")
    assert (code == 1) == bool(report["dropped"]) == (report["verdict"] == "worse")
    assert (report["recommended_model"] == "model.safetensors") == (report["verdict"] == "improved")
    assert "before" in (out / "report.md").read_text()
    provenance = json.loads((out / "model.json").read_text())["provenance"]
    assert provenance["bag"]["name"] == "drive" and len(provenance["bag"]["sha256"]) == 64
    assert provenance["topic"] == "/points" and provenance["steps"] == 2
    assert provenance["pairs"] == {"training": report["pairs"]["training"], "held_out": report["pairs"]["held_out"]}
    assert str(root) not in (out / "model.json").read_text()


def test_pose_sources_give_the_trajectory_at_the_scans(tmp_path, drive):
    bag = write_bag(tmp_path / "posed", drive.scans, drive.poses)
    scans = read_scans(bag, None, voxel_size=0.3, max_scans=300, min_scans=10)
    kitti, tum = tmp_path / "kitti.txt", tmp_path / "tum.txt"
    np.savetxt(kitti, drive.poses[:, :3, :].reshape(len(drive.poses), 12))
    np.savetxt(tum, [[stamp, *pose[:3, 3], *rotation_to_quaternion(pose[:3, :3])]
                     for stamp, pose in zip(scans.stamps, drive.poses)])
    for trajectory in (read_pose_topic(bag, "/pose", scans.frame_id), read_pose_file(kitti), read_pose_file(tum)):
        indices, poses = poses_at_scans(trajectory, scans)
        assert indices.tolist() == list(range(10))
        np.testing.assert_allclose(poses, drive.poses, atol=1e-6)


def test_verdict_flags_any_kept_out_drop():
    before = {"inlier_ratio": 0.10, "success": 0.5, "ate_m": 1.0}
    assert compare(before, {"inlier_ratio": 0.101, "success": 0.5, "ate_m": 1.01}) == ("unchanged", [])
    assert compare(before, {"inlier_ratio": 0.12, "success": 0.5, "ate_m": 0.9}) == ("improved", [])
    assert compare(before, {"inlier_ratio": 0.12, "success": 0.45, "ate_m": 0.9}) == ("worse", ["success"])
    assert compare(before, {"inlier_ratio": 0.09, "success": 0.6, "ate_m": 1.2}) == ("worse", ["inlier_ratio", "ate_m"])


def _refused(tmp_path: Path, bag: Path, *extra: str, capsys) -> str:
    out = tmp_path / "out"
    assert dbenet(["adapt", str(bag), "--out", str(out), *FAST, *extra]) == 2
    assert not out.exists() and [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    return capsys.readouterr().err


def test_no_pointcloud_topic(tmp_path, drive, capsys):
    bag = write_bag(tmp_path / "poses_only", drive.scans, drive.poses, clouds=False)
    assert "no sensor_msgs/PointCloud2 topic" in _refused(tmp_path, bag, capsys=capsys)


def test_too_few_scans(tmp_path, drive, capsys):
    bag = write_bag(tmp_path / "short", drive.scans[:4])
    assert "4 usable clouds" in _refused(tmp_path, bag, capsys=capsys)


def test_sensor_that_does_not_move(tmp_path, drive, capsys):
    bag = write_bag(tmp_path / "parked", [drive.scans[0]] * 10)
    assert "needs a sensor that moves" in _refused(tmp_path, bag, capsys=capsys)


def test_pose_topic_without_overlap_in_time(tmp_path, drive, capsys):
    bag = write_bag(tmp_path / "late_poses", drive.scans, drive.poses, pose_offset_s=1000.0)
    assert "no overlap in time" in _refused(tmp_path, bag, "--pose-topic", "/pose", capsys=capsys)


def test_trajectory_failing_its_checks(tmp_path, drive, capsys):
    wrong = drive.poses.copy()
    wrong[:, :3, 3] = drive.poses[:, :3, 3] * 1.5
    poses = tmp_path / "poses.txt"
    np.savetxt(poses, wrong[:, :3, :].reshape(len(wrong), 12))
    bag = write_bag(tmp_path / "drive", drive.scans)
    error = _refused(tmp_path, bag, "--poses", str(poses), capsys=capsys)
    assert "fails its checks almost everywhere" in error and "candidate pairs survived" in error


def test_no_progress_silences_every_bar(tmp_path, drive, capsys):
    """``--no-progress`` reaches the bag reader, the pseudo poses and the pair checks."""
    bag = write_bag(tmp_path / "parked", [drive.scans[0]] * 10)
    error = _refused(tmp_path, bag, capsys=capsys)
    assert "read bag" not in error and "pseudo poses" not in error
    wrong = drive.poses.copy()
    wrong[:, :3, 3] *= 1.5
    poses = tmp_path / "poses.txt"
    np.savetxt(poses, wrong[:, :3, :].reshape(len(wrong), 12))
    error = _refused(tmp_path, write_bag(tmp_path / "drive", drive.scans), "--poses", str(poses), capsys=capsys)
    assert "check pairs" not in error and len(error.strip().splitlines()) == 1


def test_sigterm_prints_one_line_and_keeps_the_work_folder(tmp_path, monkeypatch, capsys):
    import os
    import signal
    import time

    from dbenet_core.training import adapt as adapt_module

    def terminated(config):
        work = adapt_module._work_dir(Path(config.out))
        work.mkdir(parents=True)
        (work / "pseudo_poses.json").write_text("{}")
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)
        raise AssertionError("SIGTERM did not stop the run")

    class Unhandled(Exception):
        pass

    def handler(*_):
        raise Unhandled("dbenet adapt left SIGTERM to the caller's handler")

    monkeypatch.setattr(adapt_module, "adapt", terminated)
    previous = signal.signal(signal.SIGTERM, handler)  # instead of the default, which would end pytest
    try:
        code = dbenet(["adapt", str(tmp_path / "bag"), "--out", str(tmp_path / "out"), "--no-progress"])
    finally:
        restored = signal.signal(signal.SIGTERM, previous)
    error = capsys.readouterr().err.strip()
    assert code == adapt_module.EXIT_TERMINATED and len(error.splitlines()) == 1
    assert "stopped" in error and ".out.adapt-work" in error and "--resume" in error
    assert restored is handler


def test_pseudo_poses_are_reused_on_resume_only_under_the_same_key(tmp_path, monkeypatch):
    from dbenet_core.training import adapt as adapt_module
    from dbenet_core.training.adapt import AdaptConfig
    from dbenet_core.training.pseudo_poses import CheckedPair, PairSummary, PseudoTrajectory

    calls = []
    trajectory = PseudoTrajectory(np.arange(3), np.stack([np.eye(4)] * 3), np.zeros(3, dtype=int), "given")
    pairs = [CheckedPair(0, 2, np.eye(4), 3.0, 0.5, False), CheckedPair(1, 2, np.eye(4), 2.0, 0.6, True)]
    summary = PairSummary(candidates=4, rejected_registration=2, training=1, held_out=1, rejections={"ransac": 2})
    monkeypatch.setattr(adapt_module, "_trajectory", lambda *args: calls.append("trajectory") or trajectory)
    monkeypatch.setattr(adapt_module, "_checked_pairs", lambda *args: calls.append("pairs") or (pairs, summary))
    work = tmp_path / "work"
    work.mkdir()

    def run(resume: bool, key: str):
        config = AdaptConfig(bag=tmp_path / "bag", out=tmp_path / "out", resume=resume)
        return adapt_module.pseudo_ground_truth(config, work, None, np.zeros(3, dtype=bool), None, "outdoor", key)

    run(False, "a")
    assert calls == ["trajectory", "pairs"]
    again_trajectory, again_pairs, again_summary = run(True, "a")
    assert calls == ["trajectory", "pairs"] and again_summary == summary
    assert np.array_equal(again_trajectory.poses, trajectory.poses) and again_trajectory.source == "given"
    assert [(p.source, p.target, p.held_out) for p in again_pairs] == [(0, 2, False), (1, 2, True)]
    run(True, "another bag or config")
    assert calls == ["trajectory", "pairs"] * 2
