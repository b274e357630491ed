"""Trajectories from a bag: a pose topic, or the ``/tf`` transforms of one frame, at header stamps.

A pose topic carries geometry_msgs/PoseStamped, PoseWithCovarianceStamped or nav_msgs/Odometry
(each message a pose T_parent_frame of ``frame``, or of the Odometry's ``child_frame_id`` when it
names one), or tf2_msgs/TFMessage (the transforms whose child frame is ``frame``, one parent).
With ``to_frame`` the poses are moved to that frame along the bag's ``/tf_static`` tree
(T_parent_frame @ T_frame_to), e.g. a ``base_link`` pose to the clouds' ``velo_link``.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np

from dbenet_core.trajectory import Trajectory, TrajectoryError
from msg_tools.bags import iter_messages, topic_types
from msg_tools.messages import stamp_ns_of
from msg_tools.poses import pose_msg_to_matrix, transform_msg_to_matrix

TF_TYPE = "tf2_msgs/msg/TFMessage"
TF_STATIC_TOPIC = "/tf_static"
POSE_OF = {
    "geometry_msgs/msg/PoseStamped": lambda msg: msg.pose,
    "geometry_msgs/msg/PoseWithCovarianceStamped": lambda msg: msg.pose.pose,
    "nav_msgs/msg/Odometry": lambda msg: msg.pose.pose,
}
POSE_TYPES = (*POSE_OF, TF_TYPE)


def read_bag_poses(bag: Path | str, topic: str, frame: str, to_frame: str | None = None) -> Trajectory:
    """The poses of ``frame`` (metres) on ``topic`` of ``bag`` at their header stamps (ns), moved to
    ``to_frame`` along /tf_static when given, their parent frame as the trajectory's ``world``;
    empty for a pose topic without messages. Raises
    :class:`~dbenet_core.trajectory.TrajectoryError` for a topic of another type, a TFMessage topic
    without a transform to ``frame``, poses of ``frame`` in several parent frames, or no /tf_static chain to
    ``to_frame``; BagError for a topic the bag has not."""
    types = topic_types(bag)
    msgtype = types.get(topic)
    if topic in types and msgtype not in POSE_TYPES:
        raise TrajectoryError(f"{bag}: {topic} carries {msgtype}; a pose topic carries one of {', '.join(POSE_TYPES)}")
    stamps, poses, frames, parents, children = [], [], [], set(), set()
    for _, _, _, msg in iter_messages(bag, [topic]):
        if msgtype != TF_TYPE:
            stamps.append(stamp_ns_of(msg.header))
            poses.append(pose_msg_to_matrix(POSE_OF[msgtype](msg)))
            frames.append(getattr(msg, "child_frame_id", "") or frame)
            parents.add(msg.header.frame_id)
            continue
        for stamped in msg.transforms:
            children.add(stamped.child_frame_id)
            if stamped.child_frame_id == frame:
                stamps.append(stamp_ns_of(stamped.header))
                poses.append(transform_msg_to_matrix(stamped.transform))
                frames.append(frame)
                parents.add(stamped.header.frame_id)
    if msgtype == TF_TYPE and not poses:
        raise TrajectoryError(f"{bag}: no {topic} transform has the child frame {frame!r}; child frames: "
                              f"{', '.join(sorted(children)) or 'none'}")
    if len(parents) > 1:
        raise TrajectoryError(f"{bag}: {topic} gives {frame!r} several parents {sorted(parents)}")
    world = parents.pop() if parents else ""
    source = f"bag {topic} {world} -> {frame}" if msgtype == TF_TYPE else f"bag topic {topic}"
    if to_frame is not None:
        moves = {child: static_transform(bag, child, to_frame) for child in set(frames)}
        poses = [pose @ moves[child] for pose, child in zip(poses, frames)]
    return Trajectory(np.asarray(stamps, dtype=np.int64), poses, source, world)


def static_transform(bag: Path | str, from_frame: str, to_frame: str) -> np.ndarray:
    """T_from_to (maps ``to_frame`` coordinates into ``from_frame``, metres) along the bag's
    /tf_static tree, identity for the same frame; TrajectoryError when no chain links them."""
    if from_frame == to_frame:
        return np.eye(4)
    edges: dict[str, list[tuple[str, np.ndarray]]] = {}
    if TF_STATIC_TOPIC in topic_types(bag):
        for _, _, _, msg in iter_messages(bag, [TF_STATIC_TOPIC]):
            for stamped in msg.transforms:
                T = transform_msg_to_matrix(stamped.transform)
                edges.setdefault(stamped.header.frame_id, []).append((stamped.child_frame_id, T))
                edges.setdefault(stamped.child_frame_id, []).append((stamped.header.frame_id, np.linalg.inv(T)))
    reached = {from_frame: np.eye(4)}
    queue = deque([from_frame])
    while queue:
        current = queue.popleft()
        for neighbour, T in edges.get(current, []):
            if neighbour not in reached:
                reached[neighbour] = reached[current] @ T
                queue.append(neighbour)
    if to_frame not in reached:
        raise TrajectoryError(f"{bag}: no /tf_static chain from {from_frame!r} to the clouds' frame {to_frame!r}")
    return reached[to_frame]
