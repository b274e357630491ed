"""Pseudo ground truth for ``dbenet adapt``: a trajectory, training pairs on it, and their checks.

Without a pose source the trajectory is sequential registration with ICP refinement
(:class:`dbenet_core.odometry.Odometry` with ``tracking="learned"``: the global registration on
every scan); a run of
rejections starts a new segment, and poses are compared only within a segment. Candidate pairs are
scans ``min_distance``-``max_distance`` metres apart under the trajectory, both in the training part
or both in the kept-out part. Each candidate is registered directly (``register_features`` of the two
scans with ``prior=chained``) and kept when the registration is accepted, its fitness (overlap) reaches
``min_overlap`` and it agrees with the chained transform within ``max_translation_factor`` x voxel
and ``max_rotation_deg``; the direct, ICP-refined estimate is the pair's pseudo label. Then every
triplet (i, j, k) of kept pairs must close (``T_kj T_ji`` against ``T_ki`` within twice those
tolerances); a pair in more failing than closing triplets is dropped (SGP's verifier, DESIGN 2.5).
Frames: ``T_world_sensor`` poses, ``T_target_source`` pairs; metres, degrees.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dbenet_core.config import OdometryConfig, RegistrationConfig
from dbenet_core.features import Features, compute_features
from dbenet_core.geometry import invert_transform, transform_errors
from dbenet_core.odometry import Odometry
from dbenet_core.registration import register_features

FEATURE_CACHE = 64
# The scans an unlabelled bag yields may be sparse and uneven: the prior is kept (gated) across this
# many periods of the stream.
PRIOR_PERIODS = 20.0
LEARNED_ODOMETRY = OdometryConfig(tracking="learned", gap_periods=PRIOR_PERIODS)


@dataclass
class PairCheckConfig:
    """Pair selection and checks. Distances in metres (None: 2-10 m for LiDAR, 0.3-2 m for depth
    data), tolerances as multiples of the voxel and in degrees; ``pairs_per_scan`` partners are
    taken per scan, spread over the distance range."""

    min_distance: float | None = None
    max_distance: float | None = None
    pairs_per_scan: int = 3
    min_overlap: float = 0.3
    max_translation_factor: float = 1.0
    max_rotation_deg: float = 2.0


DISTANCE_RANGE = {"outdoor": (2.0, 10.0), "indoor": (0.3, 2.0)}


@dataclass
class PseudoTrajectory:
    """Poses ``T_world_sensor`` [K, 4, 4] of scans ``indices`` [K], their ``segments`` [K] (poses of
    different segments are unrelated) and where they came from."""

    indices: np.ndarray
    poses: np.ndarray
    segments: np.ndarray
    source: str


@dataclass
class CheckedPair:
    """A pair of scans (indices into the bag's scans) with its pseudo label ``T_target_source``."""

    source: int
    target: int
    T_target_source: np.ndarray
    distance: float
    fitness: float
    held_out: bool


@dataclass
class PairSummary:
    """How many candidate pairs each check removed, and how many survived in each part."""

    candidates: int = 0
    rejected_registration: int = 0
    low_overlap: int = 0
    disagreeing: int = 0
    failed_triplets: int = 0
    training: int = 0
    held_out: int = 0
    triplets_checked: int = 0
    rejections: dict = field(default_factory=dict)

    @property
    def survived(self) -> int:
        return self.training + self.held_out


def sequential_trajectory(points: list[np.ndarray], stamps: np.ndarray, config: RegistrationConfig,
                          progress: bool = True) -> PseudoTrajectory:
    """Scan-to-scan registration of every scan (``tracking="learned"``, the constant-velocity prior
    kept across gaps of up to ``PRIOR_PERIODS`` periods); scans that were never registered get no pose."""
    odometry = Odometry(config, LEARNED_ODOMETRY)
    indices, poses, segments, segment = [], [], [], 0
    for index, cloud in enumerate(tqdm(points, desc="pseudo poses", unit="scan", disable=not progress)):
        step = odometry.register_frame(cloud, float(stamps[index]))
        segment += int(step.reinitialized)
        if step.accepted or step.reinitialized:
            indices.append(index)
            poses.append(step.pose)
            segments.append(segment)
    return PseudoTrajectory(np.asarray(indices), np.asarray(poses), np.asarray(segments),
                            f"sequential registration ({config.descriptor.name}, ICP refined)")


def candidate_pairs(trajectory: PseudoTrajectory, held_out: np.ndarray, checks: PairCheckConfig,
                    distance_range: tuple[float, float]) -> list[tuple[int, int, np.ndarray, float]]:
    """(source, target, chained T_target_source, distance m) of scans ``distance_range`` apart in the
    same segment and the same part (``held_out`` [T] flags per bag scan): per scan, the nearest
    partner, ``pairs_per_scan`` spread over the range, and the pair that closes the triplet of the
    scan, its nearest partner and that partner's nearest partner (so that triplets can be checked)."""
    low, high = distance_range
    positions = trajectory.poses[:, :3, 3]
    partners = []
    for a in range(len(trajectory.indices)):
        later = np.arange(a + 1, len(trajectory.indices))
        same = later[(trajectory.segments[later] == trajectory.segments[a])
                     & (held_out[trajectory.indices[later]] == held_out[trajectory.indices[a]])]
        distances = np.linalg.norm(positions[same] - positions[a], axis=1)
        partners.append(same[(distances >= low) & (distances <= high)])
    chosen: dict[tuple[int, int], None] = {}
    for a, candidates in enumerate(partners):
        if len(candidates) == 0:
            continue
        spread = np.unique(np.round(np.linspace(0, len(candidates) - 1, min(checks.pairs_per_scan, len(candidates)))))
        chosen.update({(a, int(b)): None for b in candidates[spread.astype(int)]})
        nearest = int(candidates[0])
        if len(partners[nearest]) and int(partners[nearest][0]) in candidates:
            chosen[(a, int(partners[nearest][0]))] = None
    return [(int(trajectory.indices[a]), int(trajectory.indices[b]),
             invert_transform(trajectory.poses[b]) @ trajectory.poses[a],
             float(np.linalg.norm(positions[b] - positions[a]))) for a, b in chosen]


class _FeatureCache:
    """Features of recently used scans (pairs are local in the bag, so a small cache suffices)."""

    def __init__(self, points: list[np.ndarray], config: RegistrationConfig) -> None:
        self.points, self.config, self._cache = points, config, OrderedDict()

    def __call__(self, index: int) -> Features:
        if index not in self._cache:
            self._cache[index] = compute_features(self.points[index], self.config, f"scan {index}")
            if len(self._cache) > FEATURE_CACHE:
                self._cache.popitem(last=False)
        self._cache.move_to_end(index)
        return self._cache[index]


def _agrees(T_a: np.ndarray, T_b: np.ndarray, max_translation: float, max_rotation_deg: float) -> bool:
    rotation, translation = transform_errors(T_a, T_b)
    return rotation <= max_rotation_deg and translation <= max_translation


def check_pairs(points: list[np.ndarray], candidates: list[tuple[int, int, np.ndarray, float]], held_out: np.ndarray,
                config: RegistrationConfig, checks: PairCheckConfig, progress: bool = True
                ) -> tuple[list[CheckedPair], PairSummary]:
    """Register every candidate directly and keep the consistent ones (module docstring)."""
    summary = PairSummary(candidates=len(candidates))
    features = _FeatureCache(points, config)
    max_translation = checks.max_translation_factor * config.voxel_size
    kept: dict[tuple[int, int], CheckedPair] = {}
    for source, target, chained, distance in tqdm(candidates, desc="check pairs", unit="pair", disable=not progress):
        result = register_features(features(source), features(target), config, prior=chained)
        if not result.accepted:
            summary.rejected_registration += 1
            reason = str(result.reason).split(":")[0]
            summary.rejections[reason] = summary.rejections.get(reason, 0) + 1
        elif result.fitness < checks.min_overlap:
            summary.low_overlap += 1
        elif not _agrees(result.transformation, chained, max_translation, checks.max_rotation_deg):
            summary.disagreeing += 1
        else:
            kept[(source, target)] = CheckedPair(source, target, result.transformation, distance, result.fitness,
                                                 bool(held_out[source]))
    closing = _triplet_votes(kept, 2.0 * max_translation, 2.0 * checks.max_rotation_deg, summary)
    survivors = [pair for key, pair in kept.items() if closing.get(key, 0) >= 0]
    summary.failed_triplets = len(kept) - len(survivors)
    summary.held_out = sum(pair.held_out for pair in survivors)
    summary.training = len(survivors) - summary.held_out
    return survivors, summary


def _triplet_votes(kept: dict[tuple[int, int], CheckedPair], max_translation: float, max_rotation_deg: float,
                   summary: PairSummary) -> dict[tuple[int, int], int]:
    """Per pair: closing minus failing triplets (i, j, k) it belongs to."""
    votes: dict[tuple[int, int], int] = {}
    targets: dict[int, list[int]] = {}
    for source, target in kept:
        targets.setdefault(source, []).append(target)
    for i, js in targets.items():
        for j in js:
            for k in targets.get(j, []):
                if (i, k) not in kept:
                    continue
                chained = kept[(j, k)].T_target_source @ kept[(i, j)].T_target_source
                vote = 1 if _agrees(chained, kept[(i, k)].T_target_source, max_translation, max_rotation_deg) else -1
                summary.triplets_checked += 1
                for key in ((i, j), (j, k), (i, k)):
                    votes[key] = votes.get(key, 0) + vote
    return votes


def save_pseudo_ground_truth(path: Path, key: str, trajectory: PseudoTrajectory, pairs: list[CheckedPair],
                             summary: PairSummary) -> None:
    """Write the trajectory, the checked pairs and their summary to ``path`` (JSON, atomically), under
    ``key`` (what they were computed from: bag, topic, model, settings)."""
    record = {"key": key,
              "trajectory": {"indices": trajectory.indices.tolist(), "poses": trajectory.poses.tolist(),
                             "segments": trajectory.segments.tolist(), "source": trajectory.source},
              "pairs": [{**dataclasses.asdict(pair), "T_target_source": pair.T_target_source.tolist()} for pair in pairs],
              "summary": dataclasses.asdict(summary)}
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps(record))
    os.replace(partial, path)


def load_pseudo_ground_truth(path: Path, key: str) -> tuple[PseudoTrajectory, list[CheckedPair], PairSummary] | None:
    """What :func:`save_pseudo_ground_truth` wrote to ``path`` under ``key``; None when the file is
    absent, unreadable or was written under another key (a different bag or configuration)."""
    try:
        record = json.loads(path.read_text())
        if record.get("key") != key:
            return None
        saved = record["trajectory"]
        trajectory = PseudoTrajectory(np.asarray(saved["indices"], dtype=int), np.asarray(saved["poses"], dtype=float).reshape(-1, 4, 4),
                                      np.asarray(saved["segments"], dtype=int), saved["source"])
        pairs = [CheckedPair(**{**pair, "T_target_source": np.asarray(pair["T_target_source"], dtype=float)})
                 for pair in record["pairs"]]
        return trajectory, pairs, PairSummary(**record["summary"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
