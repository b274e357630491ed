"""A global fix: a described scan registered against the map's submaps with no prior pose.

The submaps are ranked by the mutual descriptor matches they share with a sample of the scan's
descriptors; the best ``candidates`` are registered (:func:`register_features`, no prior: every
pair gate applies, the ambiguity gate of :mod:`dbenet_core.modes` included). Between the best two
distinct accepted poses, judged on the same yardstick (their overlap with the whole map), the fix
is refused when the second nearly explains the scan as well: a repeated place.

Frames: poses T_map_sensor; a submap's registration gives T_submap_sensor; metres, degrees.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from dbenet_core.config import RegistrationConfig
from dbenet_core.features import Features
from dbenet_core.geometry import change_frame, invert_transform, motion_magnitude, transform_points, within
from dbenet_core.localization.localize_config import LocalizeConfig
from dbenet_core.localization.map_files import PriorMap
from dbenet_core.localization.submaps import Submap
from dbenet_core.matching import nearest_neighbour_pairs
from dbenet_core.pointcloud import random_sample_indices
from dbenet_core.registration import RegistrationResult, register_features


@dataclass
class Candidate:
    """One submap registered against: its ``submap`` index, ranking ``score`` (mutual matches), the
    ``result`` and, when accepted, the ``pose`` T_map_sensor and its ``map_overlap``."""

    submap: int
    score: int
    result: RegistrationResult
    pose: np.ndarray | None = None
    map_overlap: float = 0.0


@dataclass
class GlobalFix:
    """The outcome of a search: ``pose`` T_map_sensor and ``covariance`` (6x6, x y z roll pitch yaw
    on the left, map frame) when accepted, else None with the ``reason``; the ``candidates`` tried
    and the seconds per stage."""

    pose: np.ndarray | None
    covariance: np.ndarray | None
    reason: str | None
    candidates: list[Candidate] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def best(self) -> Candidate | None:
        accepted = [c for c in self.candidates if c.pose is not None]
        return max(accepted, key=lambda c: c.map_overlap) if accepted else None


def rank_submaps(scan: Features, submaps: list[Submap], sample: int, seed: int) -> list[tuple[int, int]]:
    """(submap index, mutual descriptor matches) for every submap, most matches first (ties by
    index), between ``sample`` of the scan's descriptors (seeded) and all of each submap's."""
    chosen = scan.descriptors[random_sample_indices(len(scan.descriptors), sample, seed)]
    scores = []
    for submap in submaps:
        forward, backward = nearest_neighbour_pairs(chosen, submap.features.descriptors)
        scores.append(int(np.sum(backward[forward] == np.arange(len(chosen)))))
    order = sorted(range(len(submaps)), key=lambda i: (-scores[i], i))
    return [(submaps[i].index, scores[i]) for i in order]


def map_overlap(prior_map: PriorMap, keypoints: np.ndarray, pose: np.ndarray, distance: float) -> float:
    """Fraction of ``keypoints`` [M, 3] (sensor frame) within ``distance`` m of a map point at ``pose``."""
    moved = transform_points(np.asarray(keypoints, dtype=np.float64), pose)
    found, _ = prior_map.tree.query(moved, distance_upper_bound=distance)
    return float(np.mean(np.isfinite(found))) if len(moved) else 0.0


def fix_covariance(covariance: np.ndarray, sigma: float, sigma_deg: float) -> np.ndarray:
    """``covariance`` (6x6, x y z roll pitch yaw) with each diagonal at least ``sigma``^2 (m^2) and
    ``sigma_deg``^2 (in rad^2): raising a diagonal keeps it positive semi-definite."""
    floor = np.r_[np.full(3, sigma**2), np.full(3, np.radians(sigma_deg)**2)]
    raised = np.array(covariance, dtype=np.float64)
    raised[np.diag_indices(6)] = np.maximum(np.diag(raised), floor)
    return raised


def overlap_distance(config: RegistrationConfig) -> float:
    """Metres: the distance a map overlap is measured at (the refinement's, else RANSAC's)."""
    return config.refine_distance if config.refine.method == "point_to_plane" else config.ransac_distance


def global_fix(scan: Features, submaps: list[Submap], prior_map: PriorMap, config: RegistrationConfig,
               localize: LocalizeConfig) -> GlobalFix:
    """Search the map for the scan (``scan``: its features, sensor frame): rank the submaps,
    register the best ``localize.candidates``, apply the map-overlap and ambiguity rules."""
    timings: dict[str, float] = {}
    started = time.perf_counter()
    ranked = rank_submaps(scan, submaps, localize.rank_keypoints, config.match.seed)[:localize.candidates]
    timings["rank"] = time.perf_counter() - started
    by_index = {submap.index: submap for submap in submaps}
    distance = overlap_distance(config)
    candidates = []
    stage = time.perf_counter()
    for index, score in ranked:
        submap = by_index[index]
        result = register_features(scan, submap.features, config)
        candidate = Candidate(index, score, result)
        if result.accepted:
            candidate.pose = submap.pose @ result.transformation
            candidate.map_overlap = map_overlap(prior_map, scan.keypoints, candidate.pose, distance)
        candidates.append(candidate)
    timings["register"] = time.perf_counter() - stage
    fix = GlobalFix(None, None, None, candidates, timings)
    best = fix.best
    if best is None:
        reasons = "; ".join(f"submap {c.submap}: {c.result.reason}" for c in candidates)
        fix.reason = f"no submap registered: {reasons}"
        return fix
    if best.map_overlap < localize.min_map_overlap:
        fix.reason = (f"best pose (submap {best.submap}) overlaps the map {best.map_overlap:.2f} < "
                      f"min_map_overlap {localize.min_map_overlap}")
        return fix
    rivals = [c for c in candidates if c.pose is not None
              and not within(invert_transform(best.pose) @ c.pose, localize.distinct)]
    if rivals:
        rival = max(rivals, key=lambda c: c.map_overlap)
        ratio = rival.map_overlap / max(best.map_overlap, 1e-12)
        if ratio > localize.max_ambiguity:
            rotation_deg, translation = motion_magnitude(invert_transform(best.pose) @ rival.pose)
            fix.reason = (f"ambiguous: submap {rival.submap}'s pose, {translation:.1f} m / {rotation_deg:.0f} deg from "
                          f"submap {best.submap}'s, overlaps the map {ratio:.2f} x as much > {localize.max_ambiguity}")
            return fix
    covariance = change_frame(best.result.covariance, by_index[best.submap].pose)
    fix.pose = best.pose
    fix.covariance = fix_covariance(covariance, max(localize.fix_sigma, config.ransac_distance), localize.fix_sigma_deg)
    return fix
