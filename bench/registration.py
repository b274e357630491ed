"""RANSAC on the real shared pairs: dbenet's batched PyTorch RANSAC against Open3D's correspondence
RANSAC with the same checkers and criteria, on the same matches, in the same run.

For each real pair (``bench/compare.py``'s list) and descriptor (FPFH, and DBENet with the shipped
model of the pair's preset): describe both clouds, match them once (``register()``'s matching:
keypoint sampling + mutual nearest neighbours), then for each RANSAC seed run

- ours: :func:`dbenet_core.ransac.ransac` (what ``register()`` calls);
- Open3D: ``registration_ransac_based_on_correspondence`` with EdgeLength + Distance checkers and
  ``RANSACConvergenceCriteria(5000, confidence)`` in rounds up to ``max_iterations``, keeping the
  hypothesis with most inliers (the pipeline's RANSAC before it moved to PyTorch).

Reports median seconds, the ratio ours / Open3D (< 1: ours faster), correspondence inliers of
the estimate and successes against the ground truth (compare.py's criteria) over the seeds.

    .venv/bin/python bench/registration.py [--seeds 5] [--threads 2] [--out docs/benchmarks/registration.md]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import platform
import statistics
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import open3d as o3d
import torch

from compare import DATA, PAIRS, descriptor_config, is_success
from dbenet_core.config import RegistrationConfig
from dbenet_core.estimation import inlier_mask
from dbenet_core.features import compute_features
from dbenet_core.io import read_points, read_transform
from dbenet_core.matching import correspondences
from dbenet_core.pointcloud import to_open3d
from dbenet_core.ransac import ransac, required_iterations

OPEN3D_ROUND_ITERATIONS = 5000


def open3d_ransac(source: np.ndarray, target: np.ndarray, config: RegistrationConfig) -> tuple[np.ndarray, int]:
    """Open3D correspondence RANSAC (EdgeLength + Distance checkers) in rounds of
    :data:`OPEN3D_ROUND_ITERATIONS` until the best hypothesis meets the confidence, the iteration
    cap or the time budget; returns (``T_target_source``, iterations run)."""
    registration = o3d.pipelines.registration
    options, distance = config.ransac, config.ransac_distance
    pairs = np.repeat(np.arange(len(source), dtype=np.int32)[:, None], 2, axis=1)
    checkers = [
        registration.CorrespondenceCheckerBasedOnEdgeLength(options.edge_length_threshold),
        registration.CorrespondenceCheckerBasedOnDistance(distance),
    ]
    o3d.utility.random.seed(options.seed)
    deadline = time.perf_counter() + options.time_budget_s
    best, best_inliers, iterations = np.eye(4), -1, 0
    while iterations < options.max_iterations:
        rounds = min(OPEN3D_ROUND_ITERATIONS, options.max_iterations - iterations)
        result = registration.registration_ransac_based_on_correspondence(
            to_open3d(source), to_open3d(target), o3d.utility.Vector2iVector(pairs), distance,
            registration.TransformationEstimationPointToPoint(False), options.ransac_n, checkers,
            registration.RANSACConvergenceCriteria(rounds, options.confidence),
        )
        iterations += rounds
        inliers = int(inlier_mask(source, target, result.transformation, distance).sum())
        if inliers > best_inliers:
            best, best_inliers = np.array(result.transformation), inliers
        needed = required_iterations(best_inliers / len(source), options.ransac_n, options.confidence)
        if iterations >= needed or time.perf_counter() >= deadline:
            break
    return best, iterations


def run(seeds: int) -> list[dict]:
    """One row per pair and descriptor."""
    rows = []
    for pair in PAIRS:
        truth = read_transform(DATA / pair.truth)
        clouds = [read_points(DATA / path) for path in (pair.source, pair.target)]
        for descriptor in ("fpfh", "dbenet"):
            config = descriptor_config(pair.preset, descriptor)
            source, target = (compute_features(cloud, config) for cloud in clouds)
            source_rows, target_rows = correspondences(source.descriptors, target.descriptors, config.match)
            matched = source.keypoints[source_rows], target.keypoints[target_rows]
            runs = {"ours": [], "Open3D": []}
            for seed in range(seeds):
                seeded = config.replace(ransac=dataclasses.replace(config.ransac, seed=seed))
                started = time.perf_counter()
                estimate = ransac(*matched, seeded)
                runs["ours"].append((time.perf_counter() - started, estimate.transformation, estimate.iterations))
                started = time.perf_counter()
                transformation, iterations = open3d_ransac(*matched, seeded)
                runs["Open3D"].append((time.perf_counter() - started, transformation, iterations))
            row = {"pair": pair.name, "descriptor": descriptor, "matches": len(source_rows)}
            for name, results in runs.items():
                row[f"{name} s"] = statistics.median(seconds for seconds, _, _ in results)
                row[f"{name} iterations"] = statistics.median(iterations for _, _, iterations in results)
                inliers = [int(inlier_mask(*matched, t, config.ransac_distance).sum()) for _, t, _ in results]
                row[f"{name} inliers"] = statistics.median(inliers)
                row[f"{name} successes"] = sum(is_success(pair.preset, t, truth)[2] for _, t, _ in results)
            row["ratio"] = row["ours s"] / row["Open3D s"]
            rows.append(row)
    return rows


def markdown(rows: list[dict], command: str, seeds: int, threads: int) -> str:
    columns = ["pair", "descriptor", "matches", "Open3D s", "ours s", "ratio", "Open3D iterations", "ours iterations",
               "Open3D inliers", "ours inliers", "Open3D successes", "ours successes"]
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        cells = []
        for column in columns:
            value = row[column]
            if column.endswith("successes"):
                value = f"{value} / {seeds}"
            elif isinstance(value, float):
                value = f"{value:.3f}" if column.endswith(" s") or column == "ratio" else f"{value:g}"
            cells.append(str(value))
        lines.append("| " + " | ".join(cells) + " |")
    ratios = [row["ratio"] for row in rows]
    geometric_mean = math.exp(sum(math.log(r) for r in ratios) / len(ratios))
    machine = (f"{platform.machine()}, {os.cpu_count()} CPU cores (shared), no GPU, torch {torch.__version__} "
               f"({threads} threads), Open3D {o3d.__version__}, load average {os.getloadavg()[0]:.1f} at the end")
    return (
        "# RANSAC benchmark: batched PyTorch RANSAC vs Open3D's, on the same matches\n\n"
        f"Command: `{command}`  \nMachine: {machine}  \n"
        f"Date: {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC\n\n"
        "Each pair's clouds are described once per descriptor and matched once (keypoint sampling + mutual "
        "nearest neighbours, as in `register()`); both RANSACs then run on those matches with the preset's "
        "settings (confidence 0.999, at most 100000 samples, 5 s budget, EdgeLength 0.9 + Distance checkers, "
        f"ransac_n 3 indoor / 4 outdoor) for seeds 0-{seeds - 1}. Seconds and iterations are medians over the "
        "seeds; `inliers` is the median number of matches within the inlier distance of the estimate; "
        "`successes` counts estimates within compare.py's criteria (indoor RE < 15 deg and TE < 0.3 m, KITTI "
        "RTE < 2 m and RRE < 5 deg). Ratio = ours / Open3D seconds (< 1: ours faster). The two RANSACs draw "
        "different samples, so single seeds differ; compare the counts.\n\n"
        + "\n".join(lines)
        + f"\n\nGeometric mean of the ratios: {geometric_mean:.2f}.\n"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="Markdown file to write")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2, help="torch threads (Open3D uses its OpenMP default)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    command = f".venv/bin/python bench/registration.py --seeds {args.seeds} --threads {args.threads}"
    text = markdown(run(args.seeds), command + (f" --out {args.out}" if args.out else ""), args.seeds, args.threads)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)


if __name__ == "__main__":
    main()
