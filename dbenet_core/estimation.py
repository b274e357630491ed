"""Pose estimation around RANSAC: correspondence residuals, point-to-plane ICP refinement and
covariance (the acceptance gates are :mod:`dbenet_core.gates`).

Every transform is ``T_target_source`` (maps source points into the target frame), metres.

RANSAC itself is :mod:`dbenet_core.ransac`. Voxelisation, FPFH, matching and ICP are
deterministic; keypoint sampling (:mod:`dbenet_core.matching`) and RANSAC are seeded.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbenet_core.config import RegistrationConfig
from dbenet_core.geometry import estimate_normals, skew, to_open3d, transform_points

MIN_SIGMA = 1e-3
"""Metres: the smallest residual RMSE a covariance assumes (a perfect fit does not mean no uncertainty)."""
UNKNOWN_VARIANCE = 1e6
"""m^2 / rad^2: the variance of a direction nothing constrains (fewer than 3 points, or degenerate)."""
RIDGE_FACTOR = 1e-9
"""Ridge added to an information matrix before inversion, relative to its trace: small enough to
leave a constrained direction alone, large enough that a degenerate one inverts (to a huge,
then capped, variance) instead of failing."""


@dataclass
class RefineEstimate:
    """ICP result: transform, fitness (fraction of source points with a target point within the
    ICP distance), inlier RMSE (m), and the 6x6 information matrix in (x, y, z, roll, pitch, yaw) order."""

    transformation: np.ndarray
    fitness: float
    inlier_rmse: float
    information: np.ndarray


def residuals(source_points: np.ndarray, target_points: np.ndarray, transformation: np.ndarray) -> np.ndarray:
    """Distances (m) between source point ``i`` mapped by ``transformation`` and target point ``i``."""
    moved = transform_points(np.asarray(source_points, dtype=np.float64), transformation)
    return np.linalg.norm(moved - target_points, axis=1)


def inlier_mask(source_points: np.ndarray, target_points: np.ndarray, transformation: np.ndarray, distance: float) -> np.ndarray:
    """Rows ``i`` whose source point mapped by ``transformation`` lies within ``distance`` (m) of target point ``i``."""
    return residuals(source_points, target_points, transformation) <= distance


def root_mean_square(values: np.ndarray) -> float:
    """RMS of ``values``; 0 for an empty array."""
    return float(np.sqrt(np.mean(np.square(values)))) if len(values) else 0.0


def evaluate(source_points: np.ndarray, target_points: np.ndarray, transformation: np.ndarray, distance: float) -> tuple[float, float]:
    """Open3D ``(fitness, inlier_rmse)``: fraction of source points with a target point within
    ``distance`` (m) under the transform, and the RMSE (m) of those nearest-neighbour pairs."""
    import open3d as o3d

    result = o3d.pipelines.registration.evaluate_registration(
        to_open3d(source_points), to_open3d(target_points), distance, transformation
    )
    return float(result.fitness), float(result.inlier_rmse)


def refine_point_to_plane(
    source_points: np.ndarray, target_points: np.ndarray, initial_guesses: list[np.ndarray], config: RegistrationConfig
) -> RefineEstimate:
    """Point-to-plane ICP of the source cloud onto the target cloud (target normals estimated at
    ``refine.normal_radius_factor`` x voxel) from each initial guess; keeps the run with the highest
    fitness (ties: lower RMSE). The information matrix is Open3D's
    ``get_information_matrix_from_point_clouds`` at the ICP distance, reordered to (x, y, z, roll, pitch, yaw)."""
    import open3d as o3d

    registration = o3d.pipelines.registration
    distance = config.refine_distance
    source_cloud, target_cloud = to_open3d(source_points), to_open3d(target_points)
    estimate_normals(target_cloud, config.refine.normal_radius_factor * config.voxel_size, config.refine.normal_max_nn)
    criteria = registration.ICPConvergenceCriteria(max_iteration=config.refine.max_iterations)
    runs = [
        registration.registration_icp(
            source_cloud, target_cloud, distance, guess, registration.TransformationEstimationPointToPlane(), criteria
        )
        for guess in initial_guesses
    ]
    best = max(runs, key=lambda run: (run.fitness, -run.inlier_rmse))
    information = registration.get_information_matrix_from_point_clouds(
        source_cloud, target_cloud, distance, best.transformation
    )
    return RefineEstimate(np.array(best.transformation), float(best.fitness), float(best.inlier_rmse), open3d_to_xyzrpy(information))


def open3d_to_xyzrpy(information: np.ndarray) -> np.ndarray:
    """Reorder a 6x6 matrix from Open3D's (rx, ry, rz, tx, ty, tz) to (x, y, z, roll, pitch, yaw) order."""
    order = [3, 4, 5, 0, 1, 2]
    return np.asarray(information)[np.ix_(order, order)]


def point_to_point_information(target_points: np.ndarray) -> np.ndarray:
    """6x6 information matrix ``sum J^T J`` of point-to-point residuals at target points ``[K, 3]``
    (m), ``J = [I, -[x]_x]``, in (x, y, z, roll, pitch, yaw) order (small-angle rotation); the
    convention of Open3D (reordered) and of the 3DMatch gt.info files."""
    points = np.asarray(target_points, dtype=np.float64)
    skew_sum = skew(points.sum(axis=0))
    rotation_block = np.einsum("ni,nj->ij", points, points)
    information = np.zeros((6, 6))
    information[:3, :3] = len(points) * np.eye(3)
    information[:3, 3:] = -skew_sum
    information[3:, :3] = skew_sum
    information[3:, 3:] = np.trace(rotation_block) * np.eye(3) - rotation_block
    return information


def covariance_from_information(information: np.ndarray, inlier_rmse: float, num_points: int) -> np.ndarray:
    """6x6 covariance ``sigma^2 H^-1`` (m^2, rad^2; x, y, z, roll, pitch, yaw) of the information
    ``H`` of ``num_points`` residuals with RMSE ``inlier_rmse`` (m), ``sigma = max(inlier_rmse, MIN_SIGMA)``; ``UNKNOWN_VARIANCE`` on the diagonal when fewer than 3 points
    constrain the pose. Degenerate directions get very large variances (tiny ridge, no pseudo-inverse),
    capped at ``UNKNOWN_VARIANCE`` along the covariance's principal axes, so it stays positive definite."""
    if num_points < 3:
        return UNKNOWN_VARIANCE * np.eye(6)
    ridge = RIDGE_FACTOR * max(float(np.trace(information)), 1.0) * np.eye(6)
    covariance = max(inlier_rmse, MIN_SIGMA) ** 2 * np.linalg.inv(information + ridge)
    variances, axes = np.linalg.eigh((covariance + covariance.T) / 2.0)
    return (axes * np.clip(variances, MIN_SIGMA**4, UNKNOWN_VARIANCE)) @ axes.T
