"""SE(3): rigid transforms, their adjoint and covariances, rotations and pose errors (the cloud
operations are in :mod:`dbenet_core.pointcloud`).

Transforms are 4x4 float64 homogeneous matrices ``T_a_b`` that map points from frame ``b`` into
frame ``a`` (``p_a = R p_b + t``); distances are metres, angles degrees unless a name says radians.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 transform from a 3x3 rotation and a 3-vector translation (metres)."""
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = np.reshape(translation, 3)
    return transform


def invert_transform(transform: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform: ``T_b_a`` from ``T_a_b``."""
    rotation = transform[:3, :3]
    return make_transform(rotation.T, -rotation.T @ transform[:3, 3])


def transform_points(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Apply ``T_a_b`` to ``[N, 3]`` points in frame ``b``; returns points in frame ``a`` (input dtype)."""
    points = np.asarray(points)
    moved = points.astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]
    return moved.astype(points.dtype, copy=False)


def skew(vector: np.ndarray) -> np.ndarray:
    """The 3x3 matrix ``[v]x`` with ``[v]x @ w == np.cross(v, w)``."""
    x, y, z = vector
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def adjoint(transform: np.ndarray) -> np.ndarray:
    """6x6 adjoint of ``T_a_b`` in (x, y, z, roll, pitch, yaw) order: it maps a small motion
    (translation, then rotation vector) applied on the left in frame ``b`` to the same motion in
    frame ``a`` (``T_a_b Exp(d) = Exp(Ad d) T_a_b``); a covariance ``C`` in ``b`` is ``Ad C Ad^T`` in ``a``."""
    rotation, translation = transform[:3, :3], transform[:3, 3]
    result = np.zeros((6, 6))
    result[:3, :3] = result[3:, 3:] = rotation
    result[:3, 3:] = skew(translation) @ rotation
    return result


def change_frame(covariance: np.ndarray, T_a_b: np.ndarray) -> np.ndarray:
    """A 6x6 left covariance (x, y, z, roll, pitch, yaw) of a pose perturbed in frame ``b``,
    expressed in frame ``a``: ``Ad C Ad^T`` with the adjoint of ``T_a_b``."""
    moved = adjoint(T_a_b)
    return moved @ covariance @ moved.T


def project_se3(transform: np.ndarray) -> np.ndarray:
    """The rigid transform nearest a 4x4 ``transform``: its rotation projected onto SO(3) (SVD),
    its translation kept, its last row ``0 0 0 1``; composing many of them cannot leave SE(3)."""
    return make_transform(nearest_rotation(transform[:3, :3]), transform[:3, 3])


def symmetric_positive_definite(covariance: np.ndarray, floor: float = 1e-12) -> np.ndarray:
    """``covariance`` made symmetric with every eigenvalue at least ``floor`` (same units)."""
    symmetric = (covariance + covariance.T) / 2.0
    values, vectors = np.linalg.eigh(symmetric)
    return (vectors * np.maximum(values, floor)) @ vectors.T


def transform_from_xyz_rpy(values) -> np.ndarray:
    """4x4 transform from ``(x, y, z, roll, pitch, yaw)``: metres, and radians about the fixed axes
    X, then Y, then Z (``R = Rz(yaw) Ry(pitch) Rx(roll)``, as URDF ``rpy`` and tf2 write it)."""
    x, y, z, roll, pitch, yaw = (float(value) for value in values)
    return make_transform(Rotation.from_euler("xyz", [roll, pitch, yaw]).as_matrix(), (x, y, z))


def nearest_rotation(matrix: np.ndarray) -> np.ndarray:
    """The rotation (orthonormal, det +1) nearest a 3x3 ``matrix`` in the Frobenius norm (SVD projection)."""
    left, _, right = np.linalg.svd(matrix)
    return left @ np.diag([1.0, 1.0, np.linalg.det(left @ right)]) @ right


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """Angle of a 3x3 rotation (degrees, in [0, 180]), robust to round-off."""
    cosine = (np.trace(rotation) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def rotation_error_deg(rotation_estimate: np.ndarray, rotation_truth: np.ndarray) -> float:
    """Relative rotation angle ``arccos((tr(R_est^T R_gt) - 1) / 2)`` in degrees (KITTI RRE, 3DMatch RE)."""
    return rotation_angle_deg(np.asarray(rotation_estimate)[:3, :3].T @ np.asarray(rotation_truth)[:3, :3])


def translation_error(transform_estimate: np.ndarray, transform_truth: np.ndarray) -> float:
    """``|t_est - t_gt|`` in metres (KITTI RTE, 3DMatch TE)."""
    return float(np.linalg.norm(np.asarray(transform_estimate)[:3, 3] - np.asarray(transform_truth)[:3, 3]))


def transform_errors(transform_estimate: np.ndarray, transform_truth: np.ndarray) -> tuple[float, float]:
    """``(rotation error deg, translation error m)`` between two 4x4 transforms of the same frames."""
    return rotation_error_deg(transform_estimate, transform_truth), translation_error(transform_estimate, transform_truth)


def motion_magnitude(transform: np.ndarray) -> tuple[float, float]:
    """``(rotation angle deg, translation norm m)`` of a relative motion."""
    return rotation_angle_deg(transform[:3, :3]), float(np.linalg.norm(transform[:3, 3]))


def within(transform: np.ndarray, limits: tuple[float, float]) -> bool:
    """Whether a relative motion is at most ``limits`` = (metres, degrees) in both translation and rotation."""
    rotation_deg, translation = motion_magnitude(transform)
    return translation <= limits[0] and rotation_deg <= limits[1]


def scale_motion(transform: np.ndarray, factor: float) -> np.ndarray:
    """Constant-velocity extrapolation of a rigid motion: its rotation vector and its translation
    scaled by ``factor`` (0 gives the identity, 1 the motion, 2 about twice it; the screw's
    curvature is ignored, as in constant-velocity motion models)."""
    rotation = Rotation.from_rotvec(Rotation.from_matrix(transform[:3, :3]).as_rotvec() * factor).as_matrix()
    return make_transform(rotation, np.asarray(transform[:3, 3]) * factor)
