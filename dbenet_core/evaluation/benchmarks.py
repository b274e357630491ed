"""Benchmark runners: 3DMatch / 3DLoMatch, KITTI odometry pairs, and a list of file pairs.

Each runner registers with :func:`dbenet_core.registration.register`, shows tqdm progress, and
returns a :class:`BenchmarkReport` (protocol, one row per scene / sequence / pair, summary) that
renders as Markdown and JSON. Transforms are ``T_target_source`` in metres.
"""

from __future__ import annotations

import dataclasses
import json
import platform
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
from tqdm import tqdm

from dbenet_core.config import RegistrationConfig
from dbenet_core.datasets.threedmatch import ThreeDMatchError, ThreeDMatchTest
from dbenet_core.evaluation.metrics import (
    PAIR_MAX_ROTATION_DEG,
    PAIR_MAX_TRANSLATION,
    PairOutcome,
    feature_match_recall,
    inlier_ratio,
    kitti_errors,
    kitti_success,
    registration_recall,
    threedmatch_rmse_squared,
)
from dbenet_core.features import Features, compute_features
from dbenet_core.geometry import invert_transform, transform_errors
from dbenet_core.io import read_points, read_transform
from dbenet_core.io_records import PointCloudIOError
from dbenet_core.matching import correspondences
from dbenet_core.registration import RegistrationResult, register, register_features


@dataclass
class BenchmarkReport:
    """A benchmark's protocol (settings stated with the numbers), per-scene / per-pair rows and summary."""

    name: str
    protocol: dict[str, Any]
    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    config: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe content."""
        return dataclasses.asdict(self)

    def to_markdown(self) -> str:
        """The report as Markdown: protocol list, rows table, summary table."""
        protocol = "\n".join(f"- {key}: {value}" for key, value in self.protocol.items())
        return f"## {self.name}\n\n{protocol}\n\n{_table(self.rows)}\n\n{_table([self.summary])}\n"

    def write(self, folder: str | Path) -> tuple[Path, Path]:
        """Write ``<folder>/<name>.md`` and ``<folder>/<name>.json``; returns both paths."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        stem = self.name.lower().replace(" ", "_")
        markdown, data = folder / f"{stem}.md", folder / f"{stem}.json"
        markdown.write_text(self.to_markdown())
        data.write_text(json.dumps(self.to_dict(), indent=2))
        return markdown, data


def _table(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return "(no rows)"
    columns = list(rows[0])
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_cell(row.get(column)) for column in columns) + " |" for row in rows]
    return "\n".join(lines)


def _cell(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def _machine() -> str:
    import os

    return f"{platform.machine()}, {os.cpu_count()} CPU cores, {platform.python_implementation()} {platform.python_version()}"


def _mean(values: Iterable[float]) -> float:
    values = list(values)
    return float(np.mean(values)) if values else float("nan")


def evaluate_3dmatch(
    root: str | Path,
    config: RegistrationConfig,
    benchmark: str = "3DMatch",
    scenes: list[str] | None = None,
    max_pairs: int | None = None,
    progress: bool = True,
) -> BenchmarkReport:
    """3DMatch / 3DLoMatch: per scene FMR (IR > 5 %), IR (matches within 10 cm under GT; one-way
    nearest neighbours source -> target over the sampled keypoints, the FCGF protocol, whatever
    ``config.match.mutual`` says; registration keeps the configured matching) over all pairs, RR (gt.info RMSE proxy <= 0.2 m) over non-consecutive pairs; summaries average the scenes.
    ``config.match.num_keypoints`` random keypoints (seeded) per fragment, as :func:`register`
    samples them; ``max_pairs`` caps pairs per scene."""
    dataset = ThreeDMatchTest(root, benchmark)
    num_keypoints = config.match.num_keypoints
    one_way = dataclasses.replace(config.match, mutual=False)
    chosen = dataset.scenes if scenes is None else scenes
    unknown = sorted(set(chosen) - set(dataset.scenes))
    if unknown:
        raise ThreeDMatchError(f"scenes not in {dataset.benchmark_dir}: {unknown}")
    rows, outcomes = [], []
    for scene in chosen:
        pairs = dataset.pairs(scene)[:max_pairs]
        features: dict[int, Features] = {}
        scene_outcomes, seconds = [], []
        for pair in tqdm(pairs, desc=f"{benchmark} {scene}", disable=not progress):
            if pair.information is None:
                raise ThreeDMatchError(f"{benchmark}/{scene}: no gt.info entry for pair {pair.i} {pair.j}")
            for index in (pair.i, pair.j):
                if index not in features:
                    features[index] = compute_features(dataset.fragment(scene, index), config, f"{scene} cloud_bin_{index}")
            source, target = features[pair.j], features[pair.i]
            result = register_features(source, target, config)
            rotation_error, translation_error = transform_errors(result.transformation, pair.transformation)
            source_indices, target_indices = correspondences(source.descriptors, target.descriptors, one_way)
            scene_outcomes.append(
                PairOutcome(
                    scene, pair.i, pair.j,
                    inlier_ratio(source.keypoints[source_indices], target.keypoints[target_indices], pair.transformation),
                    threedmatch_rmse_squared(result.transformation, pair.transformation, pair.information),
                    rotation_error, translation_error,
                )
            )
            seconds.append(result.timings["total"])
        scene_recall, _ = registration_recall(scene_outcomes)
        rows.append(
            {
                "scene": scene,
                "pairs": len(scene_outcomes),
                "FMR": feature_match_recall(o.inlier_ratio for o in scene_outcomes),
                "IR": _mean(o.inlier_ratio for o in scene_outcomes),
                "RR": scene_recall,
                "registration_s": _mean(seconds),
            }
        )
        outcomes.extend(scene_outcomes)
    recall, _ = registration_recall(outcomes)
    summary = {
        "scenes": len(rows),
        "pairs": len(outcomes),
        "FMR": _mean(row["FMR"] for row in rows),
        "IR": _mean(row["IR"] for row in rows),
        "RR": recall,
        "registration_s": _mean(row["registration_s"] for row in rows),
    }
    protocol = {
        "benchmark": benchmark,
        "keypoints": num_keypoints if num_keypoints is not None else "all",
        "descriptor": config.descriptor.name,
        "FMR / IR": "IR = fraction of one-way nearest-neighbour matches (source -> target, sampled keypoints, "
        "no mutual filter) within 0.1 m under GT; FMR = pairs with IR > 0.05; all pairs",
        "matching for registration": f"mutual filter {'on' if config.match.mutual else 'off'}",
        "RR": "e^T info e / info[0,0] <= 0.2^2 over non-consecutive pairs, mean of per-scene recall",
        "pairs per scene": max_pairs if max_pairs is not None else "all",
        "machine": _machine(),
    }
    return BenchmarkReport(f"{benchmark} evaluation", protocol, rows, summary, config.to_dict())


def kitti_pairs(positions: np.ndarray, min_distance: float = 10.0) -> list[tuple[int, int]]:
    """Frame pairs ``(i, j)`` with ``j`` the first frame at least ``min_distance`` m from ``i``;
    the next pair starts after ``j`` (the FCGF / Predator KITTI protocol)."""
    pairs, first = [], 0
    while first < len(positions):
        distances = np.linalg.norm(positions[first + 1 :] - positions[first], axis=1)
        far = np.nonzero(distances >= min_distance)[0]
        if len(far) == 0:
            break
        second = first + 1 + int(far[0])
        pairs.append((first, second))
        first = second + 1
    return pairs


def evaluate_kitti(
    root: str | Path,
    sequences: list[str],
    config: RegistrationConfig,
    min_distance: float = 10.0,
    max_pairs: int | None = None,
    progress: bool = True,
) -> BenchmarkReport:
    """KITTI odometry: pairs at least ``min_distance`` m apart (source = later scan j, target = i,
    GT ``T_velo_i_velo_j`` from the official poses); RTE (m) / RRE (deg) / success (RTE < 2 m and
    RRE < 5 deg); mean errors over successful pairs."""
    from dbenet_core.datasets.kitti import KittiError, KittiSequence

    rows, all_errors = [], []
    for sequence in sequences:
        kitti = KittiSequence.load(root, sequence)
        if kitti.poses_velo is None:
            raise KittiError(f"sequence {sequence} under {root} has no poses; the benchmark needs ground truth")
        poses = kitti.poses_velo
        pairs = kitti_pairs(poses[:, :3, 3], min_distance)[:max_pairs]
        errors = []
        for first, second in tqdm(pairs, desc=f"KITTI {sequence}", disable=not progress):
            result = register(kitti.scan(second)[:, :3], kitti.scan(first)[:, :3], config)
            truth = invert_transform(poses[first]) @ poses[second]
            errors.append((*kitti_errors(result.transformation, truth), result.timings["total"]))
        rows.append({"sequence": sequence, **_kitti_summary(errors)})
        all_errors.extend(errors)
    protocol = {
        "pairs": f"first later scan at least {min_distance} m away, non-overlapping pairs",
        "ground truth": "official KITTI poses (not ICP-refined)",
        "success": "RTE < 2 m and RRE < 5 deg; RTE / RRE are means over successful pairs",
        "descriptor": config.descriptor.name,
        "pairs per sequence": max_pairs if max_pairs is not None else "all",
        "machine": _machine(),
    }
    return BenchmarkReport("KITTI evaluation", protocol, rows, {"sequences": len(rows), **_kitti_summary(all_errors)}, config.to_dict())


def _kitti_summary(errors: list[tuple[float, float, float]]) -> dict[str, Any]:
    successful = [(rte, rre) for rte, rre, _ in errors if kitti_success(rte, rre)]
    return {
        "pairs": len(errors),
        "success": len(successful) / len(errors) if errors else 0.0,
        "RTE_cm": 100.0 * _mean(rte for rte, _ in successful),
        "RRE_deg": _mean(rre for _, rre in successful),
        "registration_s": _mean(seconds for _, _, seconds in errors),
    }


@dataclass
class PairRow:
    """One row of a pair list: source and target clouds and the ground-truth ``T_target_source`` file."""

    source: Path
    target: Path
    ground_truth: Path


def read_pair_list(path: str | Path) -> list[PairRow]:
    """Rows ``SOURCE TARGET GROUND_TRUTH`` (whitespace separated, ``#`` comments); relative paths
    are relative to the list file's folder."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as error:
        raise PointCloudIOError(f"cannot read pair list {path}: {error}") from None
    rows = []
    for number, line in enumerate(lines, start=1):
        fields = line.split("#", 1)[0].split()
        if not fields:
            continue
        if len(fields) != 3:
            raise PointCloudIOError(f"{path}:{number}: expected 'SOURCE TARGET GROUND_TRUTH', found {len(fields)} fields")
        rows.append(PairRow(*(path.parent / field_path for field_path in fields)))
    if not rows:
        raise PointCloudIOError(f"{path}: no pairs listed")
    return rows


def evaluate_pairs(
    list_path: str | Path,
    config: RegistrationConfig | Callable[[np.ndarray, np.ndarray], tuple[str, RegistrationConfig]],
    max_rotation_deg: float = PAIR_MAX_ROTATION_DEG,
    max_translation: float = PAIR_MAX_TRANSLATION,
    progress: bool = True,
) -> BenchmarkReport:
    """Register every listed pair; a pair succeeds when rotation error < ``max_rotation_deg`` and
    translation error < ``max_translation`` (m) against its ground truth. ``config`` is one
    configuration for every pair, or a function of (source, target) points returning the preset's
    name and the configuration for that pair (``--preset auto``); the rows name it."""
    rows, configs = [], []
    for pair in tqdm(read_pair_list(list_path), desc="pairs", disable=not progress):
        truth = read_transform(pair.ground_truth)
        source, target = read_points(pair.source), read_points(pair.target)
        name, pair_config = ("", config) if isinstance(config, RegistrationConfig) else config(source, target)
        result = register(source, target, pair_config)
        rows.append({**({"preset": name} if name else {}), **_pair_row(pair, result, truth, max_rotation_deg, max_translation)})
        configs.append(pair_config)
    summary = {
        "pairs": len(rows),
        "success": _mean(float(row["success"]) for row in rows),
        "accepted": _mean(float(row["accepted"]) for row in rows),
        "median_rotation_error_deg": float(np.median([row["rotation_error_deg"] for row in rows])),
        "median_translation_error_m": float(np.median([row["translation_error_m"] for row in rows])),
    }
    protocol = {
        "list": str(list_path),
        "success": f"rotation error < {max_rotation_deg} deg and translation error < {max_translation} m",
        "descriptor": ", ".join(sorted({pair_config.descriptor.name for pair_config in configs})),
        "machine": _machine(),
    }
    return BenchmarkReport("Pair list evaluation", protocol, rows, summary, configs[0].to_dict() if all(c == configs[0] for c in configs) else {})


def _pair_row(pair: PairRow, result: RegistrationResult, truth: np.ndarray, max_rotation_deg: float, max_translation: float) -> dict[str, Any]:
    rotation_error, translation_error = transform_errors(result.transformation, truth)
    return {
        "source": pair.source.name,
        "target": pair.target.name,
        "accepted": result.accepted,
        "success": rotation_error < max_rotation_deg and translation_error < max_translation,
        "rotation_error_deg": rotation_error,
        "translation_error_m": translation_error,
        "fitness": result.fitness,
        "num_inliers": result.num_inliers,
        "registration_s": result.timings["total"],
    }
