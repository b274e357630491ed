"""KITTI odometry layout (dbenet_core.datasets.kitti) and the kitti2bag converter."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dbenet_core.datasets.kitti import (
    KittiError,
    KittiSequence,
    read_calib,
    read_poses,
    read_times,
    read_velodyne_bin,
    velo_poses_from_camera,
    write_calib,
    write_poses,
    write_sequence,
    write_times,
    write_velodyne_bin,
)
from dbenet_ros.kitti2bag import ODOMETRY_TOPIC, POINTCLOUD_TOPIC, POSE_TOPIC, main
from msg_tools.bags import count_messages, iter_messages, iter_pointclouds
from msg_tools.poses import pose_msg_to_matrix, pose_to_matrix

KITTI_SCANS = "kitti/seq00_000000_000001"


def random_rigid(rng: np.random.Generator, count: int) -> np.ndarray:
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, :3, :3] = Rotation.random(count, random_state=int(rng.integers(2**31))).as_matrix()
    poses[:, :3, 3] = rng.normal(scale=20.0, size=(count, 3))
    return poses


def synthetic_sequence(root: Path, num_scans: int = 3, with_poses: bool = True) -> tuple[KittiSequence, np.ndarray]:
    """A random sequence "07" written under ``root``; returns it loaded and the velodyne poses written."""
    rng = np.random.default_rng(5)
    scans = [rng.normal(scale=10.0, size=(50 + k, 4)).astype(np.float32) for k in range(num_scans)]
    calib = {"P0": np.hstack([np.eye(3), np.zeros((3, 1))]), "Tr": random_rigid(rng, 1)[0]}
    poses = random_rigid(rng, num_scans)
    return write_sequence(root, "07", scans, np.arange(num_scans) * 0.1, calib, poses if with_poses else None), poses


def test_file_formats_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    scan = rng.normal(size=(1000, 4)).astype(np.float32)
    write_velodyne_bin(tmp_path / "a.bin", scan)
    assert (tmp_path / "a.bin").stat().st_size == 16_000
    np.testing.assert_array_equal(read_velodyne_bin(tmp_path / "a.bin"), scan)
    poses = random_rigid(rng, 4)
    write_poses(tmp_path / "poses.txt", poses)
    np.testing.assert_array_equal(read_poses(tmp_path / "poses.txt"), poses)
    calib = {"P0": rng.normal(size=(3, 4)), "Tr": poses[0]}
    write_calib(tmp_path / "calib.txt", calib)
    read = read_calib(tmp_path / "calib.txt")
    np.testing.assert_array_equal(read["P0"][:3], calib["P0"])
    np.testing.assert_array_equal(read["P0"][3], [0, 0, 0, 1])
    np.testing.assert_array_equal(read["Tr"], poses[0])
    times = np.cumsum(rng.uniform(0.09, 0.11, size=5))
    write_times(tmp_path / "times.txt", times)
    np.testing.assert_array_equal(read_times(tmp_path / "times.txt"), times)


@pytest.mark.parametrize(
    ("name", "content", "reader", "problem"),
    [
        ("bad.bin", b"\0" * 15, read_velodyne_bin, "not a multiple of 16"),
        ("missing.bin", None, read_velodyne_bin, "cannot read scan"),
        ("poses.txt", b"1 0 0 0 0 1 0 0 0 0 1\n", read_poses, "poses.txt:1: expected 12 values, found 11"),
        ("poses.txt", b"1 0 0 x 0 1 0 0 0 0 1 0\n", read_poses, "not a list of numbers"),
        ("calib.txt", b"P0: " + b"0 " * 12 + b"\n", read_calib, "no 'Tr'"),
        ("calib.txt", b"no colon here\n", read_calib, "expected 'KEY: 12 values'"),
        ("times.txt", b"0.2\n0.1\n", read_times, "non-decreasing"),
        ("times.txt", b"", read_times, "no times"),
    ],
)
def test_malformed_files_raise_kitti_error(
    tmp_path: Path, name: str, content: bytes | None, reader, problem: str
) -> None:
    if content is not None:
        (tmp_path / name).write_bytes(content)
    with pytest.raises(KittiError, match=problem):
        reader(tmp_path / name)


def test_sequence_written_and_loaded_keeps_velodyne_poses(tmp_path: Path) -> None:
    sequence, poses = synthetic_sequence(tmp_path)
    assert len(sequence) == 3 and sequence.sequence_dir == tmp_path / "sequences" / "07"
    assert (tmp_path / "poses" / "07.txt").is_file()
    assert sequence.scan(2).shape == (52, 4) and sequence.scan(-1).shape == (52, 4)
    for index in range(3):
        np.testing.assert_allclose(sequence.pose_velo(index), poses[index], atol=1e-9)
    np.testing.assert_allclose(sequence.poses_velo, poses, atol=1e-9)
    assert not np.allclose(sequence.poses_camera, poses, atol=1e-3)
    with pytest.raises(KittiError, match="out of range"):
        sequence.scan(3)


def test_sequence_folder_errors(tmp_path: Path) -> None:
    with pytest.raises(KittiError, match="no velodyne/"):
        KittiSequence.from_dir(tmp_path)
    sequence, _ = synthetic_sequence(tmp_path, with_poses=False)
    assert sequence.pose_velo(0) is None and sequence.poses_velo is None
    write_times(sequence.sequence_dir / "times.txt", np.arange(4) * 0.1)
    with pytest.raises(KittiError, match="3 scans but 4 times"):
        KittiSequence.from_dir(sequence.sequence_dir)


@pytest.fixture
def real_kitti_root(shared_data: Path, tmp_path: Path) -> Path:
    """A standard-layout data set (sequence 00, two real scans) built from the shared KITTI files."""
    source = shared_data / KITTI_SCANS
    if not source.is_dir():
        pytest.skip(f"KITTI scans not found at {source}")
    sequence_dir = tmp_path / "dataset" / "sequences" / "00"
    (sequence_dir / "velodyne").mkdir(parents=True)
    for name in ("000000.bin", "000001.bin"):
        shutil.copy(source / name, sequence_dir / "velodyne" / name)
    write_times(sequence_dir / "times.txt", [0.0, 0.103741])
    shutil.copy(source / "calib_Tr_velo_to_cam.txt", sequence_dir / "calib.txt")
    (tmp_path / "dataset" / "poses").mkdir()
    shutil.copy(source / "poses_first2.txt", tmp_path / "dataset" / "poses" / "00.txt")
    return tmp_path / "dataset"


def test_official_poses_give_the_published_relative_velodyne_motion(real_kitti_root: Path, shared_data: Path) -> None:
    sequence = KittiSequence.load(real_kitti_root, "00")
    relative = np.linalg.inv(sequence.pose_velo(0)) @ sequence.pose_velo(1)
    expected = np.loadtxt(shared_data / KITTI_SCANS / "T_velo1_to_velo0.txt", comments="#")
    np.testing.assert_allclose(relative, expected, atol=1e-8)
    np.testing.assert_allclose(velo_poses_from_camera(sequence.poses_camera, sequence.Tr), sequence.poses_velo)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_kitti2bag_real_scans_read_back_bit_identical(real_kitti_root: Path, tmp_path: Path, storage: str) -> None:
    sequence_dir = real_kitti_root / "sequences" / "00"
    bag = tmp_path / f"bag_{storage}"
    assert main([str(sequence_dir), str(bag), "--storage", storage]) == 0
    sequence = KittiSequence.from_dir(sequence_dir)
    clouds = list(iter_pointclouds(bag))
    assert [cloud.stamp_ns for cloud in clouds] == [0, 103_741_000]
    for index, cloud in enumerate(clouds):
        assert (cloud.topic, cloud.frame_id) == (POINTCLOUD_TOPIC, "velo_link")
        assert cloud.cloud.fields.dtype.names == ("x", "y", "z", "i") and cloud.cloud.fields.dtype.itemsize == 16
        stored = np.ascontiguousarray(cloud.cloud.fields).view(np.float32).reshape(-1, 4)
        assert stored.tobytes() == sequence.scan(index).tobytes()
    poses = [message for _, _, _, message in iter_messages(bag, [POSE_TOPIC])]
    for index, pose in enumerate(poses):
        np.testing.assert_allclose(pose_msg_to_matrix(pose.pose), sequence.pose_velo(index), atol=1e-9)
        assert pose.header.frame_id == "world"
    assert count_messages(bag, ODOMETRY_TOPIC) == 2
    ((_, _, _, tf_static),) = iter_messages(bag, ["/tf_static"])
    (calibration,) = tf_static.transforms
    translation, rotation = calibration.transform.translation, calibration.transform.rotation
    T_velo_cam0 = pose_to_matrix(
        (translation.x, translation.y, translation.z), (rotation.x, rotation.y, rotation.z, rotation.w)
    )
    np.testing.assert_allclose(T_velo_cam0 @ sequence.Tr, np.eye(4), atol=1e-6)
    assert (calibration.header.frame_id, calibration.child_frame_id) == ("velo_link", "cam0")


def test_kitti2bag_synthetic_sequence_with_explicit_poses(tmp_path: Path) -> None:
    sequence, poses = synthetic_sequence(tmp_path / "data")
    poses_file = tmp_path / "elsewhere.txt"
    shutil.move(tmp_path / "data" / "poses" / "07.txt", poses_file)
    bag = tmp_path / "bag"
    assert main([str(sequence.sequence_dir), str(bag), "--poses", str(poses_file), "--start-time", "100"]) == 0
    clouds = list(iter_pointclouds(bag, POINTCLOUD_TOPIC))
    assert [cloud.stamp_ns for cloud in clouds] == [100_000_000_000, 100_100_000_000, 100_200_000_000]
    for index, cloud in enumerate(clouds):
        np.testing.assert_array_equal(cloud.cloud.xyz, sequence.scan(index)[:, :3])
        np.testing.assert_array_equal(cloud.cloud.intensity, sequence.scan(index)[:, 3])
    odometry = [message for _, _, _, message in iter_messages(bag, [ODOMETRY_TOPIC])]
    for index, message in enumerate(odometry):
        assert message.child_frame_id == "velo_link"
        np.testing.assert_allclose(pose_msg_to_matrix(message.pose.pose), poses[index], atol=1e-9)


def test_kitti2bag_without_poses_and_with_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sequence, _ = synthetic_sequence(tmp_path / "data", with_poses=False)
    assert main([str(sequence.sequence_dir), str(tmp_path / "bag"), "--storage", "sqlite3"]) == 0
    assert count_messages(tmp_path / "bag", POINTCLOUD_TOPIC) == 3
    assert {topic for topic, *_ in iter_messages(tmp_path / "bag")} == {POINTCLOUD_TOPIC, "/tf_static"}
    assert main([str(tmp_path / "nothing"), str(tmp_path / "bag2")]) == 2
    assert "no velodyne/" in capsys.readouterr().err
    assert main([str(sequence.sequence_dir), str(tmp_path / "bag")]) == 2
    assert "already exists" in capsys.readouterr().err
