"""Pose estimation around RANSAC: correspondence residuals, point-to-plane ICP refinement and
covariance (the acceptance gates are :mod:`dbenet_core.gates`).

Every transform is ``T_target_source`` (maps source points into the target frame), metres.

RANSAC itself is :mod:`dbenet_core.ransac`. Voxelisation, FPFH, matching and ICP are
deterministic; keypoint sampling (:mod:`dbenet_core.matching`) and RANSAC are seeded.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from dbenet_core.config import RegistrationConfig
from dbenet_core.geometry import skew, transform_points
from dbenet_core.pointcloud import estimate_normals, to_open3d

MIN_SIGMA = 1e-3
"""Metres: the smallest residual RMSE a covariance assumes (a perfect fit does not mean no uncertainty)."""
UNKNOWN_VARIANCE = 1e6
"""m^2 / rad^2: the variance of a direction nothing constrains (fewer than 3 points, or degenerate)."""
RIDGE_FACTOR = 1e-9
"""Ridge added to an information matrix before inversion, relative to its trace: small enough to
leave a constrained direction alone, large enough that a degenerate one inverts (to a huge,
then capped, variance) instead of failing."""


@dataclass
class Fit:
    """A pose ``T_target_source`` (4 x 4) and its evidence on the keypoint clouds: ``fitness`` (the
    fraction of source keypoints with a target keypoint within the ICP distance when refined, the
    RANSAC distance when not), the RMSE (m) of those pairs, which correspondences it maps within
    the RANSAC distance (``inlier_mask`` ``[K]``), and the covariance's inputs: the 6x6 information
    (x, y, z, roll, pitch, yaw), the number of points behind it and their residual RMS ``sigma`` (m)."""

    transformation: np.ndarray
    fitness: float
    inlier_rmse: float
    inlier_mask: np.ndarray
    information: np.ndarray
    constraining: int
    sigma: float

    @property
    def num_inliers(self) -> int:
        """Correspondences the pose maps within the RANSAC distance."""
        return int(self.inlier_mask.sum())

    def covariance(self) -> np.ndarray:
        """6x6 covariance (m^2, rad^2) of a small motion applied in the target frame (:func:`covariance_from_information`)."""
        return covariance_from_information(self.information, self.sigma, self.constraining)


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


def fit_pose(source_points: np.ndarray, target_points: np.ndarray, source_matched: np.ndarray, target_matched: np.ndarray,
             guesses: list[np.ndarray], config: RegistrationConfig) -> Fit:
    """The :class:`Fit` of a pose between ``[N, 3]`` source and ``[M, 3]`` target keypoints (metres)
    whose ``[K, 3]`` matched rows are ``source_matched`` / ``target_matched``: point-to-plane ICP from
    each guess (the best run kept) when ``refine.method`` asks for it, else the first guess as it is,
    judged at the RANSAC distance with the point-to-point information of its inlier correspondences."""
    distance = config.ransac_distance
    if config.refine.method == "point_to_plane":
        refined = refine_point_to_plane(source_points, target_points, guesses, config)
        mask = inlier_mask(source_matched, target_matched, refined.transformation, distance)
        return Fit(refined.transformation, refined.fitness, refined.inlier_rmse, mask, refined.information,
                   int(refined.fitness * len(source_points)), refined.inlier_rmse)
    transformation = np.asarray(guesses[0], dtype=np.float64)
    mask = inlier_mask(source_matched, target_matched, transformation, distance)
    fitness, rmse = evaluate(source_points, target_points, transformation, distance)
    sigma = root_mean_square(residuals(source_matched[mask], target_matched[mask], transformation))
    return Fit(transformation, fitness, rmse, mask, point_to_point_information(target_matched[mask]), int(mask.sum()), sigma)


def refine_point_to_plane(
    source_points: np.ndarray, target_points: np.ndarray, initial_guesses: list[np.ndarray], config: RegistrationConfig
) -> RefineEstimate:
    """Point-to-plane ICP of the source cloud onto the target cloud from each initial guess
    (:func:`refine_each`); keeps the run with the highest fitness (ties: lower RMSE). The information
    matrix, of that run only, is Open3D's ``get_information_matrix_from_point_clouds`` at the ICP
    distance, reordered to (x, y, z, roll, pitch, yaw)."""
    import open3d as o3d

    source_cloud, target_cloud, runs = _icp_runs(source_points, target_points, initial_guesses, config)
    best = max(runs, key=lambda run: (run.fitness, -run.inlier_rmse))
    information = o3d.pipelines.registration.get_information_matrix_from_point_clouds(
        source_cloud, target_cloud, config.refine_distance, best.transformation
    )
    return RefineEstimate(np.array(best.transformation), float(best.fitness), float(best.inlier_rmse),
                          open3d_to_xyzrpy(information))


def refine_each(
    source_points: np.ndarray, target_points: np.ndarray, initial_guesses: list[np.ndarray], config: RegistrationConfig
) -> list[np.ndarray]:
    """The 4 x 4 ``T_target_source`` that point-to-plane ICP of ``[N, 3]`` source points onto
    ``[M, 3]`` target points (metres) reaches from each initial guess, one per guess."""
    return [np.array(run.transformation) for run in _icp_runs(source_points, target_points, initial_guesses, config)[2]]


def _icp_runs(source_points: np.ndarray, target_points: np.ndarray, initial_guesses: list[np.ndarray],
              config: RegistrationConfig) -> tuple[Any, Any, list[Any]]:
    """The two Open3D clouds (target normals estimated once at ``refine.normal_radius_factor`` x
    voxel) and Open3D's ICP result from each guess, at ``config.refine_distance``."""
    import open3d as o3d

    registration = o3d.pipelines.registration
    source_cloud, target_cloud = to_open3d(source_points), to_open3d(target_points)
    estimate_normals(target_cloud, config.refine.normal_radius_factor * config.voxel_size, config.refine.normal_max_nn)
    criteria = registration.ICPConvergenceCriteria(max_iteration=config.refine.max_iterations)
    runs = [registration.registration_icp(source_cloud, target_cloud, config.refine_distance, guess,
                                          registration.TransformationEstimationPointToPlane(), criteria)
            for guess in initial_guesses]
    return source_cloud, target_cloud, runs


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
