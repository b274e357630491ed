"""Ground truth for ``replay``: a KITTI poses file, or a bag's pose topic or ``/tf`` child frame.

Bag ground truth is the pose of the *cloud's frame* in a world frame, T_world_cloud (metres), read
by :func:`dbenet_core.bag_poses.read_bag_poses`:

- a topic of geometry_msgs/PoseStamped, PoseWithCovarianceStamped or nav_msgs/Odometry (header
  stamps); an Odometry whose ``child_frame_id`` is another frame is moved to the cloud's frame
  through ``/tf_static``;
- a ``/tf`` child frame (``--gt-frame``, e.g. base_link of a KITTI bag made by the ROS 1
  converters): every ``/tf`` transform parent -> that frame, composed with the ``/tf_static``
  chain from that frame to the cloud's frame (e.g. base_link -> velo_link).

It is matched to the clouds by stamp (:func:`ground_truth_at`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dbenet_core.bag_poses import read_bag_poses
from dbenet_core.datasets.kitti import read_calib, read_poses, velo_poses_from_camera
from dbenet_core.errors import InputError
from dbenet_core.trajectory import Trajectory
from msg_tools.bags import topic_types

KITTI_POSE_TOPIC = "/kitti/ground_truth/pose"
TF_TOPIC = "/tf"
TOLERANCE_NS = 1_000_000  # a truth pose this close to a cloud stamp is the truth there
MAX_INTERPOLATION_NS = 500_000_000  # truth poses farther apart than this are not interpolated between


class GroundTruthError(InputError):
    """Ground truth that cannot be used: a topic the bag has not, a ``--gt-frame`` without ``/tf``."""


def ground_truth_from_file(poses_path: Path, calib_path: Path | None) -> np.ndarray:
    """KITTI poses ``[T, 4, 4]``; camera-0 poses become velodyne poses when ``calib_path`` is given."""
    poses = read_poses(poses_path)
    return poses if calib_path is None else velo_poses_from_camera(poses, read_calib(calib_path)["Tr"])


def ground_truth_from_bag(bag: Path, cloud_frame: str, topic: str | None = None, frame: str | None = None
                          ) -> Trajectory | None:
    """T_world_cloud at header stamps (its ``source`` describing it) from the bag's ``topic`` or
    ``/tf`` child ``frame``; with neither, the kitti2bag topic when the bag has it, else None (and
    None for a topic without messages). GroundTruthError or TrajectoryError for a topic or frame
    that is named but absent or unusable."""
    topics = topic_types(bag)
    if frame is not None:
        if TF_TOPIC not in topics:
            raise GroundTruthError(f"{bag}: --gt-frame {frame} needs a {TF_TOPIC} topic, the bag has none")
        return read_bag_poses(bag, TF_TOPIC, frame, to_frame=cloud_frame)
    if topic is None:
        if KITTI_POSE_TOPIC not in topics:
            return None
        topic = KITTI_POSE_TOPIC
    if topic not in topics:
        raise GroundTruthError(f"{bag}: no ground-truth topic {topic!r}")
    truth = read_bag_poses(bag, topic, cloud_frame, to_frame=cloud_frame)
    return truth if len(truth) else None


def ground_truth_at(stamps_ns: np.ndarray, truth: Trajectory) -> np.ndarray | None:
    """Ground-truth poses at ``stamps_ns``: the truth pose within 1 ms of a stamp, else one
    interpolated between the truth poses just before and after it when they are at most 0.5 s
    apart (ground truth at another rate or phase than the clouds, as the /tf of the ROS 1 KITTI
    converters); None when any stamp has neither."""
    if not truth.covers(stamps_ns, TOLERANCE_NS, MAX_INTERPOLATION_NS).all():
        return None
    return truth.at(stamps_ns, TOLERANCE_NS, MAX_INTERPOLATION_NS)
