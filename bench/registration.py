"""Registration speed and accuracy on the real shared pairs (FPFH descriptor), with references
measured in the same run.

For each pair: the time of matching + RANSAC of ``dbenet_core.registration.register`` (real
confidence 0.999, rounds, time budget) against (a) Open3D's own feature-matching RANSAC with the
same features and criteria, and (b) the peers' old-style criteria ``(50000, 1000)``, which on
Open3D >= 0.12 mean 50000 iterations at confidence 1.0 (no early stop). Writes a Markdown table.

    .venv/bin/python bench/registration.py --out docs/benchmarks/registration.md
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time
from pathlib import Path

import numpy as np
import open3d as o3d

from dbenet_core.config import preset
from dbenet_core.geometry import to_open3d, transform_errors
from dbenet_core.io import read_points, read_transform
from dbenet_core.registration import compute_features, register

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
PAIRS = [
    ("3DMatch demo", "3dmatch/geotransformer_demo/src.npy", "3dmatch/geotransformer_demo/ref.npy", "3dmatch/geotransformer_demo/gt.npy", "indoor"),
    ("redkitchen 5->0", "3dmatch/redkitchen_0_5/cloud_bin_5.npy", "3dmatch/redkitchen_0_5/cloud_bin_0.npy", "3dmatch/redkitchen_0_5/gt_T_5_to_0.txt", "indoor"),
    ("KITTI 1->0", "kitti/seq00_000000_000001/000001.bin", "kitti/seq00_000000_000001/000000.bin", "kitti/seq00_000000_000001/T_velo1_to_velo0_icp.txt", "outdoor"),
]


def open3d_feature_ransac(source, target, config) -> tuple[np.ndarray, float]:
    """Open3D registration_ransac_based_on_feature_matching (mutual filter, the config's criteria)
    on the same keypoints / descriptors; returns (transform, seconds including its matching)."""
    registration = o3d.pipelines.registration
    features = []
    for item in (source, target):
        feature = registration.Feature()
        feature.data = item.descriptors.T.astype(np.float64)
        features.append(feature)
    distance = config.ransac_distance
    o3d.utility.random.seed(config.ransac.seed)
    started = time.perf_counter()
    result = registration.registration_ransac_based_on_feature_matching(
        to_open3d(source.keypoints), to_open3d(target.keypoints), features[0], features[1], True, distance,
        registration.TransformationEstimationPointToPoint(False), config.ransac.ransac_n, _checkers(config),
        registration.RANSACConvergenceCriteria(config.ransac.max_iterations, config.ransac.confidence),
    )
    return np.array(result.transformation), time.perf_counter() - started


def old_style_ransac(source_matched, target_matched, config) -> tuple[np.ndarray, float]:
    """Open3D correspondence RANSAC with the peers' old-style criteria (50000, 1000): on Open3D
    >= 0.12, 50000 iterations at confidence 1.0 (no early stop); returns (transform, seconds)."""
    registration = o3d.pipelines.registration
    pairs = np.repeat(np.arange(len(source_matched), dtype=np.int32)[:, None], 2, axis=1)
    o3d.utility.random.seed(config.ransac.seed)
    started = time.perf_counter()
    result = registration.registration_ransac_based_on_correspondence(
        to_open3d(source_matched), to_open3d(target_matched), o3d.utility.Vector2iVector(pairs), config.ransac_distance,
        registration.TransformationEstimationPointToPoint(False), config.ransac.ransac_n, _checkers(config),
        registration.RANSACConvergenceCriteria(50000, 1000),
    )
    return np.array(result.transformation), time.perf_counter() - started


def _checkers(config):
    registration = o3d.pipelines.registration
    return [
        registration.CorrespondenceCheckerBasedOnEdgeLength(config.ransac.edge_length_threshold),
        registration.CorrespondenceCheckerBasedOnDistance(config.ransac_distance),
    ]


def _errors(transformation: np.ndarray, truth: np.ndarray) -> str:
    return "%.2f deg / %.3f m" % transform_errors(transformation, truth)


def run(repeats: int) -> list[dict]:
    rows = []
    for name, source_path, target_path, truth_path, preset_name in PAIRS:
        config = preset(preset_name)
        config = config.replace(descriptor=dataclasses.replace(config.descriptor, name="fpfh"))
        truth = read_transform(DATA / truth_path)
        source = compute_features(read_points(DATA / source_path), config)
        target = compute_features(read_points(DATA / target_path), config)
        results = [register(None, None, config, source_features=source, target_features=target) for _ in range(repeats)]
        matching_s = float(np.median([result.timings["matching"] for result in results]))
        ransac_s = float(np.median([result.timings["ransac"] for result in results]))
        mask = results[0].inlier_mask
        old_style, old_style_s = old_style_ransac(results[0].source_keypoints, results[0].target_keypoints, config)
        pipeline, pipeline_s = open3d_feature_ransac(source, target, config)
        rows.append({
            "pair": name,
            "keypoints": f"{len(source.keypoints)} / {len(target.keypoints)}",
            "matches (inliers)": f"{results[0].num_correspondences} ({int(mask.sum())})",
            "ours matching s": matching_s,
            "ours RANSAC s": ransac_s,
            "old-style RANSAC s": old_style_s,
            "RANSAC ratio": ransac_s / old_style_s,
            "Open3D feature RANSAC s": pipeline_s,
            "total ratio": (matching_s + ransac_s) / pipeline_s,
            "ours RE / TE": _errors(results[0].transformation, truth),
            "old-style RE / TE": _errors(old_style, truth),
            "Open3D RE / TE": _errors(pipeline, truth),
        })
    return rows


def markdown(rows: list[dict], command: str) -> str:
    columns = list(rows[0])
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        lines.append("| " + " | ".join(f"{row[c]:.3f}" if isinstance(row[c], float) else str(row[c]) for c in columns) + " |")
    machine = f"{platform.machine()}, {os.cpu_count()} CPU cores (shared), no GPU, Open3D {o3d.__version__}"
    return (
        "# Registration benchmark (FPFH descriptor, matching + RANSAC)\n\n"
        f"Command: `{command}`\n\nMachine: {machine}\n\n"
        "Wall seconds on precomputed FPFH features (ours: median over repeats). RANSAC ratio: ours (confidence 0.999, "
        "rounds of 5000, 5 s budget) / Open3D correspondence RANSAC with old-style criteria (50000, 1000) on the same "
        "matches. Total ratio: ours (mutual matching + RANSAC) / Open3D registration_ransac_based_on_feature_matching "
        "(mutual filter, same criteria as ours). Ratios < 1 mean ours is faster. RE / TE: rotation / translation "
        "error against the ground truth. The machine was shared with other jobs (load average about 10 on 2 cores), "
        "so absolute seconds are inflated; the ratios come from the same run.\n\n"
        + "\n".join(lines) + "\n"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="Markdown file to write")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    text = markdown(run(args.repeats), ".venv/bin/python bench/registration.py" + (f" --out {args.out}" if args.out else ""))
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)


if __name__ == "__main__":
    main()
