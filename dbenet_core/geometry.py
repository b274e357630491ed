"""Rigid transforms, subsampling, range cropping and pose errors.

Transforms are 4x4 float64 homogeneous matrices ``T_a_b`` that map points from frame ``b`` into
frame ``a`` (``p_a = R p_b + t``); distances are metres, angles degrees unless a name says radians.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from msg_tools.quaternions import rotation_to_quaternion  # noqa: F401 - dbenet_core.metrics imports it from here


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


def crop_range(points: np.ndarray, min_range: float = 0.0, max_range: float = np.inf) -> np.ndarray:
    """Keep points whose distance to the frame origin (the sensor) is within ``[min_range, max_range]`` metres."""
    distance = np.linalg.norm(points, axis=1)
    return points[(distance >= min_range) & (distance <= max_range)]


def random_sample_indices(num_points: int, max_count: int | None, seed: int = 0) -> np.ndarray:
    """Sorted indices of at most ``max_count`` of ``num_points`` items, drawn without replacement
    with a seeded generator; all indices when ``max_count`` is None or not below ``num_points``."""
    if max_count is None or num_points <= max_count:
        return np.arange(num_points)
    return np.sort(np.random.default_rng(seed).choice(num_points, size=max_count, replace=False))


def to_open3d(points: np.ndarray):
    """An ``open3d.geometry.PointCloud`` holding ``[N, 3]`` points (copied to float64)."""
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))


def voxel_downsample(points: np.ndarray, voxel_size: float):
    """Open3D voxel-grid subsampling of ``[N, 3]`` points: an ``open3d.geometry.PointCloud`` with one
    point per occupied ``voxel_size`` (m) cell, the cell's centroid."""
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    return to_open3d(points).voxel_down_sample(voxel_size)


def estimate_normals(cloud, radius: float, max_nn: int, viewpoint: np.ndarray | None = None) -> None:
    """Estimate unit normals of an Open3D cloud in place (hybrid radius / k search, radius in metres),
    oriented towards ``viewpoint`` (metres, the cloud's frame; default its origin: the sensor /
    camera of a scan or fragment)."""
    import open3d as o3d

    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    cloud.orient_normals_towards_camera_location(np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64))


def _facing_score(candidates: np.ndarray, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Mean |cos| between each candidate's lines of sight to ``points`` and their unsigned normals."""
    sight = candidates[:, None, :] - points[None]
    return (np.abs(np.einsum("cpk,pk->cp", sight, normals)) / np.maximum(np.linalg.norm(sight, axis=2), 1e-9)).mean(axis=1)


def estimate_viewpoint(points: np.ndarray, voxel_size: float, seed: int = 0, samples: int = 1000) -> np.ndarray:
    """A position (metres, the points' frame) from which the surfaces of ``points`` face the viewer
    most squarely: where a depth camera that saw them may have stood. Normals oriented towards it
    agree with those oriented towards the true camera on about 80-98 % of the points of the real
    3DMatch and Kinect fragments whatever their pose, where the frame's origin stops being the
    camera once a cloud is moved (docs/MODELS.md). A grid search over the bounding box grown by 1 m,
    then 4 halving refinements, on ``samples`` seeded points of the ``voxel_size`` subsampling (1000
    orient as 3000 do on those fragments, to 0.5 %, in half the 0.25 s)."""
    import open3d as o3d

    cloud = voxel_downsample(points, voxel_size)
    if len(cloud.points) < 3:
        return np.zeros(3)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0 * voxel_size, max_nn=30))
    keep = random_sample_indices(len(cloud.points), samples, seed)
    sampled, normals = np.asarray(cloud.points)[keep], np.asarray(cloud.normals)[keep]
    low, high = sampled.min(axis=0) - 1.0, sampled.max(axis=0) + 1.0
    grid = np.stack(np.meshgrid(*[np.linspace(low[i], high[i], 10) for i in range(3)], indexing="ij"), axis=-1).reshape(-1, 3)
    best = grid[np.argmax(_facing_score(grid, sampled, normals))]
    step = (high - low) / 10.0
    offsets = np.stack(np.meshgrid(*[np.linspace(-1.0, 1.0, 5)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    for _ in range(4):
        candidates = best + offsets * step
        best = candidates[np.argmax(_facing_score(candidates, sampled, normals))]
        step = step / 2.0
    return best
