"""Benchmark: feature matching, blocked torch products (``dbenet_core.matching``) against scipy's
cKDTree, on the descriptors of the shared real pairs.

Per pair and descriptor (dbenet with the shipped model, FPFH): both directions of the mutual
nearest-neighbour test with every keypoint and with the preset's sampled keypoints (indoor 10000,
outdoor 5000), timed in
the same process, interleaved (``--repeats`` medians); the reference is the k-d tree, so
``x kd-tree`` below 1 means the blocked products are faster. Agreement: the fraction of forward
and backward neighbours that the two methods pick alike (they differ only on ties).

    .venv/bin/python bench/matching.py --threads 2 --out docs/benchmarks/matching.md
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from dbenet_core.datasets.paths import shared_data_folder
from dbenet_core.features import compute_features
from dbenet_core.io import read_points
from dbenet_core.matching import nearest_neighbour_pairs
from dbenet_core.pointcloud import random_sample_indices
from dbenet_core.presets import preset

DATA = shared_data_folder()
PAIRS = (
    ("redkitchen 5->0", "3dmatch/redkitchen_0_5/cloud_bin_5.npy", "3dmatch/redkitchen_0_5/cloud_bin_0.npy", "indoor"),
    ("KITTI 1->0", "kitti/seq00_000000_000001/000001.bin", "kitti/seq00_000000_000001/000000.bin", "outdoor"),
)


def kd_tree_pairs(queries: np.ndarray, database: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward and backward nearest neighbours with scipy's cKDTree (all cores)."""
    _, forward = cKDTree(database).query(queries, workers=-1)
    _, backward = cKDTree(queries).query(database, workers=-1)
    return np.asarray(forward), np.asarray(backward)


def median_seconds(function, *arguments, repeats: int) -> tuple[float, tuple[np.ndarray, np.ndarray]]:
    """Median wall seconds of ``function(*arguments)`` and its last result."""
    seconds = []
    for _ in range(repeats):
        started = time.perf_counter()
        result = function(*arguments)
        seconds.append(time.perf_counter() - started)
    return float(np.median(seconds)), result


def run(repeats: int) -> list[list[object]]:
    rows = []
    for name, source_path, target_path, preset_name in PAIRS:
        for descriptor in ("dbenet", "fpfh"):
            config = preset(preset_name)
            config.descriptor.name = descriptor
            source = compute_features(read_points(DATA / source_path), config).descriptors
            target = compute_features(read_points(DATA / target_path), config).descriptors
            for keypoints in (None, config.match.num_keypoints):
                a = source[random_sample_indices(len(source), keypoints, 0)]
                b = target[random_sample_indices(len(target), keypoints, 0)]
                blocked_s, (forward, backward) = median_seconds(nearest_neighbour_pairs, a, b, repeats=repeats)
                tree_s, (tree_forward, tree_backward) = median_seconds(kd_tree_pairs, a, b, repeats=repeats)
                agreement = (np.mean(forward == tree_forward) + np.mean(backward == tree_backward)) / 2.0
                rows.append([name, descriptor, f"{len(a)} x {len(b)}", f"{blocked_s:.3f}", f"{tree_s:.3f}",
                             f"{blocked_s / tree_s:.3f}", f"{100.0 * agreement:.2f} %"])
    return rows


def markdown(rows: list[list[object]], command: str, threads: int) -> str:
    header = ["pair", "descriptor", "keypoints", "blocked torch s", "cKDTree s", "x kd-tree", "agreement"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return (
        "# Matching benchmark: blocked torch products vs scipy cKDTree\n\n"
        f"Command: `{command}`\n\n"
        f"Machine: {platform.machine()}, {os.cpu_count()} cores shared with other work, torch "
        f"{torch.__version__}, {threads} torch threads (the k-d tree uses every core). Both directions of the "
        "mutual test; dbenet descriptors are unit-norm 32-d (float32 products), FPFH 33-d histograms (float64).\n\n"
        + "\n".join(lines) + "\n"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    command = f".venv/bin/python bench/matching.py --threads {args.threads}" + (f" --out {args.out}" if args.out else "")
    text = markdown(run(args.repeats), command, args.threads)
    if args.out:
        args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
