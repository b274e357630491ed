"""replay: offline odometry over bags written by kitti2bag (real KITTI scans and a synthetic drive)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from bag_helpers import write_drive_bag
from dbenet_core.datasets.kitti import KittiSequence, read_poses
from dbenet_core.geometry import transform_errors
from dbenet_core.synthetic import generate_drive, write_kitti_sequence
from dbenet_ros.kitti2bag import convert
from dbenet_ros.replay import main as replay_main
from msg_tools.bags import BagCloud, MalformedCloud, iter_messages, iter_pointclouds
from msg_tools.messages import stamp_ns_of
from msg_tools.poses import pose_to_matrix

KITTI_00_TIMES = "0.000000e+00\n1.036400e-01\n"
FAST = ["--descriptor", "fpfh", "-p", "voxel_size:=0.5"]
REFINED = ["--descriptor", "fpfh", "-p", "voxel_size:=0.7", "-p", "refine:=point_to_plane"]


def kitti_pair_bag(shared_data: Path, root: Path) -> Path:
    """The two shared KITTI 00 scans as a KITTI sequence folder (times, calib, poses), then a bag."""
    source = shared_data / "kitti" / "seq00_000000_000001"
    sequence_dir = root / "sequences" / "00"
    (sequence_dir / "velodyne").mkdir(parents=True)
    for name in ("000000.bin", "000001.bin"):
        shutil.copyfile(source / name, sequence_dir / "velodyne" / name)
    (sequence_dir / "times.txt").write_text(KITTI_00_TIMES)
    shutil.copyfile(source / "calib_Tr_velo_to_cam.txt", sequence_dir / "calib.txt")
    (root / "poses").mkdir()
    shutil.copyfile(source / "poses_first2.txt", root / "poses" / "00.txt")
    bag = root / "kitti00"
    convert(KittiSequence.from_dir(sequence_dir), bag)
    return bag


def read_icp_reference(path: Path) -> np.ndarray:
    return np.loadtxt(path, comments="#").reshape(4, 4)


def test_replay_of_real_kitti_scans_writes_every_output_and_matches_icp(shared_data: Path, tmp_path: Path) -> None:
    bag = kitti_pair_bag(shared_data, tmp_path / "kitti")
    out = tmp_path / "out"
    assert replay_main([str(bag), "--out", str(out), *REFINED]) == 0

    estimate = read_poses(out / "trajectory_kitti.txt")
    assert len(estimate) == 2 and np.allclose(estimate[0], np.eye(4))
    reference = read_icp_reference(shared_data / "kitti" / "seq00_000000_000001" / "T_velo1_to_velo0_icp.txt")
    rotation_error, translation_error = transform_errors(np.linalg.inv(estimate[0]) @ estimate[1], reference)
    # FPFH + point-to-plane ICP at 0.7 m voxels measured 1.5 cm / 0.0056 deg against the ICP reference (2026-12-17)
    assert translation_error < 0.04 and rotation_error < 0.02, (translation_error, rotation_error)

    tum = np.loadtxt(out / "trajectory_tum.txt")
    assert tum.shape == (2, 8) and tum[1, 0] == pytest.approx(0.10364)
    assert np.allclose(tum[1, 1:4], estimate[1][:3, 3], atol=1e-6)
    assert (out / "trajectory.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["topic"] == "/kitti/velo/pointcloud"
    assert metrics["counts"]["frames"] == 2 and metrics["counts"]["accepted"] == 1
    assert metrics["ground_truth"] == "bag topic /kitti/ground_truth/pose"
    assert metrics["rpe_translation_m"]["count"] == 1 and metrics["rpe_translation_m"]["rmse"] < 0.5
    assert 0 < metrics["latency"]["p50_ms"] <= metrics["latency"]["max_ms"]

    topics = [topic for topic, _, _, _ in iter_messages(out / "bag")]
    assert {name: topics.count(name) for name in set(topics)} == {
        "/odometry": 2, "/tf": 2, "/pose": 1, "/correspondences": 1, "/diagnostics": 2,
    }
    odometry = [msg for topic, _, _, msg in iter_messages(out / "bag", ["/odometry"])]
    assert odometry[1].header.frame_id == "odom" and odometry[1].child_frame_id == "velo_link"
    assert np.diag(odometry[1].pose.covariance.reshape(6, 6)).min() > 0
    tf = [msg for topic, _, _, msg in iter_messages(out / "bag", ["/tf"])]
    assert len(tf) == len(odometry) == len(estimate)
    for message, pose, odometry_message in zip(tf, estimate, odometry):
        (transform,) = message.transforms
        assert (transform.header.frame_id, transform.child_frame_id) == ("odom", "velo_link")
        assert stamp_ns_of(transform.header) == stamp_ns_of(odometry_message.header)
        t, q = transform.transform.translation, transform.transform.rotation
        np.testing.assert_allclose(pose_to_matrix((t.x, t.y, t.z), (q.x, q.y, q.z, q.w)), pose, atol=1e-6)


@pytest.fixture(scope="module")
def synthetic_bag(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """An 8-scan synthetic drive through the KITTI writer and kitti2bag: (bag, sequence folder)."""
    root = tmp_path_factory.mktemp("synthetic_kitti")
    sequence = write_kitti_sequence(generate_drive(num_scans=8, seed=5), root)
    bag = root / "drive"
    convert(sequence, bag)
    return bag, sequence.sequence_dir


def test_replay_selection_and_a_ground_truth_file_agree_with_the_bag_ground_truth(synthetic_bag, tmp_path: Path) -> None:
    bag, sequence_dir = synthetic_bag
    from_bag, from_file = tmp_path / "from_bag", tmp_path / "from_file"
    assert replay_main([str(bag), "--out", str(from_bag), "--every", "2", *FAST]) == 0
    poses_file = sequence_dir.parent.parent / "poses" / "00.txt"
    assert replay_main([str(bag), "--out", str(from_file), "--every", "2", "--gt", str(poses_file),
                        "--calib", str(sequence_dir / "calib.txt"), *FAST]) == 0

    bag_metrics = json.loads((from_bag / "metrics.json").read_text())
    file_metrics = json.loads((from_file / "metrics.json").read_text())
    assert bag_metrics["counts"]["frames"] == 4 and bag_metrics["counts"]["accepted"] == 3
    assert file_metrics["ground_truth"] == "file"
    assert bag_metrics["ate_m"]["rmse"] == pytest.approx(file_metrics["ate_m"]["rmse"], abs=1e-6)
    # measured ATE RMSE 3.7 mm, largest RPE rotation 0.022 deg (2026-12-17)
    assert bag_metrics["ate_m"]["rmse"] < 0.01 and bag_metrics["rpe_rotation_deg"]["max"] < 0.06
    stamps = np.loadtxt(from_bag / "trajectory_tum.txt")[:, 0]
    assert np.allclose(np.diff(stamps), 0.2, atol=1e-6), "every second scan of a 10 Hz drive"


def test_replay_refuses_bad_inputs_with_a_message(synthetic_bag, tmp_path: Path, capsys) -> None:
    bag, _ = synthetic_bag
    assert replay_main([str(tmp_path / "missing"), "--out", str(tmp_path / "a")]) == 2
    assert "bag not found" in capsys.readouterr().err
    assert replay_main([str(bag), "--out", str(tmp_path / "b"), "--topic", "/kitti/ground_truth/pose"]) == 2
    assert "not a PointCloud2 topic" in capsys.readouterr().err
    (tmp_path / "c" / "bag").mkdir(parents=True)
    assert replay_main([str(bag), "--out", str(tmp_path / "c"), *FAST]) == 2
    assert "already exists" in capsys.readouterr().err
    assert replay_main([str(bag), "--out", str(tmp_path / "d"), "--descriptor", "sift"]) == 2
    assert "descriptor" in capsys.readouterr().err
    assert replay_main([str(bag), "--out", str(tmp_path / "e"), "-p", "voxel_size=0.5"]) == 2
    assert "NAME:=VALUE" in capsys.readouterr().err


@pytest.mark.parametrize(("parameter", "named"), [
    ("voxel_size:=abc", "'voxel_size' is 'abc'"),
    ("device:=1", "'device' is 1"),
    ("max_consecutive_rejections:=0", "'max_consecutive_rejections' is 0"),
    ("publish_tf:=maybe", "'publish_tf' is 'maybe'"),
])
def test_replay_refuses_bad_parameter_values_with_exit_2(synthetic_bag, tmp_path: Path, capsys, parameter, named) -> None:
    bag, _ = synthetic_bag
    assert replay_main([str(bag), "--out", str(tmp_path / "out"), "--descriptor", "fpfh", "-p", parameter]) == 2
    err = capsys.readouterr().err
    assert named in err and err.count("\n") == 1, err
    assert not (tmp_path / "out" / "bag").exists()


def test_a_reinitialisation_is_counted_once_not_as_a_rejection(synthetic_bag, tmp_path: Path) -> None:
    """Every registration fails the inlier gate (learned mode: no tracking to fall back on); after 1
    rejection the next scan re-initialises: first, rejected, re-initialised, rejected."""
    bag, _ = synthetic_bag
    out = tmp_path / "out"
    assert replay_main([str(bag), "--out", str(out), "--end", "4", *FAST, "-p", "min_inliers:=100000000",
                        "-p", "max_consecutive_rejections:=1", "-p", "tracking:=learned"]) == 0
    counts = json.loads((out / "metrics.json").read_text())["counts"]
    assert (counts["frames"], counts["accepted"], counts["rejected"], counts["reinitialisations"]) == (4, 0, 2, 1)
    assert len(np.loadtxt(out / "trajectory_tum.txt", ndmin=2)) == 2, "the first and the re-initialised scan"


def test_a_malformed_cloud_is_refused_and_the_replay_goes_on(tmp_path: Path) -> None:
    bag, out = tmp_path / "bag", tmp_path / "out"
    stamps = write_drive_bag(bag, num_scans=4, malformed={2})

    kinds = [type(item) for item in iter_pointclouds(bag, on_error="report")]
    assert kinds == [BagCloud, BagCloud, MalformedCloud, BagCloud]
    assert replay_main([str(bag), "--out", str(out), *FAST, "-p", "publish_markers:=false"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    counts = metrics["counts"]
    assert (counts["frames"], counts["refused"], counts["accepted"], counts["rejected"]) == (4, 1, 2, 0)
    assert counts["refused_reasons"][0].startswith("cloud 2: ") and "data length" in counts["refused_reasons"][0]
    diagnostics = [msg.status[0] for _, _, _, msg in iter_messages(out / "bag", ["/diagnostics"])]
    assert [status.message.startswith("input refused") for status in diagnostics] == [False, False, True, False]
    topics = {topic for topic, _, _, _ in iter_messages(out / "bag")}
    assert "/correspondences" not in topics and "/pose" in topics, "publish_markers:=false is honoured"
    stamps_out = np.loadtxt(out / "trajectory_tum.txt")[:, 0]
    assert np.allclose(stamps_out, np.array(stamps)[[0, 1, 3]] * 1e-9)
