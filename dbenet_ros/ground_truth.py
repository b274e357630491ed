"""Ground truth for ``replay``: a KITTI poses file, or a bag's pose topic or ``/tf`` child frame.

Bag ground truth is the pose of the *cloud's frame* in a world frame, T_world_cloud (metres):

- a topic of geometry_msgs/PoseStamped, PoseWithCovarianceStamped or nav_msgs/Odometry (header
  stamps); an Odometry whose ``child_frame_id`` is another frame is moved to the cloud's frame
  through ``/tf_static``;
- a ``/tf`` child frame (``--gt-frame``, e.g. base_link of a KITTI bag made by the ROS 1
  converters): every ``/tf`` transform parent -> that frame, composed with the ``/tf_static``
  chain from that frame to the cloud's frame (e.g. base_link -> velo_link).
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from dbenet_core.datasets.kitti import read_calib, read_poses, velo_poses_from_camera
from dbenet_core.errors import InputError
from dbenet_ros.trajectory import Trajectory
from msg_tools.bags import count_messages, iter_messages
from msg_tools.messages import stamp_ns_of
from msg_tools.poses import pose_msg_to_matrix, pose_to_matrix

KITTI_POSE_TOPIC = "/kitti/ground_truth/pose"
TF_TOPIC, TF_STATIC_TOPIC = "/tf", "/tf_static"
POSE_OF = {
    "geometry_msgs/msg/PoseStamped": lambda msg: msg.pose,
    "geometry_msgs/msg/PoseWithCovarianceStamped": lambda msg: msg.pose.pose,
    "nav_msgs/msg/Odometry": lambda msg: msg.pose.pose,
}


class GroundTruthError(InputError):
    """Ground truth that cannot be used: a topic of another type, a frame not linked to the cloud's."""


def ground_truth_from_file(poses_path: Path, calib_path: Path | None) -> np.ndarray:
    """KITTI poses ``[T, 4, 4]``; camera-0 poses become velodyne poses when ``calib_path`` is given."""
    poses = read_poses(poses_path)
    return poses if calib_path is None else velo_poses_from_camera(poses, read_calib(calib_path)["Tr"])


def transform_to_matrix(transform: Any) -> np.ndarray:
    """4x4 T_parent_child of a geometry_msgs/Transform (metres)."""
    t, q = transform.translation, transform.rotation
    return pose_to_matrix((t.x, t.y, t.z), (q.x, q.y, q.z, q.w))


def _topics(bag: Path) -> set[str]:
    return {topic for topic in (TF_TOPIC, TF_STATIC_TOPIC) if _has_topic(bag, topic)}


def _has_topic(bag: Path, topic: str) -> bool:
    try:
        count_messages(bag, topic)
    except InputError:
        return False
    return True


def static_transform(bag: Path, from_frame: str, to_frame: str) -> np.ndarray:
    """T_from_to (maps ``to_frame`` coordinates into ``from_frame``) along the bag's /tf_static tree,
    identity for the same frame; GroundTruthError when no chain links them."""
    if from_frame == to_frame:
        return np.eye(4)
    edges: dict[str, list[tuple[str, np.ndarray]]] = {}
    if TF_STATIC_TOPIC in _topics(bag):
        for _, _, _, msg in iter_messages(bag, [TF_STATIC_TOPIC]):
            for stamped in msg.transforms:
                T = transform_to_matrix(stamped.transform)
                edges.setdefault(stamped.header.frame_id, []).append((stamped.child_frame_id, T))
                edges.setdefault(stamped.child_frame_id, []).append((stamped.header.frame_id, np.linalg.inv(T)))
    reached, queue = {from_frame: np.eye(4)}, deque([from_frame])
    while queue:
        frame = queue.popleft()
        for neighbour, T in edges.get(frame, []):
            if neighbour not in reached:
                reached[neighbour] = reached[frame] @ T
                queue.append(neighbour)
    if to_frame not in reached:
        raise GroundTruthError(f"{bag}: no /tf_static chain from {from_frame!r} to the clouds' frame {to_frame!r}")
    return reached[to_frame]


def ground_truth_from_bag(
    bag: Path, cloud_frame: str, topic: str | None = None, frame: str | None = None
) -> tuple[Trajectory, str] | None:
    """(T_world_cloud at header stamps, a description) from the bag's ``topic`` or ``/tf`` child ``frame``;
    with neither, the kitti2bag topic when the bag has it, else None. GroundTruthError for a topic
    or frame that is named but absent or unusable."""
    if frame is not None:
        return _from_tf(bag, cloud_frame, frame)
    if topic is None:
        if not _has_topic(bag, KITTI_POSE_TOPIC):
            return None
        topic = KITTI_POSE_TOPIC
    if not _has_topic(bag, topic):
        raise GroundTruthError(f"{bag}: no ground-truth topic {topic!r}")
    stamps, poses, child = [], [], cloud_frame
    for _, msgtype, _, msg in iter_messages(bag, [topic]):
        if msgtype not in POSE_OF:
            raise GroundTruthError(f"{bag}: ground-truth topic {topic} carries {msgtype}; expected one of {sorted(POSE_OF)}")
        stamps.append(stamp_ns_of(msg.header))
        poses.append(pose_msg_to_matrix(POSE_OF[msgtype](msg)))
        child = getattr(msg, "child_frame_id", "") or cloud_frame
    if not poses:
        return None
    to_cloud = static_transform(bag, child, cloud_frame)
    return Trajectory.of(stamps, [pose @ to_cloud for pose in poses]), f"bag topic {topic}"


def _from_tf(bag: Path, cloud_frame: str, frame: str) -> tuple[Trajectory, str]:
    if TF_TOPIC not in _topics(bag):
        raise GroundTruthError(f"{bag}: --gt-frame {frame} needs a {TF_TOPIC} topic, the bag has none")
    stamps, poses, parents = [], [], set()
    for _, _, _, msg in iter_messages(bag, [TF_TOPIC]):
        for stamped in msg.transforms:
            if stamped.child_frame_id == frame:
                stamps.append(stamp_ns_of(stamped.header))
                poses.append(transform_to_matrix(stamped.transform))
                parents.add(stamped.header.frame_id)
    if not poses:
        raise GroundTruthError(f"{bag}: no {TF_TOPIC} transform has the child frame {frame!r}")
    if len(parents) > 1:
        raise GroundTruthError(f"{bag}: {TF_TOPIC} gives {frame!r} several parents {sorted(parents)}")
    to_cloud = static_transform(bag, frame, cloud_frame)
    return Trajectory.of(stamps, [pose @ to_cloud for pose in poses]), f"bag {TF_TOPIC} {parents.pop()} -> {frame}"
