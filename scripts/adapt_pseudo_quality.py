"""How good is ``dbenet adapt``'s pseudo ground truth? Its trajectory and checked pairs against a
bag's reference poses (docs/MODELS.md, "Adapting to your sensor"; outdoor preset, FPFH teacher).

Usage: ``python scripts/adapt_pseudo_quality.py BAG CLOUD_TOPIC POSE_TOPIC``; prints JSON: ATE (m)
of the pseudo trajectory, and the rotation (deg) / translation (m) errors of the candidate pairs'
chained transforms and of the kept pairs' labels (median, max).
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from dbenet_core.config import DescriptorConfig
from dbenet_core.evaluation.metrics import absolute_trajectory_error
from dbenet_core.geometry import invert_transform, transform_errors
from dbenet_core.presets import preset
from dbenet_core.training.adapt import AdaptConfig, held_out_mask, teacher_config
from dbenet_core.training.adapt_inputs import poses_at_scans, read_pose_topic, read_scans
from dbenet_core.training.pseudo_poses import DISTANCE_RANGE, candidate_pairs, check_pairs, sequential_trajectory


def _spread(errors: list[tuple[float, float]], column: int) -> list[float]:
    values = [error[column] for error in errors]
    return [float(np.median(values)), float(np.max(values))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bag")
    parser.add_argument("topic")
    parser.add_argument("pose_topic")
    args = parser.parse_args()
    config = AdaptConfig(bag=args.bag, out=None, threads=1)
    registration = teacher_config(preset("outdoor").replace(descriptor=DescriptorConfig(model="outdoor")), config)
    scans = read_scans(args.bag, args.topic, registration.voxel_size, config.max_scans, config.min_scans)
    _, reference = poses_at_scans(read_pose_topic(args.bag, args.pose_topic, scans.frame_id), scans)
    trajectory = sequential_trajectory(scans.points, scans.stamps, registration)
    held_out = held_out_mask(scans.stamps, config.held_out_fraction)
    candidates = candidate_pairs(trajectory, held_out, config.checks, DISTANCE_RANGE["outdoor"])
    pairs, _ = check_pairs(scans.points, candidates, held_out, registration, config.checks)

    def truth(source: int, target: int) -> np.ndarray:
        return invert_transform(reference[target]) @ reference[source]

    chained = [transform_errors(T, truth(source, target)) for source, target, T, _ in candidates]
    kept = [transform_errors(pair.T_target_source, truth(pair.source, pair.target)) for pair in pairs]
    print(json.dumps({"scans": len(scans.points), "posed": len(trajectory.indices),
                      "ate_m": float(absolute_trajectory_error(trajectory.poses, reference[trajectory.indices]).rmse),
                      "candidates": len(candidates), "kept": len(pairs),
                      "chained_rotation_deg": _spread(chained, 0), "chained_translation_m": _spread(chained, 1),
                      "kept_rotation_deg": _spread(kept, 0), "kept_translation_m": _spread(kept, 1)}))


if __name__ == "__main__":
    main()
