"""Inputs of ``dbenet adapt``: the scans of a bag and an optional pose source.

Scans come from one PointCloud2 topic through :mod:`msg_tools.bags` (rosbag2 sqlite3 / mcap, ROS 1),
with header stamps, at most ``max_scans`` of them spread evenly over the bag, each voxel-downsampled
to half the model's voxel to bound memory. Poses (``T_world_sensor``, metres) come from a TUM file
(``t x y z qx qy qz qw``), a KITTI file (12 numbers a line, one line per PointCloud2 message) or a
nav_msgs/Odometry, geometry_msgs/PoseStamped / PoseWithCovarianceStamped or tf2_msgs/TFMessage
topic of the bag (the transform whose child frame is the clouds' frame), interpolated to the cloud
stamps (linear position, slerp rotation). The poses must be those of the clouds' frame; pairs they
pose wrongly are dropped by the checks of :mod:`dbenet_core.training.pseudo_poses`.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp
from tqdm import tqdm

from dbenet_core.errors import InputError
from dbenet_core.geometry import voxel_downsample
from msg_tools.bags import BagCloud, count_messages, iter_messages, iter_pointclouds, pointcloud_topics
from msg_tools.messages import stamp_ns_of
from msg_tools.poses import pose_msg_to_matrix, pose_to_matrix

POSE_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped",
              "geometry_msgs/msg/PoseWithCovarianceStamped", "tf2_msgs/msg/TFMessage")


class AdaptInputError(InputError):
    """A bag, topic or pose source that ``dbenet adapt`` cannot learn from."""


@dataclass
class BagScans:
    """Scans of one topic: ``points[i]`` [N_i, 3] float32 in the sensor frame (metres), ``stamps``
    [T] header stamps in seconds, ``message_index`` [T] the PointCloud2 message each one is, and the
    clouds' ``frame_id``. ``total_messages`` counts the topic's messages before subsampling."""

    topic: str
    frame_id: str
    points: list[np.ndarray]
    stamps: np.ndarray
    message_index: np.ndarray
    total_messages: int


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
        stamps.append(cloud.stamp_ns * 1e-9)
        indices.append(position * every)
        frame_id = cloud.frame_id
    if len(points) < min_scans:
        raise AdaptInputError(f"{bag}: {len(points)} usable clouds on {topic} ({total} messages); "
                              f"adaptation needs at least {min_scans}")
    order = np.argsort(stamps, kind="stable")
    return BagScans(topic, frame_id, [points[i] for i in order], np.asarray(stamps)[order],
                    np.asarray(indices)[order], total)


@dataclass
class Trajectory:
    """Stamped poses ``T_world_sensor`` [T, 4, 4] at ``stamps`` [T] seconds (or per message index
    for a KITTI file: ``stamps`` None), and a name for the report."""

    poses: np.ndarray
    stamps: np.ndarray | None
    source: str


def read_pose_file(path: Path) -> Trajectory:
    """A TUM (8 columns) or KITTI (12 columns) trajectory file; raises :class:`AdaptInputError`."""
    try:
        rows = np.loadtxt(path, ndmin=2, comments="#")
    except (OSError, ValueError) as error:
        raise AdaptInputError(f"cannot read the pose file {path}: {error}") from None
    if len(rows) < 2 or rows.shape[1] not in (8, 12) or not np.isfinite(rows).all():
        raise AdaptInputError(f"{path}: expected TUM rows 't x y z qx qy qz qw' or KITTI rows of 12 numbers, "
                              f"at least 2 of them, got shape {rows.shape}")
    if rows.shape[1] == 12:
        poses = np.tile(np.eye(4), (len(rows), 1, 1))
        poses[:, :3, :] = rows.reshape(-1, 3, 4)
        return Trajectory(poses, None, f"KITTI file {Path(path).name}")
    poses = np.stack([pose_to_matrix(row[1:4], row[4:8]) for row in rows])
    order = np.argsort(rows[:, 0], kind="stable")
    return Trajectory(poses[order], rows[order, 0], f"TUM file {Path(path).name}")


def _tf_poses(msg, frame_id: str, children: set[str]) -> list[tuple[float, np.ndarray]]:
    found = []
    for transform in msg.transforms:
        children.add(transform.child_frame_id)
        if transform.child_frame_id == frame_id:
            t, q = transform.transform.translation, transform.transform.rotation
            stamp = stamp_ns_of(transform.header) * 1e-9
            found.append((stamp, pose_to_matrix((t.x, t.y, t.z), (q.x, q.y, q.z, q.w))))
    return found


def read_pose_topic(bag: Path, topic: str, frame_id: str) -> Trajectory:
    """Poses of an Odometry / PoseStamped / PoseWithCovarianceStamped / TFMessage topic of the bag."""
    stamped, children, msgtype = [], set(), None
    for _, msgtype, _, msg in iter_messages(bag, [topic]):
        if msgtype not in POSE_TYPES:
            raise AdaptInputError(f"{bag}: {topic} carries {msgtype}; --pose-topic takes one of {', '.join(POSE_TYPES)}")
        if msgtype == "tf2_msgs/msg/TFMessage":
            stamped += _tf_poses(msg, frame_id, children)
            continue
        pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
        stamped.append((stamp_ns_of(msg.header) * 1e-9, pose_msg_to_matrix(pose)))
    if msgtype == "tf2_msgs/msg/TFMessage" and not stamped:
        raise AdaptInputError(f"{bag}: {topic} has no transform to the clouds' frame {frame_id!r}; "
                              f"child frames: {', '.join(sorted(children)) or 'none'}")
    if len(stamped) < 2:
        raise AdaptInputError(f"{bag}: {topic} holds {len(stamped)} poses; at least 2 are needed")
    stamped.sort(key=lambda item: item[0])
    return Trajectory(np.stack([pose for _, pose in stamped]), np.array([stamp for stamp, _ in stamped]),
                      f"topic {topic}")


def poses_at_scans(trajectory: Trajectory, scans: BagScans) -> tuple[np.ndarray, np.ndarray]:
    """(indices of the scans the trajectory covers, their poses [K, 4, 4]).

    Timed trajectories are interpolated; a KITTI file needs one row per PointCloud2 message. Raises
    :class:`AdaptInputError` when the trajectory and the clouds do not overlap in time."""
    if trajectory.stamps is None:
        if len(trajectory.poses) != scans.total_messages:
            raise AdaptInputError(f"the {trajectory.source} has {len(trajectory.poses)} poses for "
                                  f"{scans.total_messages} PointCloud2 messages on {scans.topic}: a KITTI file "
                                  "needs one row per message (use a TUM file with stamps otherwise)")
        return np.arange(len(scans.stamps)), trajectory.poses[scans.message_index]
    stamps = trajectory.stamps
    covered = np.flatnonzero((scans.stamps >= stamps[0]) & (scans.stamps <= stamps[-1]))
    if len(covered) == 0:
        raise AdaptInputError(f"the {trajectory.source} spans {stamps[0]:.3f}-{stamps[-1]:.3f} s and the clouds "
                              f"{scans.stamps[0]:.3f}-{scans.stamps[-1]:.3f} s: no overlap in time")
    unique = np.concatenate([[True], np.diff(stamps) > 0])
    stamps, poses = stamps[unique], trajectory.poses[unique]
    times = scans.stamps[covered]
    rotations = Slerp(stamps, Rotation.from_matrix(poses[:, :3, :3]))(times).as_matrix()
    result = np.tile(np.eye(4), (len(times), 1, 1))
    result[:, :3, :3] = rotations
    for axis in range(3):
        result[:, axis, 3] = np.interp(times, stamps, poses[:, axis, 3])
    return covered, result
