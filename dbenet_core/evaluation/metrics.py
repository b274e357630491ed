"""Registration metrics: 3DMatch FMR / IR / RR, rotation / translation errors, KITTI RTE / RRE /
success, trajectory ATE and RPE.

Transforms are 4x4 ``T_target_source`` (metres); angles are degrees. Protocols follow
../shared/DESIGN.md section 3 (Predator / GeoTransformer evaluation code for the 3DMatch RMSE).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from dbenet_core.estimation import residuals
from dbenet_core.geometry import (
    invert_transform,
    make_transform,
    rotation_angle_deg,
    transform_errors,
)
from msg_tools.quaternions import rotation_to_quaternion

INLIER_DISTANCE = 0.10
FMR_INLIER_RATIO = 0.05
RMSE_THRESHOLD = 0.2
KITTI_MAX_RTE = 2.0
KITTI_MAX_RRE_DEG = 5.0
PAIR_MAX_ROTATION_DEG = 15.0
PAIR_MAX_TRANSLATION = 0.3
SUCCESS_LIMITS = {"indoor": (PAIR_MAX_ROTATION_DEG, PAIR_MAX_TRANSLATION), "outdoor": (KITTI_MAX_RRE_DEG, KITTI_MAX_RTE)}
"""Per preset, (max rotation error deg, max translation error m) of a successful registration: the
usual 3DMatch pose check indoors, KITTI's RRE / RTE outdoors."""
MATCH_INLIER_DISTANCE = {"indoor": INLIER_DISTANCE, "outdoor": 1.2}
"""Per preset, the match inlier distance in metres: the 3DMatch 10 cm indoors; 4 x the 0.3 m voxel
outdoors, as in training validation."""


def inlier_ratio(
    source_points: np.ndarray, target_points: np.ndarray, transform_truth: np.ndarray, distance: float = INLIER_DISTANCE
) -> float:
    """IR: fraction of correspondences (row ``i`` of each ``[K, 3]`` array) whose source point,
    mapped by the ground truth, lies within ``distance`` (m, 10 cm) of its target point; 0 when K = 0."""
    if len(source_points) == 0:
        return 0.0
    return float(np.mean(residuals(source_points, target_points, transform_truth) <= distance))


def feature_match_recall(inlier_ratios: Iterable[float], min_inlier_ratio: float = FMR_INLIER_RATIO) -> float:
    """FMR: fraction of pairs whose inlier ratio exceeds ``min_inlier_ratio`` (5 %)."""
    ratios = np.asarray(list(inlier_ratios), dtype=np.float64)
    return float(np.mean(ratios > min_inlier_ratio)) if len(ratios) else 0.0


def threedmatch_rmse_squared(transform_estimate: np.ndarray, transform_truth: np.ndarray, information: np.ndarray) -> float:
    """The 3DMatch squared RMSE proxy ``e^T info e / info[0, 0]`` (m^2), ``e = (t, q_xyz)`` of
    ``T_gt^-1 T_est`` (quaternion with non-negative w), ``info`` the 6x6 gt.info matrix.

    gt.info is ``sum J^T J`` with ``J = [I, -[x]_x]`` (x, y, z, then small-angle rotation; see
    :func:`dbenet_core.estimation.point_to_point_information`), while ``q_xyz`` is about half the
    rotation vector: as in the published evaluation code, the proxy therefore weighs rotation
    errors as half their angle (exact for translation errors)."""
    error = invert_transform(transform_truth) @ transform_estimate
    vector = np.concatenate([error[:3, 3], rotation_to_quaternion(error[:3, :3])[:3]])
    return float(vector @ information @ vector / information[0, 0])


def is_consecutive(source_index: int, target_index: int) -> bool:
    """3DMatch consecutive fragments (``|i - j| == 1``), excluded from registration recall."""
    return abs(int(source_index) - int(target_index)) == 1


@dataclass
class PairOutcome:
    """One evaluated 3DMatch pair: scene, fragment indices ``i`` (target) and ``j`` (source),
    inlier ratio, squared RMSE proxy (m^2) and rotation (deg) / translation (m) errors."""

    scene: str
    i: int
    j: int
    inlier_ratio: float
    rmse_squared: float
    rotation_error_deg: float
    translation_error: float


def registration_recall(outcomes: Iterable[PairOutcome], threshold: float = RMSE_THRESHOLD) -> tuple[float, dict[str, float]]:
    """RR by the 3DMatch RMSE protocol: per scene, the fraction of non-consecutive pairs with
    ``rmse_squared <= threshold^2``; returns (mean over scenes, per-scene recall)."""
    per_scene: dict[str, list[bool]] = defaultdict(list)
    for outcome in outcomes:
        if not is_consecutive(outcome.i, outcome.j):
            per_scene[outcome.scene].append(outcome.rmse_squared <= threshold**2)
    recalls = {scene: float(np.mean(hits)) for scene, hits in per_scene.items()}
    return (float(np.mean(list(recalls.values()))) if recalls else 0.0), recalls


def kitti_errors(transform_estimate: np.ndarray, transform_truth: np.ndarray) -> tuple[float, float]:
    """KITTI ``(RTE m, RRE deg)``: ``|t_est - t_gt|`` and ``arccos((tr(R_est^T R_gt) - 1) / 2)``."""
    rre, rte = transform_errors(transform_estimate, transform_truth)
    return rte, rre


def kitti_success(rte: float, rre_deg: float, max_rte: float = KITTI_MAX_RTE, max_rre_deg: float = KITTI_MAX_RRE_DEG) -> bool:
    """KITTI success: RTE < 2 m and RRE < 5 degrees."""
    return rte < max_rte and rre_deg < max_rre_deg


def umeyama_alignment(source: np.ndarray, target: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, float]:
    """Least-squares ``(T, s)`` with ``target ~ s R source + t`` for ``[N, 3]`` point sets (Umeyama 1991);
    ``s = 1`` unless ``with_scale``."""
    source_mean, target_mean = source.mean(axis=0), target.mean(axis=0)
    source_centred, target_centred = source - source_mean, target - target_mean
    covariance = target_centred.T @ source_centred / len(source)
    u, singular, vt = np.linalg.svd(covariance)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rotation = u @ sign @ vt
    variance = np.mean(np.sum(source_centred**2, axis=1))
    scale = float(np.trace(np.diag(singular) @ sign) / variance) if with_scale and variance > 0 else 1.0
    return make_transform(rotation, target_mean - scale * rotation @ source_mean), scale


@dataclass
class ErrorStatistics:
    """Summary of per-item errors: RMSE, mean, median, max and count."""

    rmse: float
    mean: float
    median: float
    max: float
    count: int

    @classmethod
    def of(cls, errors: np.ndarray) -> "ErrorStatistics":
        errors = np.asarray(errors, dtype=np.float64)
        if len(errors) == 0:
            return cls(0.0, 0.0, 0.0, 0.0, 0)
        return cls(
            float(np.sqrt(np.mean(errors**2))), float(errors.mean()), float(np.median(errors)), float(errors.max()), len(errors)
        )


def absolute_trajectory_error(
    poses_estimate: np.ndarray, poses_truth: np.ndarray, align: str = "se3"
) -> ErrorStatistics:
    """ATE (m): position errors of ``[T, 4, 4]`` poses after aligning the estimate to the truth
    (``"none"``, ``"se3"`` rigid Umeyama, or ``"sim3"`` with scale)."""
    estimate, truth = _trajectory_pair(poses_estimate, poses_truth)
    positions = estimate[:, :3, 3]
    if align in ("se3", "sim3"):
        alignment, scale = umeyama_alignment(positions, truth[:, :3, 3], with_scale=align == "sim3")
        positions = scale * positions @ alignment[:3, :3].T + alignment[:3, 3]
    elif align != "none":
        raise ValueError(f"unknown alignment {align!r}; expected 'none', 'se3' or 'sim3'")
    return ErrorStatistics.of(np.linalg.norm(positions - truth[:, :3, 3], axis=1))


def relative_pose_error(
    poses_estimate: np.ndarray, poses_truth: np.ndarray, delta: int = 1
) -> tuple[ErrorStatistics, ErrorStatistics]:
    """RPE over pose pairs ``delta`` frames apart: (translation errors m, rotation errors deg) of
    ``(T_gt_i^-1 T_gt_j)^-1 (T_est_i^-1 T_est_j)``."""
    estimate, truth = _trajectory_pair(poses_estimate, poses_truth)
    if delta < 1:
        raise ValueError(f"delta must be >= 1 frame, got {delta}")
    translations, rotations = [], []
    for first in range(len(estimate) - delta):
        motion_estimate = invert_transform(estimate[first]) @ estimate[first + delta]
        motion_truth = invert_transform(truth[first]) @ truth[first + delta]
        error = invert_transform(motion_truth) @ motion_estimate
        translations.append(np.linalg.norm(error[:3, 3]))
        rotations.append(rotation_angle_deg(error[:3, :3]))
    return ErrorStatistics.of(np.array(translations)), ErrorStatistics.of(np.array(rotations))


def _trajectory_pair(poses_estimate: np.ndarray, poses_truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    estimate, truth = np.asarray(poses_estimate, dtype=np.float64), np.asarray(poses_truth, dtype=np.float64)
    if estimate.ndim != 3 or estimate.shape[1:] != (4, 4) or estimate.shape != truth.shape:
        raise ValueError(f"expected two [T, 4, 4] trajectories of equal length, got {estimate.shape} and {truth.shape}")
    if len(estimate) < 2:
        raise ValueError("a trajectory needs at least 2 poses")
    return estimate, truth
