"""A global fix: a described scan registered against the map's submaps with no prior pose.

The submaps are ranked by the place search (:mod:`.place_search`: the scan's occupancy laid on
each submap's over every yaw and shift, a pose guess per submap); the best ``candidates`` are
registered in that order (:func:`register_features`, no prior: every pair gate applies; the
pair's own alias search of :mod:`dbenet_core.modes` only with ``localize.pair_alias_search``),
and the search stops at the first accepted. The repeated places, within the submap and
elsewhere in the map, are the place search's alignments that score nearly as well and lie apart
from the fix: each is aligned to the map by GICP, and the fix is refused when one of them, judged
on the same yardstick (the overlap with the whole map), nearly explains the scan as well. This
covers what the pair's alias search does (every shift at the estimate's yaw, within the pair),
over every yaw and the whole map, for one GICP run a rival.

Frames: poses T_map_sensor; a submap's registration gives T_submap_sensor; metres, degrees.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dbenet_core.config import RegistrationConfig
from dbenet_core.features import Features
from dbenet_core.geometry import change_frame, invert_transform, motion_magnitude, transform_points, within
from dbenet_core.localization.localize_config import LocalizeConfig
from dbenet_core.localization.map_files import PriorMap
from dbenet_core.localization.place_search import PlaceIndex, PlaceMatch
from dbenet_core.localization.submaps import Submap
from dbenet_core.pointcloud import overlap_fraction
from dbenet_core.registration import RegistrationResult, register_features


@dataclass
class Candidate:
    """A pose the search weighed: its ``submap`` index, place ``score``, the registration ``result``
    (None for a rival aligned by GICP) and, when it stands, the ``pose`` T_map_sensor and its
    ``map_overlap``."""

    submap: int
    score: float
    result: RegistrationResult | None
    pose: np.ndarray | None = None
    map_overlap: float = 0.0


@dataclass
class GlobalFix:
    """The outcome of a search: ``pose`` T_map_sensor and ``covariance`` (6x6, x y z roll pitch yaw
    on the left, map frame) when accepted, else None with the ``reason``; the ``candidates``
    registered, the ``rivals`` aligned, and the seconds per stage."""

    pose: np.ndarray | None
    covariance: np.ndarray | None
    reason: str | None
    candidates: list[Candidate] = field(default_factory=list)
    rivals: list[Candidate] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def best(self) -> Candidate | None:
        """The accepted registration (the search stops at the first)."""
        return next((c for c in self.candidates if c.pose is not None), None)


def map_overlap(prior_map: PriorMap, keypoints: np.ndarray, pose: np.ndarray, distance: float) -> float:
    """Fraction of ``keypoints`` [M, 3] (sensor frame) within ``distance`` m of a map point at ``pose``."""
    return overlap_fraction(prior_map.tree, transform_points(np.asarray(keypoints, dtype=np.float64), pose), distance)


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


Aligner = Callable[[np.ndarray], np.ndarray | None]
"""GICP of the scan onto the map from a guess T_map_sensor: the pose, or None when it fails."""


def global_fix(scan: Features, points: np.ndarray, places: PlaceIndex, submaps: list[Submap], prior_map: PriorMap,
               align: Aligner, config: RegistrationConfig, localize: LocalizeConfig) -> GlobalFix:
    """Search the map for the scan (``scan``: its features, ``points`` [N, 3]; sensor frame): rank
    the submaps (``places``), register the best ``localize.candidates`` until one is accepted,
    align its rivals (``align``), apply the map-overlap and ambiguity rules."""
    timings: dict[str, float] = {}
    started = time.perf_counter()
    ranked = places.search(points)
    timings["rank"] = time.perf_counter() - started
    by_index = {submap.index: submap for submap in submaps}
    fix = GlobalFix(None, None, None, timings=timings)
    stage = time.perf_counter()
    pair_config = config if localize.pair_alias_search else config.replace(
        gates=dataclasses.replace(config.gates, max_ambiguity=math.inf))
    first = {}
    for match in ranked:
        first.setdefault(match.submap, match)
    for match in list(first.values())[:localize.candidates]:
        submap = by_index[match.submap]
        candidate = Candidate(match.submap, match.score, register_features(scan, submap.features, pair_config))
        fix.candidates.append(candidate)
        if candidate.result.accepted:
            candidate.pose = submap.pose @ candidate.result.transformation
            candidate.map_overlap = map_overlap(prior_map, scan.keypoints, candidate.pose, overlap_distance(config))
            break
    timings["register"] = time.perf_counter() - stage
    best = fix.best
    if best is None:
        reasons = "; ".join(f"submap {c.submap}: {c.result.reason}" for c in fix.candidates)
        fix.reason = f"no submap registered: {reasons}"
        return fix
    if best.map_overlap < localize.min_map_overlap:
        fix.reason = (f"best pose (submap {best.submap}) overlaps the map {best.map_overlap:.2f} < "
                      f"min_map_overlap {localize.min_map_overlap}")
        return fix
    stage = time.perf_counter()
    fix.rivals = rivals(best.pose, ranked, align,
                        lambda pose: map_overlap(prior_map, scan.keypoints, pose, overlap_distance(config)), localize)
    timings["rivals"] = time.perf_counter() - stage
    if fix.rivals:
        rival = max(fix.rivals, key=lambda c: c.map_overlap)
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


def rivals(pose: np.ndarray, ranked: list[PlaceMatch], align: Aligner, measure: Callable[[np.ndarray], float],
           localize: LocalizeConfig) -> list[Candidate]:
    """The ``localize.max_rivals`` best place guesses that score at least ``rival_score`` of the best
    and lie apart (``localize.distinct``) from ``pose`` (T_map_sensor) and from each other, aligned
    to the map (``align``); those that still lie apart from ``pose`` and from each other once
    aligned, with their map overlap (``measure``)."""
    floor = localize.rival_score * ranked[0].score
    found: list[Candidate] = []
    tried: list[np.ndarray] = [pose]
    for match in ranked:
        if match.score < floor or len(tried) > localize.max_rivals:
            break
        if any(within(invert_transform(seen) @ match.pose, localize.distinct) for seen in tried):
            continue
        tried.append(match.pose)
        aligned = align(match.pose)
        if aligned is not None and not any(within(invert_transform(seen) @ aligned, localize.distinct)
                                           for seen in [pose] + [c.pose for c in found]):
            found.append(Candidate(match.submap, match.score, None, aligned, measure(aligned)))
    return found
