"""Pose-shaped messages from 4x4 rigid transforms, and back.

``T`` is a 4x4 homogeneous rigid transform in metres; a pose of ``child`` in ``frame_id`` is the
transform T_frame_child that maps child-frame points into ``frame_id``. Quaternions are in ROS
order (x, y, z, w), normalised, with w >= 0. Covariances are 6x6 over (x, y, z, roll, pitch, yaw):
a small translation and small rotations about the header frame's x, y, z axes, applied on the left
of the pose (docs/ROS.md, Frames); stored row-major in the 36-element message arrays.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from msg_tools.errors import DbenetError
from msg_tools.messages import (
    Flavour,
    MessageError,
    is_rclpy,
    make_header,
    make_message,
    make_time,
    rclpy_message_class,
    stamp_ns_of,
)
from msg_tools.quaternions import rotation_to_quaternion

__all__ = [
    "Tf2MsgsUnavailableError",
    "make_time",
    "matrix_to_pose",
    "odometry",
    "pose_stamped",
    "pose_to_matrix",
    "pose_with_covariance_stamped",
    "stamp_ns_of",
    "tf_message",
    "transform_msg_to_matrix",
    "transform_stamped",
]

RIGIDITY_TOLERANCE = 1e-4


class Tf2MsgsUnavailableError(DbenetError, ImportError):
    """tf2_msgs cannot be imported, so no rclpy TFMessage can be built: a missing optional dependency,
    not bad input, so a :class:`DbenetError` but no ``InputError`` (and still an ``ImportError``, which
    is what the ROS node catches when it probes for tf2_msgs)."""


def _finite_array(values: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.shape != shape:
        raise MessageError(f"{what} must have shape {shape}, has {array.shape}")
    if not np.isfinite(array).all():
        raise MessageError(f"{what} contains NaN or Inf")
    return array


def matrix_to_pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position [3] (metres) and unit quaternion [4] (x, y, z, w; w >= 0) of a 4x4 rigid transform."""
    T = _finite_array(T, (4, 4), "transform")
    rotation = T[:3, :3]
    if not np.allclose(T[3], (0.0, 0.0, 0.0, 1.0)) or not np.allclose(
        rotation.T @ rotation, np.eye(3), atol=RIGIDITY_TOLERANCE
    ) or np.linalg.det(rotation) < 0:
        raise MessageError("transform is not rigid (rotation must be orthonormal with det +1, last row 0 0 0 1)")
    return T[:3, 3].copy(), rotation_to_quaternion(rotation)


def pose_to_matrix(position: Sequence[float], quaternion_xyzw: Sequence[float]) -> np.ndarray:
    """4x4 rigid transform of a position (metres) and a quaternion (x, y, z, w; normalised here)."""
    position = _finite_array(position, (3,), "position")
    quaternion = _finite_array(quaternion_xyzw, (4,), "quaternion")
    norm = np.linalg.norm(quaternion)
    if norm < 1e-12:
        raise MessageError("quaternion has zero norm")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quaternion / norm).as_matrix()
    T[:3, 3] = position
    return T


def pose_msg_to_matrix(pose: Any) -> np.ndarray:
    """4x4 transform of a geometry_msgs/Pose (either flavour)."""
    p, q = pose.position, pose.orientation
    return pose_to_matrix((p.x, p.y, p.z), (q.x, q.y, q.z, q.w))


def transform_msg_to_matrix(transform: Any) -> np.ndarray:
    """4x4 T_parent_child (metres) of a geometry_msgs/Transform (either flavour)."""
    t, q = transform.translation, transform.rotation
    return pose_to_matrix((t.x, t.y, t.z), (q.x, q.y, q.z, q.w))


def _xyz_message(flavour: Flavour, msgtype: str, values: np.ndarray) -> Any:
    x, y, z = (float(v) for v in values)
    return make_message(flavour, msgtype, x=x, y=y, z=z)


def _quaternion_message(flavour: Flavour, quaternion: np.ndarray) -> Any:
    x, y, z, w = (float(v) for v in quaternion)
    return make_message(flavour, "geometry_msgs/msg/Quaternion", x=x, y=y, z=z, w=w)


def _pose_message(T: np.ndarray, flavour: Flavour) -> Any:
    position, quaternion = matrix_to_pose(T)
    return make_message(
        flavour,
        "geometry_msgs/msg/Pose",
        position=_xyz_message(flavour, "geometry_msgs/msg/Point", position),
        orientation=_quaternion_message(flavour, quaternion),
    )


def _covariance_array(covariance: Any, what: str) -> np.ndarray:
    return _finite_array(covariance, (6, 6), what).reshape(36).copy()


def pose_stamped(T: np.ndarray, *, stamp_ns: int, frame_id: str, flavour: Flavour = "rclpy") -> Any:
    """geometry_msgs/PoseStamped of transform ``T`` (pose of the body in ``frame_id``)."""
    return make_message(
        flavour,
        "geometry_msgs/msg/PoseStamped",
        header=make_header(stamp_ns, frame_id, flavour),
        pose=_pose_message(T, flavour),
    )


def _pose_with_covariance(T: np.ndarray, covariance: Any, flavour: Flavour) -> Any:
    return make_message(
        flavour,
        "geometry_msgs/msg/PoseWithCovariance",
        pose=_pose_message(T, flavour),
        covariance=_covariance_array(covariance, "pose covariance"),
    )


def pose_with_covariance_stamped(
    T: np.ndarray, covariance: np.ndarray, *, stamp_ns: int, frame_id: str, flavour: Flavour = "rclpy"
) -> Any:
    """geometry_msgs/PoseWithCovarianceStamped of ``T`` with a 6x6 covariance (m^2, rad^2), row-major."""
    return make_message(
        flavour,
        "geometry_msgs/msg/PoseWithCovarianceStamped",
        header=make_header(stamp_ns, frame_id, flavour),
        pose=_pose_with_covariance(T, covariance, flavour),
    )


def transform_stamped(
    T: np.ndarray, *, stamp_ns: int, frame_id: str, child_frame_id: str, flavour: Flavour = "rclpy"
) -> Any:
    """geometry_msgs/TransformStamped T_frame_child: maps ``child_frame_id`` points into ``frame_id``."""
    translation, quaternion = matrix_to_pose(T)
    return make_message(
        flavour,
        "geometry_msgs/msg/TransformStamped",
        header=make_header(stamp_ns, frame_id, flavour),
        child_frame_id=str(child_frame_id),
        transform=make_message(
            flavour,
            "geometry_msgs/msg/Transform",
            translation=_xyz_message(flavour, "geometry_msgs/msg/Vector3", translation),
            rotation=_quaternion_message(flavour, quaternion),
        ),
    )


def odometry(
    T: np.ndarray,
    covariance: np.ndarray,
    *,
    stamp_ns: int,
    frame_id: str,
    child_frame_id: str,
    flavour: Flavour = "rclpy",
    twist: Sequence[float] | None = None,
    twist_covariance: np.ndarray | None = None,
) -> Any:
    """nav_msgs/Odometry: pose ``T`` of ``child_frame_id`` in ``frame_id`` with its 6x6 covariance.

    ``twist`` is (vx, vy, vz, wx, wy, wz) in ``child_frame_id`` (m/s, rad/s), zero when None;
    ``twist_covariance`` its 6x6 covariance, zero when None.
    """
    twist_values = _finite_array(np.zeros(6) if twist is None else twist, (6,), "twist")
    twist_message = make_message(
        flavour,
        "geometry_msgs/msg/Twist",
        linear=_xyz_message(flavour, "geometry_msgs/msg/Vector3", twist_values[:3]),
        angular=_xyz_message(flavour, "geometry_msgs/msg/Vector3", twist_values[3:]),
    )
    return make_message(
        flavour,
        "nav_msgs/msg/Odometry",
        header=make_header(stamp_ns, frame_id, flavour),
        child_frame_id=str(child_frame_id),
        pose=_pose_with_covariance(T, covariance, flavour),
        twist=make_message(
            flavour,
            "geometry_msgs/msg/TwistWithCovariance",
            twist=twist_message,
            covariance=_covariance_array(
                np.zeros((6, 6)) if twist_covariance is None else twist_covariance, "twist covariance"
            ),
        ),
    )


def tf_message(transforms: Sequence[Any], flavour: Flavour = "rclpy") -> Any:
    """tf2_msgs/TFMessage of TransformStamped messages of the same flavour.

    Raises :class:`Tf2MsgsUnavailableError` for the rclpy flavour when tf2_msgs is not installed.
    """
    if is_rclpy(flavour):
        try:
            rclpy_message_class("tf2_msgs/msg/TFMessage")
        except ImportError as err:
            raise Tf2MsgsUnavailableError(
                "tf2_msgs is not importable, so no rclpy TFMessage can be built; install ros-jazzy-tf2-msgs "
                "(the PyPI ROS wheels do not ship it) or use the rosbags flavour"
            ) from err
    return make_message(flavour, "tf2_msgs/msg/TFMessage", transforms=list(transforms))
