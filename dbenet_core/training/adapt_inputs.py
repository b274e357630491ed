"""Inputs of ``dbenet adapt``: the scans of a bag and an optional pose source.

Scans come from one PointCloud2 topic through :mod:`msg_tools.bags` (rosbag2 sqlite3 / mcap, ROS 1),
with header stamps, at most ``max_scans`` of them spread evenly over the bag, each voxel-downsampled
to half the model's voxel to bound memory. Poses (``T_world_sensor``, metres) come from a TUM file
(``t x y z qx qy qz qw``), a KITTI file (12 numbers a line, one line per PointCloud2 message) or a
nav_msgs/Odometry, geometry_msgs/PoseStamped / PoseWithCovarianceStamped or tf2_msgs/TFMessage
topic of the bag (the transform whose child frame is the clouds' frame), read as a
:class:`~dbenet_core.trajectory.Trajectory` and interpolated to the cloud stamps (linear position,
slerp rotation). The poses must be those of the clouds' frame; pairs they
pose wrongly are dropped by the checks of :mod:`dbenet_core.training.pseudo_poses`.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dbenet_core.bag_poses import read_bag_poses
from dbenet_core.errors import InputError
from dbenet_core.pointcloud import voxel_downsample
from dbenet_core.trajectory import Trajectory, read_trajectory
from msg_tools.bags import BagCloud, count_messages, iter_pointclouds, pointcloud_topics


class AdaptInputError(InputError):
    """A bag, topic or pose source that ``dbenet adapt`` cannot learn from."""


@dataclass
class BagScans:
    """Scans of one topic: ``points[i]`` [N_i, 3] float32 in the sensor frame (metres), ``stamps_ns``
    [T] int64 header stamps (ns), ``message_index`` [T] the PointCloud2 message each one is, and the
    clouds' ``frame_id``. ``total_messages`` counts the topic's messages before subsampling."""

    topic: str
    frame_id: str
    points: list[np.ndarray]
    stamps_ns: np.ndarray
    message_index: np.ndarray
    total_messages: int

    @property
    def stamps(self) -> np.ndarray:
        """[T] header stamps in seconds (float64)."""
        return self.stamps_ns * 1e-9


def bag_sha256(path: Path) -> str:
    """SHA-256 over the bag's files (a rosbag2 folder: its files in name order)."""
    path = Path(path)
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    digest = hashlib.sha256()
    for file in files:
        digest.update(file.name.encode())
        with file.open("rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


def _choose_topic(bag: Path, topic: str | None) -> str:
    topics = pointcloud_topics(bag)
    if not topics:
        raise AdaptInputError(f"{bag}: no sensor_msgs/PointCloud2 topic: dbenet adapt learns from point clouds")
    if topic is not None:
        if topic not in topics:
            raise AdaptInputError(f"{bag}: {topic!r} is not a PointCloud2 topic; PointCloud2 topics: {', '.join(topics)}")
        return topic
    if len(topics) > 1:
        raise AdaptInputError(f"{bag}: {len(topics)} PointCloud2 topics ({', '.join(topics)}); choose one with --topic")
    return topics[0]


def read_scans(bag: Path, topic: str | None, voxel_size: float, max_scans: int, min_scans: int,
               progress: bool = True) -> BagScans:
    """Up to ``max_scans`` clouds of ``topic`` (evenly spread), downsampled at ``voxel_size / 2`` metres.

    Raises :class:`AdaptInputError` without a PointCloud2 topic or with fewer than ``min_scans`` clouds."""
    topic = _choose_topic(bag, topic)
    total = count_messages(bag, topic)
    every = max(1, math.ceil(total / max_scans))
    points, stamps, indices, frame_id = [], [], [], ""
    clouds = iter_pointclouds(bag, topic, every=every, on_error="report")
    for position, cloud in enumerate(tqdm(clouds, total=math.ceil(total / every), desc="read bag", unit="scan",
                                               disable=not progress)):
        if not isinstance(cloud, BagCloud) or len(cloud.cloud.xyz) == 0:
            continue
        kept = np.asarray(voxel_downsample(cloud.cloud.xyz, voxel_size / 2).points, dtype=np.float32)
        points.append(kept)
        stamps.append(cloud.stamp_ns)
        indices.append(position * every)
        frame_id = cloud.frame_id
    if len(points) < min_scans:
        raise AdaptInputError(f"{bag}: {len(points)} usable clouds on {topic} ({total} messages); "
                              f"adaptation needs at least {min_scans}")
    order = np.argsort(stamps, kind="stable")
    return BagScans(topic, frame_id, [points[i] for i in order], np.asarray(stamps, dtype=np.int64)[order],
                    np.asarray(indices)[order], total)


def _enough(trajectory: Trajectory) -> Trajectory:
    if len(trajectory) < 2:
        raise AdaptInputError(f"the {trajectory.source} holds {len(trajectory)} poses; at least 2 are needed")
    return trajectory


def read_pose_file(path: Path) -> Trajectory:
    """The trajectory of a TUM or KITTI pose file (:func:`~dbenet_core.trajectory.read_trajectory`),
    of at least 2 poses; raises an InputError."""
    return _enough(read_trajectory(path))


def read_pose_topic(bag: Path, topic: str, frame_id: str) -> Trajectory:
    """The trajectory of an Odometry / PoseStamped / PoseWithCovarianceStamped topic of the bag, or of
    a TFMessage topic's transforms to ``frame_id`` (:func:`~dbenet_core.bag_poses.read_bag_poses`),
    of at least 2 poses; raises an InputError."""
    return _enough(read_bag_poses(bag, topic, frame_id))


def poses_at_scans(trajectory: Trajectory, scans: BagScans) -> tuple[np.ndarray, np.ndarray]:
    """(indices of the scans the trajectory covers, their poses [K, 4, 4]).

    Timed trajectories are interpolated; a KITTI file needs one row per PointCloud2 message. Raises
    :class:`AdaptInputError` when the trajectory and the clouds do not overlap in time."""
    if trajectory.stamps_ns is None:
        if len(trajectory.poses) != scans.total_messages:
            raise AdaptInputError(f"the {trajectory.source} has {len(trajectory.poses)} poses for "
                                  f"{scans.total_messages} PointCloud2 messages on {scans.topic}: a KITTI file "
                                  "needs one row per message (use a TUM file with stamps otherwise)")
        return np.arange(len(scans.stamps_ns)), trajectory.poses[scans.message_index]
    covered = np.flatnonzero(trajectory.covers(scans.stamps_ns))
    if len(covered) == 0:
        span, clouds = trajectory.stamps_ns[[0, -1]] * 1e-9, scans.stamps[[0, -1]]
        raise AdaptInputError(f"the {trajectory.source} spans {span[0]:.3f}-{span[1]:.3f} s and the clouds "
                              f"{clouds[0]:.3f}-{clouds[1]:.3f} s: no overlap in time")
    return covered, trajectory.at(scans.stamps_ns[covered])
