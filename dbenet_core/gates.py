"""Acceptance gates: whether an estimated ``T_target_source`` (metres) is published.

:func:`check_gates` judges an estimate on the :class:`Evidence` measured after its refinement: its
correspondence support, the overlap it gives the two clouds, its residuals, its jump from a prior
(sequential mode), and how well the strongest different pose explains the same clouds. It returns
the message of the first gate that fails, naming the gate, or None.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbenet_core.config import RegistrationConfig
from dbenet_core.geometry import invert_transform, motion_magnitude


@dataclass(frozen=True)
class Evidence:
    """What an estimate is judged on, measured after refinement on the keypoint clouds.

    ``num_inliers``: matched correspondences the pose maps within the RANSAC distance;
    ``overlap``: the fraction of source keypoints with a target keypoint within the inlier
    distance (the ICP distance when refined), ``overlap_points`` their number; ``inlier_rmse`` (m)
    the RMSE of those pairs; ``ambiguity``: the overlap of the strongest different pose, itself
    refined, over the estimate's (0 when no different pose stands; None when not measured: with a
    prior, or ``gates.max_ambiguity`` infinite)."""

    transformation: np.ndarray
    num_inliers: int
    overlap: float
    overlap_points: int
    inlier_rmse: float
    ambiguity: float | None = None


def overlap_count(overlap: float, points: int) -> int:
    """The number of keypoints an ``overlap`` fraction of ``points`` keypoints is."""
    return int(round(overlap * points))


def check_gates(evidence: Evidence, prior: np.ndarray | None, config: RegistrationConfig) -> str | None:
    """The first gate the estimate fails, as a message naming it, or None when it passes all.

    In order: finite values; support (``min_inliers`` correspondences, or, where the ambiguity was
    measured, at least ``min_inliers_with_overlap`` with a refined overlap of at least
    ``min_overlap`` over at least ``min_overlap_points`` points); ``min_fitness``; the inlier RMSE
    (``max_inlier_rmse_factor`` x voxel); with a ``prior`` (4 x 4 ``T_target_source``) the jump from
    it (``max_translation`` m, ``max_rotation_deg``); ``max_ambiguity``."""
    gates = config.gates
    if not (np.isfinite([evidence.overlap, evidence.inlier_rmse]).all() and np.isfinite(evidence.transformation).all()):
        return "gate finite: the estimate holds NaN or infinite values"
    support = _check_support(evidence, config)
    if support is not None:
        return support
    if evidence.overlap < gates.min_fitness:
        return f"gate min_fitness: fitness {evidence.overlap:.3f} < {gates.min_fitness}"
    if evidence.inlier_rmse > config.max_inlier_rmse:
        return f"gate max_inlier_rmse: inlier RMSE {evidence.inlier_rmse:.4f} m > {config.max_inlier_rmse:.4f} m"
    if prior is not None:
        rotation_jump, translation_jump = motion_magnitude(invert_transform(prior) @ evidence.transformation)
        if translation_jump > gates.max_translation:
            return f"gate max_translation: {translation_jump:.3f} m from the prior > {gates.max_translation} m"
        if rotation_jump > gates.max_rotation_deg:
            return f"gate max_rotation_deg: {rotation_jump:.2f} deg from the prior > {gates.max_rotation_deg} deg"
    if evidence.ambiguity is not None and evidence.ambiguity > gates.max_ambiguity:
        return (f"gate max_ambiguity: a different pose overlaps the clouds {evidence.ambiguity:.2f} x as much "
                f"> {gates.max_ambiguity} (a repeated structure)")
    return None


def _check_support(evidence: Evidence, config: RegistrationConfig) -> str | None:
    """The support gates' message: too few correspondences, and not enough refined overlap to make
    up for them (only when the ambiguity was measured: few correspondences alone cannot tell a
    repeated structure's other places apart)."""
    gates = config.gates
    count = evidence.num_inliers
    if count >= gates.min_inliers:
        return None
    if evidence.ambiguity is None or count < gates.min_inliers_with_overlap:
        floor = gates.min_inliers if evidence.ambiguity is None else gates.min_inliers_with_overlap
        return f"gate min_inliers: {count} inlier correspondences < {floor}"
    if evidence.overlap < gates.min_overlap or evidence.overlap_points < gates.min_overlap_points:
        return (f"gate min_overlap: {count} inlier correspondences < {gates.min_inliers} and a refined overlap of "
                f"{evidence.overlap:.3f} ({evidence.overlap_points} points) below {gates.min_overlap} "
                f"({gates.min_overlap_points} points)")
    return None
