"""One registration: points -> features -> matching -> RANSAC -> optional ICP -> gates -> result
(the sequential mode is :class:`dbenet_core.odometry.Odometry`).

Frames: ``T_target_source`` maps source points into the target frame; metres, seconds.

Figures of a result: ``fitness`` and ``inlier_rmse`` are Open3D's evaluation of the final transform
on the keypoint clouds (the descriptor's voxel-downsampled points), i.e. the fraction of source
keypoints with a target keypoint within the RANSAC distance (ICP distance when refined) and the
RMSE of those pairs (the overlap the gates judge); ``num_inliers`` counts the matched correspondences that the final transform
maps within the RANSAC distance. ``covariance`` is ``sigma^2 H^-1`` with ``H`` the information
matrix of the refinement (Open3D ``get_information_matrix_from_point_clouds``) and sigma the ICP
inlier RMSE when ICP ran, else the point-to-point information of the RANSAC inlier
correspondences and their residual RMSE; it is the covariance of a small motion (x, y, z, roll,
pitch, yaw) applied in the target frame to the estimate, as ROS pose covariances are.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from dbenet_core.config import RegistrationConfig
from dbenet_core.estimation import covariance_from_information, fit_pose
from dbenet_core.features import Features, centre_of, compute_features
from dbenet_core.gates import Evidence, check_gates, overlap_count
from dbenet_core.geometry import change_frame, make_transform
from dbenet_core.matching import correspondences
from dbenet_core.modes import strongest_mode
from dbenet_core.ransac import ransac


@dataclass
class RegistrationResult:
    """Outcome of :func:`register` / :func:`register_features`; the module docstring says what
    each figure measures.

    ``source_keypoints`` ``[M, 3]`` and ``target_keypoints`` ``[N, 3]`` are every keypoint of each
    cloud (metres, that cloud's own frame); ``correspondences`` ``[K, 2]`` int64 holds the matched
    ``(source row, target row)`` pairs into them, as Open3D's ``correspondence_set``, and
    ``inlier_mask`` ``[K]`` says which of them the final transform maps within the RANSAC distance.
    ``ambiguity`` is the fitness of the strongest different pose, fitted like the estimate, over
    the estimate's (:func:`dbenet_core.gates.check_gates`), measured only without a prior and when
    ``gates.max_ambiguity`` is finite; else 0.
    """

    transformation: np.ndarray
    accepted: bool
    reason: str | None
    fitness: float
    inlier_rmse: float
    num_inliers: int
    source_keypoints: np.ndarray
    target_keypoints: np.ndarray
    correspondences: np.ndarray
    inlier_mask: np.ndarray
    covariance: np.ndarray
    timings: dict[str, float]
    ransac_iterations: int = 0
    ransac_converged: bool = False
    ambiguity: float = 0.0

    @property
    def overlap_points(self) -> int:
        """Source keypoints within the inlier distance of a target keypoint: ``fitness`` x M."""
        return overlap_count(self.fitness, len(self.source_keypoints))

    @property
    def num_correspondences(self) -> int:
        """K, the number of matched keypoint pairs."""
        return len(self.correspondences)

    def matched_points(self) -> tuple[np.ndarray, np.ndarray]:
        """The matched keypoints as two ``[K, 3]`` arrays: source (source frame) and target (target frame)."""
        return self.source_keypoints[self.correspondences[:, 0]], self.target_keypoints[self.correspondences[:, 1]]

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe summary (lists and numbers; keypoints and correspondences are left out, their count is kept)."""
        return {
            "transformation": self.transformation.tolist(),
            "accepted": self.accepted,
            "reason": self.reason,
            "fitness": self.fitness,
            "inlier_rmse": self.inlier_rmse,
            "num_correspondences": self.num_correspondences,
            "num_inliers": self.num_inliers,
            "overlap_points": self.overlap_points,
            "covariance": self.covariance.tolist(),
            "timings": dict(self.timings),
            "ransac_iterations": self.ransac_iterations,
            "ransac_converged": self.ransac_converged,
            "ambiguity": self.ambiguity,
        }


def _translation(offset: np.ndarray) -> np.ndarray:
    return make_transform(np.eye(3), offset)


def register(
    source: np.ndarray, target: np.ndarray, config: RegistrationConfig, prior: np.ndarray | None = None
) -> RegistrationResult:
    """Estimate ``T_target_source`` between two ``[N, 3]`` clouds (metres, own frames): describe
    both with :func:`~dbenet_core.features.compute_features`, then :func:`register_features`.
    ``prior`` (4x4 ``T_target_source``) is an extra ICP initial guess and the reference of the jump
    gates. Unusable input raises :class:`~dbenet_core.features.RegistrationError`; a failed estimate
    returns ``accepted=False`` with ``reason``."""
    started = time.perf_counter()
    source_features = compute_features(source, config, "source")
    described = time.perf_counter()
    target_features = compute_features(target, config, "target")
    timings = {"features_source": described - started, "features_target": time.perf_counter() - described}
    result = register_features(source_features, target_features, config, prior)
    result.timings = {**timings, **result.timings, "total": time.perf_counter() - started}
    return result


def register_features(
    source_features: Features, target_features: Features, config: RegistrationConfig, prior: np.ndarray | None = None
) -> RegistrationResult:
    """Estimate ``T_target_source`` from the :class:`Features` of two clouds (e.g. a scan described
    once and reused): match, RANSAC, optional ICP refinement, gates. ``prior`` (4x4
    ``T_target_source``) is an extra ICP initial guess and the reference of the jump gates
    (identity when None). A failed estimate returns ``accepted=False`` with ``reason``.

    The estimation runs on the keypoints of each cloud centred on its
    :func:`~dbenet_core.features.centre_of` (in
    float64), so clouds far from their frame's origin keep their precision; the offsets go back
    into the transform and the covariance."""
    started = time.perf_counter()
    timings: dict[str, float] = {}
    source_keypoints, target_keypoints = source_features.keypoints, target_features.keypoints
    source_origin, target_origin = centre_of(source_keypoints), centre_of(target_keypoints)
    source_local = np.asarray(source_keypoints, dtype=np.float64) - source_origin
    target_local = np.asarray(target_keypoints, dtype=np.float64) - target_origin

    stage = time.perf_counter()
    source_indices, target_indices = correspondences(source_features.descriptors, target_features.descriptors, config.match)
    pairs = np.stack([source_indices, target_indices], axis=1).astype(np.int64).reshape(-1, 2)
    source_matched, target_matched = source_local[pairs[:, 0]], target_local[pairs[:, 1]]
    timings["matching"] = time.perf_counter() - stage

    fallback = np.eye(4) if prior is None else np.asarray(prior, dtype=np.float64)
    if len(pairs) < config.ransac.ransac_n:
        timings.update(ransac=0.0, refine=0.0, total=time.perf_counter() - started)
        return RegistrationResult(
            transformation=fallback, accepted=False,
            reason=f"matching: {len(pairs)} correspondences, RANSAC needs at least {config.ransac.ransac_n}",
            fitness=0.0, inlier_rmse=0.0, num_inliers=0,
            source_keypoints=source_keypoints, target_keypoints=target_keypoints, correspondences=pairs,
            inlier_mask=np.zeros(len(pairs), dtype=bool),
            covariance=covariance_from_information(np.zeros((6, 6)), 0.0, 0), timings=timings,
        )

    stage = time.perf_counter()
    estimate = ransac(source_matched, target_matched, config)
    timings["ransac"] = time.perf_counter() - stage

    stage = time.perf_counter()
    prior_local = _translation(-target_origin) @ fallback @ _translation(source_origin)
    guesses = [estimate.transformation] + ([prior_local] if prior is not None else [])
    fit = fit_pose(source_local, target_local, source_matched, target_matched, guesses, config)
    timings["refine"] = time.perf_counter() - stage
    ambiguity = None
    if prior is None and math.isfinite(config.gates.max_ambiguity):  # a prior picks the mode
        stage = time.perf_counter()
        fit, ambiguity = strongest_mode(fit, source_local, target_local, source_matched, target_matched, estimate, config)
        timings["second_mode"] = time.perf_counter() - stage

    local = fit.transformation
    transformation = _translation(target_origin) @ local @ _translation(-source_origin)
    # a motion about the centred target frame, expressed about its origin
    covariance = change_frame(fit.covariance(), _translation(target_origin))
    evidence = Evidence(transformation, fit.num_inliers, fit.fitness, overlap_count(fit.fitness, len(source_local)),
                        fit.inlier_rmse, ambiguity)
    reason = check_gates(evidence, prior, config)
    timings["total"] = time.perf_counter() - started
    return RegistrationResult(
        transformation=transformation,
        accepted=reason is None,
        reason=reason,
        fitness=fit.fitness,
        inlier_rmse=fit.inlier_rmse,
        num_inliers=fit.num_inliers,
        source_keypoints=source_keypoints,
        target_keypoints=target_keypoints,
        correspondences=pairs,
        inlier_mask=fit.inlier_mask,
        covariance=covariance,
        timings=timings,
        ransac_iterations=estimate.iterations,
        ransac_converged=estimate.converged,
        ambiguity=ambiguity or 0.0,
    )

