"""Before / after of ``dbenet adapt`` on the kept-out part of the bag, and the report files.

Measured for a model on the kept-out pairs and scans, against the pseudo ground truth:

- inlier ratio: the share of the registration's mutual matches that the pseudo label puts within
  the inlier distance (0.10 m indoors, 1.2 m for LiDAR, as ``model_report``);
- success under random poses: each pair registered ``repeats`` times after re-posing the source
  (any rotation about its centroid for depth data; a yaw and up to 5 m of horizontal shift for
  LiDAR, DESIGN 2.5), accepted and within 15 deg / 0.3 m (indoor) or 5 deg / 2 m (LiDAR);
- ATE (m, SE(3)-aligned) of sequential odometry over the kept-out scans of one segment.

Both use the preset *without* ICP refinement so that the descriptor is what is measured: the pseudo
trajectory is itself ICP-refined odometry with the input model, which a refined run would reproduce.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dbenet_core.config import RefineConfig, RegistrationConfig
from dbenet_core.evaluation.metrics import MATCH_INLIER_DISTANCE, SUCCESS_LIMITS, absolute_trajectory_error, inlier_ratio
from dbenet_core.evaluation.yardstick import random_pose
from dbenet_core.geometry import invert_transform, transform_errors, transform_points
from dbenet_core.odometry import Odometry
from dbenet_core.registration import register
from dbenet_core.training.adapt_inputs import BagScans
from dbenet_core.training.pseudo_poses import LEARNED_ODOMETRY, CheckedPair, PseudoTrajectory

NOISE = 0.05
METRICS = ("inlier_ratio", "success", "ate_m")


def unrefined(config: RegistrationConfig) -> RegistrationConfig:
    """``config`` without ICP refinement (what the before / after measures)."""
    return config.replace(refine=dataclasses.replace(config.refine, method="none"))


def evaluate_model(scans: BagScans, pairs: list[CheckedPair], trajectory: PseudoTrajectory,
                   held_out: np.ndarray, config: RegistrationConfig, setting: str, repeats: int, seed: int,
                   label: str, progress: bool = True) -> dict:
    """Inlier ratio, success rate under random poses and odometry ATE of ``config``'s model (module docstring)."""
    config, points = unrefined(config), scans.points
    rng = np.random.default_rng(seed)
    max_rotation, max_translation = SUCCESS_LIMITS[setting]
    ratios, successes = [], []
    for pair in tqdm([p for p in pairs for _ in range(repeats)], desc=f"evaluate {label}", unit="pair",
                     disable=not progress):
        source = points[pair.source]
        move = random_pose(setting, source, rng)
        truth = pair.T_target_source @ invert_transform(move)
        result = register(transform_points(source, move), points[pair.target], config)
        ratios.append(inlier_ratio(*result.matched_points(), truth, MATCH_INLIER_DISTANCE[setting])
                      if result.num_correspondences else 0.0)
        rotation, translation = transform_errors(result.transformation, truth)
        successes.append(bool(result.accepted and rotation < max_rotation and translation < max_translation))
    ate, count, accepted = _odometry_ate(scans, trajectory, held_out, config)
    return {"inlier_ratio": float(np.mean(ratios)) if ratios else float("nan"),
            "success": float(np.mean(successes)) if successes else float("nan"),
            "registrations": len(successes), "ate_m": ate, "odometry_scans": count,
            "odometry_accepted": accepted}


def _odometry_ate(scans: BagScans, trajectory: PseudoTrajectory, held_out: np.ndarray,
                  config: RegistrationConfig) -> tuple[float, int, int]:
    """ATE RMSE (m) of odometry over the largest kept-out segment of the pseudo trajectory, its
    number of scans and of scans the odometry registered (the first one counts as registered)."""
    rows = np.flatnonzero(held_out[trajectory.indices])
    if len(rows) < 2:
        return float("nan"), 0, 0
    segment = np.bincount(trajectory.segments[rows]).argmax()
    rows = rows[trajectory.segments[rows] == segment]
    odometry = Odometry(config, LEARNED_ODOMETRY)
    steps = [odometry.register_frame(scans.points[trajectory.indices[row]], float(scans.stamps[trajectory.indices[row]]))
             for row in rows]
    estimate = np.stack([step.pose for step in steps])
    return (float(absolute_trajectory_error(estimate, trajectory.poses[rows]).rmse), len(rows),
            sum(step.accepted for step in steps))


def compare(before: dict, after: dict) -> tuple[str, list[str]]:
    """(verdict, scores that dropped) of the kept-out before / after.

    A score drops with fewer successes, an inlier ratio under ``1 - NOISE`` of before, or an ATE
    over ``1 + NOISE`` of before; "improved" needs more successes or one of the other two beyond
    the same margin the other way, and nothing dropped; otherwise "unchanged"."""
    ate_before, ate_after = before["ate_m"], after["ate_m"]
    dropped = [name for name, worse in (
        ("success", after["success"] < before["success"]),
        ("inlier_ratio", after["inlier_ratio"] < (1.0 - NOISE) * before["inlier_ratio"]),
        ("ate_m", np.isfinite(ate_before) and not ate_after <= (1.0 + NOISE) * ate_before)) if worse]
    better = (after["success"] > before["success"] or after["inlier_ratio"] > (1.0 + NOISE) * before["inlier_ratio"]
              or (np.isfinite(ate_before) and ate_after < (1.0 - NOISE) * ate_before))
    return ("worse" if dropped else "improved" if better else "unchanged"), dropped


def _cell(value) -> str:
    return f"{value:.4f}" if isinstance(value, float) else str(value)


def write_report(out: Path, report: dict) -> None:
    """``report.json`` and a human-readable ``report.md`` under ``out``."""
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    before, after = report["before"], report["after"]
    pairs = report["pairs"]
    lines = [f"# dbenet adapt: {report['bag']['name']}", "",
             f"Verdict: **{report['verdict']}**. Recommended model: `{report['recommended_model']}`.", ""]
    if report["dropped"]:
        lines += [f"Kept-out scores that dropped: {', '.join(report['dropped'])}; the input model stays the "
                  "recommended one.", ""]
    elif report["verdict"] == "unchanged":
        lines += ["No kept-out score moved beyond the noise margin; the input model stays the recommended one.", ""]
    lines += ["| kept-out part (last fifth of the bag) | before | after |", "|---|---|---|"]
    lines += [f"| {name} | {_cell(before[name])} | {_cell(after[name])} |"
              for name in (*METRICS, "registrations", "odometry_scans", "odometry_accepted")]
    lines += ["", f"Input model `{report['input_model']}`, preset {report['preset']}, pose source: "
              f"{report['pose_source']}.",
              f"Pairs: {pairs['candidates']} candidates, {pairs['training']} for training and {pairs['held_out']} "
              f"kept out survived (rejected by registration {pairs['rejected_registration']}, low overlap "
              f"{pairs['low_overlap']}, disagreeing with the trajectory {pairs['disagreeing']}, failed triplets "
              f"{pairs['failed_triplets']} of {pairs['triplets_checked']} checked).",
              f"Training: {report['training']['steps']} steps in {report['training']['seconds']:.0f} s, freeze "
              f"{report['training']['freeze']}, lr {report['training']['lr']}.",
              "", "Inlier ratio and success: RANSAC without ICP refinement after a random re-posing of the source; "
              "ATE: sequential odometry without refinement against the pseudo ground truth (m).", ""]
    (out / "report.md").write_text("\n".join(lines))
