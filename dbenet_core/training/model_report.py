"""Evaluation of a trained model next to FPFH: feature matching and full registration on pairs.

For every pair and descriptor (``dbenet`` with the given checkpoint, ``fpfh``) the same pipeline
runs: :func:`dbenet_core.features.compute_features` on both clouds, mutual nearest-neighbour
matching, the inlier ratio of the matches under the ground truth (IR; a pair counts for FMR when
IR > 5 %), then :func:`dbenet_core.registration.register_features` (RANSAC) and its rotation / translation
errors. Real pairs come from ``../shared/data`` (3DMatch pairs for ``indoor``, the KITTI pair for
``outdoor``); held-out synthetic pairs from a training-layout folder (epoch-0 crops).

Usage::

    python -m dbenet_core.training.model_report indoor --model dbenet=runs/indoor.safetensors \
        --shared-data ../shared/data --val-root VAL --val-pairs 12 --out report.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dbenet_core.datasets.training_pairs import AugmentConfig, kitti_dataset, threedmatch_dataset
from dbenet_core.evaluation.metrics import FMR_INLIER_RATIO, MATCH_INLIER_DISTANCE, SUCCESS_LIMITS, inlier_ratio
from dbenet_core.features import compute_features
from dbenet_core.geometry import transform_errors
from dbenet_core.io import read_points, read_transform
from dbenet_core.matching import match_features
from dbenet_core.presets import preset
from dbenet_core.registration import register_features

REAL_PAIRS = {
    "indoor": [
        ("3dmatch/geotransformer_demo", "src.npy", "ref.npy", "gt.npy"),
        ("3dmatch/redkitchen_0_5", "cloud_bin_5.npy", "cloud_bin_0.npy", "gt_T_5_to_0.txt"),
    ],
    "outdoor": [("kitti/seq00_000000_000001", "000001.bin", "000000.bin", "T_velo1_to_velo0.txt")],
}


@dataclass
class PairEvaluation:
    """One pair under one descriptor: IR, FMR hit, registration errors (deg, m), success, seconds."""

    pair: str
    descriptor: str
    inlier_ratio: float
    matched: bool
    rotation_error_deg: float
    translation_error_m: float
    success: bool
    seconds: float


def evaluate_pair(name: str, source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray, setting: str,
                  descriptor: str, model: str, label: str | None = None) -> PairEvaluation:
    """Describe, match and register one pair with ``descriptor`` (``dbenet`` uses checkpoint ``model``,
    DBENet or FCGF); ``label`` names the descriptor in the result (default: ``descriptor``)."""
    base = preset(setting)
    config = base.replace(descriptor=dataclasses.replace(base.descriptor, name=descriptor, model=model))
    began = time.perf_counter()
    source_features = compute_features(source, config, "source")
    target_features = compute_features(target, config, "target")
    rows, cols = match_features(source_features.descriptors, target_features.descriptors, mutual=True)
    ratio = inlier_ratio(source_features.keypoints[rows], target_features.keypoints[cols], T_target_source,
                         MATCH_INLIER_DISTANCE[setting])
    result = register_features(source_features, target_features, config)
    rotation_error, translation_error = transform_errors(result.transformation, T_target_source)
    max_rotation, max_translation = SUCCESS_LIMITS[setting]
    return PairEvaluation(name, label or descriptor, ratio, ratio > FMR_INLIER_RATIO, rotation_error, translation_error,
                          rotation_error < max_rotation and translation_error < max_translation,
                          time.perf_counter() - began)


def real_pairs(setting: str, shared_data: Path) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """The real pairs of ``../shared/data`` for a setting: (name, source, target, T_target_source)."""
    pairs = []
    for folder, source, target, truth in REAL_PAIRS[setting]:
        root = Path(shared_data) / folder
        pairs.append((folder, read_points(root / source)[:, :3], read_points(root / target)[:, :3],
                      read_transform(root / truth)))
    return pairs


def synthetic_pairs(setting: str, root: Path, count: int, crop_voxels: int | None):
    """The first ``count`` held-out synthetic pairs (epoch-0 augmentation), as (name, source, target, T)."""
    if setting == "indoor":
        dataset = threedmatch_dataset(root, AugmentConfig.indoor(crop_voxels=crop_voxels), seed=1)
    else:
        dataset = kitti_dataset(root, AugmentConfig.outdoor(crop_voxels=crop_voxels), seed=1)
    for index in range(min(count, len(dataset))):
        pair = dataset.sample(index, 0)
        yield f"synthetic:{pair.name}", pair.points0, pair.points1, pair.T_1_0


def summarise(evaluations: list[PairEvaluation]) -> dict:
    """Per (group, descriptor): mean IR, FMR, success rate, median errors and mean seconds."""
    summary: dict[str, dict] = {}
    for evaluation in evaluations:
        group = "synthetic" if evaluation.pair.startswith("synthetic:") else "real"
        summary.setdefault(f"{group}/{evaluation.descriptor}", []).append(evaluation)
    return {key: {"pairs": len(rows), "inlier_ratio": float(np.mean([r.inlier_ratio for r in rows])),
                  "fmr": float(np.mean([r.matched for r in rows])),
                  "success": float(np.mean([r.success for r in rows])),
                  "median_rotation_error_deg": float(np.median([r.rotation_error_deg for r in rows])),
                  "median_translation_error_m": float(np.median([r.translation_error_m for r in rows])),
                  "seconds": float(np.mean([r.seconds for r in rows]))}
            for key, rows in summary.items()}


def main(argv: list[str] | None = None) -> int:
    """Evaluate every ``--model`` and FPFH on the real and synthetic pairs; print and write JSON."""
    parser = argparse.ArgumentParser(prog="python -m dbenet_core.training.model_report", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("setting", choices=sorted(REAL_PAIRS))
    parser.add_argument("--model", action="append", required=True, metavar="LABEL=PATH",
                        help="a network to evaluate (shipped name or checkpoint path), repeatable")
    parser.add_argument("--shared-data", type=Path, help="../shared/data (real pairs)")
    parser.add_argument("--val-root", type=Path, help="held-out synthetic pairs (training layout)")
    parser.add_argument("--val-pairs", type=int, default=8)
    parser.add_argument("--crop-voxels", type=int, default=3000)
    parser.add_argument("--out", type=Path, help="JSON report")
    args = parser.parse_args(argv)
    pairs = []
    if args.shared_data is not None:
        pairs += real_pairs(args.setting, args.shared_data)
    if args.val_root is not None:
        pairs += list(synthetic_pairs(args.setting, args.val_root, args.val_pairs, args.crop_voxels or None))
    models = [entry.split("=", 1) if "=" in entry else (entry, entry) for entry in args.model]
    evaluations = []
    for name, source, target, T in pairs:
        evaluations += [evaluate_pair(name, source, target, T, args.setting, "dbenet", path, label)
                        for label, path in models]
        evaluations.append(evaluate_pair(name, source, target, T, args.setting, "fpfh", args.setting, "fpfh"))
    report = {"setting": args.setting, "models": dict(models), "summary": summarise(evaluations),
              "pairs": [vars(evaluation) for evaluation in evaluations]}
    text = json.dumps(report, indent=1)
    if args.out is not None:
        args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
