"""Acceptance gates: whether an estimated ``T_target_source`` (metres) is published.

:func:`check_gates` judges the estimate's own figures (and its jump from a prior, in sequential
mode); :func:`check_ambiguity` judges the strongest different pose that the correspondences support.
Each returns the message of the gate that fails, naming it, or None.
"""

from __future__ import annotations

import numpy as np

from dbenet_core.config import RegistrationConfig
from dbenet_core.geometry import invert_transform, motion_magnitude


def check_gates(
    num_inliers: int, fitness: float, inlier_rmse: float, transformation: np.ndarray, prior: np.ndarray | None, config: RegistrationConfig
) -> str | None:
    """The first acceptance gate the estimate fails, as a message naming the gate, or None when it
    passes all: min inliers, min fitness, max inlier RMSE (m), and with a prior the max jump (m, deg)
    relative to it (without one the jump gates do not apply). A non-finite estimate fails first.
    The ambiguity gate, which needs a second search, is :func:`check_ambiguity`."""
    gates = config.gates
    if not (np.isfinite(fitness) and np.isfinite(inlier_rmse) and np.isfinite(transformation).all()):
        return "gate finite: the estimate holds NaN or infinite values"
    if num_inliers < gates.min_inliers:
        return f"gate min_inliers: {num_inliers} inlier correspondences < {gates.min_inliers}"
    if fitness < gates.min_fitness:
        return f"gate min_fitness: fitness {fitness:.3f} < {gates.min_fitness}"
    if inlier_rmse > config.max_inlier_rmse:
        return f"gate max_inlier_rmse: inlier RMSE {inlier_rmse:.4f} m > {config.max_inlier_rmse:.4f} m"
    if prior is None:  # no prior, nothing to jump from: a pair is as far apart as it is
        return None
    rotation_jump, translation_jump = motion_magnitude(invert_transform(prior) @ transformation)
    if translation_jump > gates.max_translation:
        return f"gate max_translation: {translation_jump:.3f} m from the prior > {gates.max_translation} m"
    if rotation_jump > gates.max_rotation_deg:
        return f"gate max_rotation_deg: {rotation_jump:.2f} deg from the prior > {gates.max_rotation_deg} deg"
    return None


def check_ambiguity(ambiguity: float, config: RegistrationConfig) -> str | None:
    """The ambiguity gate's message when ``ambiguity`` (the inliers of the strongest different pose
    over the estimate's, :func:`dbenet_core.ransac.second_mode_inliers`) exceeds
    ``gates.max_ambiguity``, else None. :func:`dbenet_core.registration.register_features` measures
    it only for an estimate without a prior that passes :func:`check_gates`."""
    if ambiguity > config.gates.max_ambiguity:
        return (f"gate max_ambiguity: a different pose explains {ambiguity:.2f} x as many correspondences "
                f"> {config.gates.max_ambiguity} (a repeated structure)")
    return None
