"""dbenet_core.trajectory (stamped poses, interpolation, TUM / KITTI files) and dbenet_core.bag_poses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dbenet_core.bag_poses import read_bag_poses
from dbenet_core.datasets.kitti import KittiError
from dbenet_core.geometry import make_transform, transform_errors
from dbenet_core.trajectory import Trajectory, TrajectoryError, read_trajectory, write_kitti, write_tum
from msg_tools.bags import BagWriter
from msg_tools.poses import odometry, pose_stamped, tf_message, transform_stamped

STAMP_NS = 1_663_929_585_478_487_730


def pose(t: float) -> np.ndarray:
    """A curved drive: T_world_sensor at ``t`` seconds."""
    rotation = Rotation.from_rotvec([0.0, 0.05 * t, 0.4 * t]).as_matrix()
    return make_transform(rotation, (8.0 * np.sin(0.4 * t), 8.0 * (1 - np.cos(0.4 * t)), 0.1 * t))


def drive(times: np.ndarray) -> Trajectory:
    return Trajectory(STAMP_NS + np.round(times * 1e9).astype(np.int64), [pose(t) for t in times])


def test_tum_and_kitti_files_round_trip(tmp_path: Path) -> None:
    trajectory = drive(np.arange(5) * 0.1)
    write_tum(tmp_path / "tum.txt", trajectory)
    write_kitti(tmp_path / "kitti.txt", trajectory)
    tum, kitti = read_trajectory(tmp_path / "tum.txt"), read_trajectory(tmp_path / "kitti.txt")
    np.testing.assert_array_equal(tum.stamps_ns, trajectory.stamps_ns)
    np.testing.assert_allclose(tum.poses, trajectory.poses, atol=1e-8)
    assert tum.source == "TUM file tum.txt" and kitti.source == "KITTI file kitti.txt"
    assert kitti.stamps_ns is None
    np.testing.assert_array_equal(kitti.poses, trajectory.poses)


def test_poses_are_kept_in_stamp_order_and_a_repeated_stamp_keeps_its_first_pose() -> None:
    trajectory = Trajectory([30, 10, 20, 10], [pose(3.0), pose(1.0), pose(2.0), pose(9.0)])
    assert trajectory.stamps_ns.tolist() == [10, 20, 30]
    np.testing.assert_array_equal(trajectory.poses, [pose(1.0), pose(2.0), pose(3.0)])


def test_at_interpolates_between_poses_and_refuses_stamps_outside() -> None:
    """Poses at 20 Hz, 37 ms out of phase with 10 Hz stamps: interpolated to < 1 mm and 0.01 deg."""
    trajectory = drive(np.arange(0.0, 3.0, 0.05) + 0.037)
    times = np.arange(0.1, 2.9, 0.1)
    for estimate, t in zip(trajectory.at(STAMP_NS + np.round(times * 1e9).astype(np.int64)), times):
        rotation_error, translation_error = transform_errors(estimate, pose(t))
        assert translation_error < 1e-3 and rotation_error < 0.01, (t, translation_error, rotation_error)
    np.testing.assert_array_equal(trajectory.at(trajectory.stamps_ns[:3]), trajectory.poses[:3])
    outside = np.array([STAMP_NS, STAMP_NS + 10**8])
    assert trajectory.covers(outside).tolist() == [False, True]
    with pytest.raises(TrajectoryError, match="has no pose at 1 of 2 stamps"):
        trajectory.at(outside)


def test_a_tolerance_and_a_largest_gap_choose_which_stamps_have_a_pose() -> None:
    trajectory = Trajectory([0, 10**9], [pose(0.0), pose(1.0)])
    stamps = np.array([-10**6, 5 * 10**8, 10**9 + 10**6])
    assert trajectory.covers(stamps).tolist() == [False, True, False]
    assert trajectory.covers(stamps, tolerance_ns=10**6, max_gap_ns=5 * 10**8).tolist() == [True, False, True]
    np.testing.assert_array_equal(trajectory.at(stamps[[0, 2]], tolerance_ns=10**6), trajectory.poses)


def test_a_trajectory_without_stamps_has_no_pose_at_a_time(tmp_path: Path) -> None:
    with pytest.raises(TrajectoryError, match="no stamps"):
        Trajectory(None, [pose(0.0)], "KITTI file poses.txt").at(np.array([0]))
    with pytest.raises(TrajectoryError, match="no stamps"):
        write_tum(tmp_path / "tum.txt", Trajectory(None, [pose(0.0)]))


@pytest.mark.parametrize(
    "text, error, message",
    [
        ("", TrajectoryError, "no poses"),
        ("# t x y z qx qy qz qw\n1 2 3\n", TrajectoryError, "poses.txt:2: expected TUM rows"),
        ("1 0 0 0 0 0 0 1\n2 0 0 0 0 0 1\n", TrajectoryError, "poses.txt:2: expected 8 values"),
        ("1 0 0 x 0 0 0 1\n", TrajectoryError, "not a list of numbers"),
        ("1 0 0 0 0 0 0 0\n", TrajectoryError, "zero norm"),
        ("1 0 0 nan 0 0 0 1\n", TrajectoryError, "NaN or Inf"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0\n", KittiError, "poses.txt:2: expected 12 values"),
    ],
)
def test_a_bad_pose_file_is_refused_with_the_line_and_the_problem(tmp_path: Path, text: str, error: type,
                                                                 message: str) -> None:
    (tmp_path / "poses.txt").write_text(text)
    with pytest.raises(error, match=message):
        read_trajectory(tmp_path / "poses.txt")
    with pytest.raises(TrajectoryError, match="cannot read the pose file"):
        read_trajectory(tmp_path / "missing.txt")


def test_bag_poses_of_a_topic_and_of_a_tf_frame_moved_along_tf_static(tmp_path: Path) -> None:
    T_base_velo = make_transform(Rotation.from_rotvec([0.0, 0.0, 0.5]).as_matrix(), (0.8, 0.0, 1.7))
    bag = tmp_path / "poses"
    with BagWriter(bag) as writer:
        store = writer.typestore
        static = transform_stamped(T_base_velo, stamp_ns=0, frame_id="base_link", child_frame_id="velo", flavour=store)
        writer.write("/tf_static", tf_message([static], flavour=store), 0)
        for index in range(3):
            stamp = STAMP_NS + index * 10**8
            T = pose(0.1 * index)
            base = transform_stamped(T, stamp_ns=stamp, frame_id="world", child_frame_id="base_link", flavour=store)
            writer.write("/tf", tf_message([base], flavour=store), stamp)
            writer.write("/odom", odometry(T, np.zeros((6, 6)), stamp_ns=stamp, frame_id="world",
                                           child_frame_id="base_link", flavour=store), stamp)
            writer.write("/pose", pose_stamped(T, stamp_ns=stamp, frame_id="world", flavour=store), stamp)
    expected = np.array([pose(0.1 * index) for index in range(3)])
    tf = read_bag_poses(bag, "/tf", "base_link", to_frame="velo")
    assert tf.source == "bag /tf world -> base_link" and tf.stamps_ns[0] == STAMP_NS
    np.testing.assert_allclose(tf.poses, expected @ T_base_velo, atol=1e-12)
    np.testing.assert_allclose(read_bag_poses(bag, "/odom", "velo", to_frame="velo").poses, expected @ T_base_velo,
                               atol=1e-12)
    from_topic = read_bag_poses(bag, "/pose", "velo")
    np.testing.assert_allclose(from_topic.poses, expected, atol=1e-12)
    assert tf.world == from_topic.world == "world" and from_topic.source == "bag topic /pose"
    with pytest.raises(TrajectoryError, match="no /tf transform has the child frame 'odom'; child frames: base_link"):
        read_bag_poses(bag, "/tf", "odom")
    with pytest.raises(TrajectoryError, match="no /tf_static chain from 'velo' to the clouds' frame 'camera'"):
        read_bag_poses(bag, "/pose", "velo", to_frame="camera")
