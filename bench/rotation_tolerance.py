"""How far a descriptor tolerates rotation: inlier ratio against the rotation angle on the real 3DMatch pairs.

    .venv/bin/python bench/rotation_tolerance.py [--angles 0 15 30 90 180] [--thicken 0] [--rooms ROOMS --pairs 2]

Each source fragment is turned about its centroid by each angle (about a seeded random axis) and
registered to its target with the indoor preset (``dbenet``: the shipped ``indoor`` model as
shipped; ``fpfh``); printed: the inlier ratio of the matches (10 cm under the ground truth).
``--thicken K`` adds K copies of both clouds jittered by up to ``--jitter`` metres per axis before
describing them (a test of how much of a network's loss under rotation comes from resampling the
pre-voxelised fragments). ``--rooms`` takes the first ``--pairs`` pairs of an FCGF 3DMatch training
layout (synthetic rooms) instead, and ``--network-alone`` describes with the model's network only.
Figures behind docs/MODELS.md ("Against the targets", "The indoor model").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dbenet_core.datasets.paths import shared_data_folder  # noqa: E402
from dbenet_core.descriptors import set_torch_threads  # noqa: E402
from dbenet_core.evaluation import yardstick  # noqa: E402
from dbenet_core.evaluation.metrics import MATCH_INLIER_DISTANCE, inlier_ratio  # noqa: E402
from dbenet_core.features import compute_features
from dbenet_core.geometry import transform_points  # noqa: E402
from dbenet_core.registration import register_features  # noqa: E402


def thickened(points: np.ndarray, copies: int, jitter: float, seed: int) -> np.ndarray:
    """``points`` plus ``copies`` copies moved by uniform noise of up to ``jitter`` m per axis."""
    rng = np.random.default_rng(seed)
    return np.concatenate([points] + [points + rng.uniform(-jitter, jitter, points.shape) for _ in range(copies)])


def turned(points: np.ndarray, angle_deg: float, rng: np.random.Generator) -> np.ndarray:
    """4 x 4 rotation by ``angle_deg`` about a random axis through the centroid of ``points``."""
    axis = rng.normal(size=3)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.deg2rad(angle_deg) * axis / np.linalg.norm(axis)).as_matrix()
    centre = points.mean(axis=0)
    T[:3, 3] = centre - T[:3, :3] @ centre
    return T


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shared-data", type=Path, default=shared_data_folder())
    parser.add_argument("--angles", type=float, nargs="+", default=[0, 15, 30, 45, 60, 90, 180])
    parser.add_argument("--thicken", type=int, default=0)
    parser.add_argument("--jitter", type=float, default=0.0125)
    parser.add_argument("--rooms", type=Path, help="synthetic rooms (3DMatch training layout) instead of 3DMatch")
    parser.add_argument("--pairs", type=int, default=2, help="with --rooms: how many of their pairs")
    parser.add_argument("--network-alone", action="store_true", help="dbenet: the network without its FPFH part")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    set_torch_threads(args.threads)
    configs = yardstick.descriptor_configs({}, args.threads)
    rng = np.random.default_rng(0)
    print("| pair | descriptor | " + " | ".join(f"{a:g} deg" for a in args.angles) + " |")
    print("|---|---|" + "---|" * len(args.angles))
    pairs = yardstick.room_pairs(args.rooms)[: args.pairs] if args.rooms else yardstick.load_pairs(args.shared_data, ("3dmatch",))
    for pair in pairs:
        for label in ("network" if args.network_alone else "dbenet", "fpfh"):
            config = configs[label]["indoor"]
            target = compute_features(thickened(pair.target, args.thicken, args.jitter, 1), config)
            ratios = []
            for angle in args.angles:
                T = turned(pair.source, angle, rng)
                source = compute_features(thickened(transform_points(pair.source, T), args.thicken, args.jitter, 2), config)
                result = register_features(source, target, config)
                truth = pair.T_target_source @ np.linalg.inv(T)
                ratios.append(inlier_ratio(*result.matched_points(), truth, MATCH_INLIER_DISTANCE["indoor"]))
            print(f"| {pair.name} | {label} | " + " | ".join(f"{r:.3f}" for r in ratios) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
