"""Localisation in a prior map from any start pose: a global fix (:mod:`.global_fix`) when the pose
is unknown, scan-to-map tracking (:mod:`.map_tracking`) between fixes, a periodic learned check of
the tracked pose (in line, or on a worker thread whose outcome a later scan takes), and a new
global search when tracking fails or the check disagrees.

States: ``searching`` (never localised since the start), ``localised`` (this scan has a pose),
``lost`` (was localised; no pose for this scan). A pose is returned only when accepted: by the
global search's gates and ambiguity rule, or by tracking's health checks and jump gate.

Frames: poses T_map_sensor (4x4, metres); covariances 6x6 over (x, y, z, roll, pitch, yaw) of a
small motion on the left, in the map frame (m^2, rad^2); stamps and timings in seconds.
"""

from __future__ import annotations

import time
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from dbenet_core.config import OdometryConfig, RegistrationConfig
from dbenet_core.features import Features, RegistrationError, compute_features, validate_points
from dbenet_core.geometry import invert_transform, motion_magnitude, within
from dbenet_core.localization.description import DescribedMap
from dbenet_core.localization.global_fix import GlobalFix, fix_covariance, global_fix, overlap_distance
from dbenet_core.localization.localize_config import LocalizeConfig
from dbenet_core.localization.map_files import PriorMap
from dbenet_core.localization.map_tracking import MapTrack, MapTracker
from dbenet_core.localization.place_search import PlaceIndex
from dbenet_core.localization.submaps import Submap
from dbenet_core.odometry.checks import check_runner
from dbenet_core.registration import register_features

MAX_RANGE_FACTOR = 10.0
"""x the preset's maximum range: a scan whose median point lies further from the sensor is not in
metres (a scan in millimetres lies about 1000 x further than in metres)."""

State = Literal["searching", "localised", "lost"]
Estimator = Literal["global", "tracking"]


@dataclass
class LocalizeStep:
    """One scan's outcome: ``pose`` T_map_sensor and its ``covariance`` (None when no pose was
    accepted), the ``state`` after the scan, the ``reason`` there is no pose (None when there is),
    the ``estimator`` of the pose, the ``submap`` of a global fix, seconds per stage (``timings``,
    ``total`` included) and ``notes`` (a lost track, a check's outcome)."""

    pose: np.ndarray | None
    covariance: np.ndarray | None
    state: State
    reason: str | None
    estimator: Estimator | None
    timings: dict[str, float] = field(default_factory=dict)
    submap: int | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def accepted(self) -> bool:
        return self.pose is not None


class Localizer:
    """Localise scans in ``prior_map`` with its ``described_map`` (described with ``config``);
    ``localize`` sets the search, tracking and checks, ``odometry`` the tracker (voxels, ICP,
    health checks, jump gate; :class:`OdometryConfig`). Building it prepares the whole map for
    tracking and the submaps' place search (about a second for a few hundred metres of street).
    :meth:`close` stops the check's worker (``localize.check_asynchronous``)."""

    def __init__(self, prior_map: PriorMap, described_map: DescribedMap, config: RegistrationConfig,
                 localize: LocalizeConfig = LocalizeConfig(), odometry: OdometryConfig | None = None) -> None:
        self.prior_map, self.submaps, self.config, self.localize = prior_map, described_map.submaps, config, localize
        self.tracker = MapTracker(prior_map, odometry or OdometryConfig(), localize.jump_limits,
                                  (localize.min_tracking_overlap, overlap_distance(config)), config.voxel.min_range,
                                  config.voxel.max_range)
        self.places = PlaceIndex(prior_map, self.submaps)
        self.centres = np.array([submap.centre for submap in self.submaps])
        self.state: State = "searching"
        self.since_check = 0
        self._runner = check_runner(localize.check_asynchronous, "localize-check")
        self._check: Future | None = None
        self._check_features: Features | None = None

    def close(self) -> None:
        """Stop the check's worker (waits for a check in flight, whose outcome the next scan
        takes); later checks run in line."""
        self._runner.shutdown(wait=True)
        self._runner = check_runner(False, "localize-check")

    def step(self, points: np.ndarray, stamp_s: float | None, initial_pose: np.ndarray | None = None) -> LocalizeStep:
        """Localise ``[N, 3]`` points (metres, sensor frame) stamped ``stamp_s``; ``initial_pose``
        (T_map_sensor, e.g. from /initialpose) is tracked from first when given. RegistrationError
        on an unusable cloud, or one not in metres (the state is unchanged)."""
        started = time.perf_counter()
        points = validate_points(points, "scan")
        median_range = float(np.median(np.linalg.norm(points[::max(1, len(points) // 1000)], axis=1)))
        if median_range > MAX_RANGE_FACTOR * self.config.voxel.max_range:
            raise RegistrationError(f"scan: its points lie a median {median_range:.4g} from the sensor, over "
                                    f"{MAX_RANGE_FACTOR:g} x the {self.config.voxel.max_range:g} m range: not in metres "
                                    "(millimetres?), unlike the map")
        timings: dict[str, float] = {}
        notes: list[str] = []
        features = None
        if initial_pose is not None:
            self._check = None
            self.tracker.restart(np.asarray(initial_pose, dtype=np.float64), stamp_s)
            track = self._track(points, stamp_s, timings, poor_guess=True)
            if track.reason is None:
                return self._tracked(track, stamp_s, timings, started, ["tracked from the initial pose"])
            notes.append(f"the initial pose was not confirmed by tracking ({track.reason})")
        elif self.state == "localised":
            lost = self._checked(notes)
            if lost is None:
                track = self._track(points, stamp_s, timings)
                lost = None if track.reason is None else f"tracking failed ({track.reason})"
            if (lost is None and self.localize.check_every and self._check is None
                    and self.since_check + 1 >= self.localize.check_every):
                self.since_check = -1  # _tracked counts this scan: the next check is check_every scans on
                self._check = self._runner.submit(check_pose, points, track.result.pose, self.submaps, self.centres,
                                                  self.config, self.localize)
                if not self.localize.check_asynchronous:
                    lost = self._checked(notes, timings)
                    features = self._check_features
            if lost is None:
                return self._tracked(track, stamp_s, timings, started, notes)
            self.state = "lost"
            notes.append(f"lost: {lost}")
        features = features or self._describe(points, timings)
        fix = global_fix(features, points, self.places, self.submaps, self.prior_map,
                         self.tracker.aligner(points), self.config, self.localize)
        timings.update(fix.timings)
        if fix.pose is None:
            self.state = "lost" if self.state == "localised" else self.state  # a refused initial pose
            timings["total"] = time.perf_counter() - started
            return LocalizeStep(None, None, self.state, fix.reason, None, timings, notes=notes)
        return self._fixed(fix, points, stamp_s, timings, started, notes)

    def _checked(self, notes: list[str], timings: dict[str, float] | None = None) -> str | None:
        """Take a finished check's outcome (why the track is lost, or None), its note and its
        seconds (into ``timings``: only an in-line check counts in the scan's time)."""
        self._check_features = None
        if self._check is None or not self._check.done():
            return None
        outcome, self._check = self._check.result(), None
        self._check_features = outcome.features
        notes.append(outcome.text)
        if timings is not None:
            timings.update(outcome.timings)
        return outcome.lost

    def _describe(self, points: np.ndarray, timings: dict[str, float]) -> Features:
        stage = time.perf_counter()
        features = compute_features(points, self.config, "scan")
        timings["describe"] = time.perf_counter() - stage
        return features

    def _track(self, points: np.ndarray, stamp_s: float | None, timings: dict[str, float],
               poor_guess: bool = False) -> MapTrack:
        stage = time.perf_counter()
        track = self.tracker.track(points, stamp_s, poor_guess)
        timings["tracking"] = timings.get("tracking", 0.0) + time.perf_counter() - stage
        return track

    def _tracked(self, track: MapTrack, stamp_s: float | None, timings: dict[str, float], started: float,
                 notes: list[str]) -> LocalizeStep:
        """Publish a tracked pose, its covariance floored at the tracking sigmas."""
        self.tracker.accept(track, stamp_s)
        self.state = "localised"
        self.since_check += 1
        if track.note:
            notes.append(track.note)
        covariance = fix_covariance(track.result.covariance, self.localize.tracking_sigma, self.localize.tracking_sigma_deg)
        timings["total"] = time.perf_counter() - started
        return LocalizeStep(self.tracker.pose.copy(), covariance, "localised", None, "tracking", timings, notes=notes)

    def _fixed(self, fix: GlobalFix, points: np.ndarray, stamp_s: float | None, timings: dict[str, float],
               started: float, notes: list[str]) -> LocalizeStep:
        """Publish a global fix, refined by tracking against the map when tracking agrees with it
        within the check tolerance; tracking resumes from it at rest (a check in flight, of the
        old track, is dropped)."""
        pose = fix.pose
        self.tracker.restart(pose, stamp_s)
        track = self._track(points, stamp_s, timings, poor_guess=True)
        if track.reason is None and within(invert_transform(pose) @ track.result.pose, self.localize.check_limits):
            pose = track.result.pose
            self.tracker.restart(pose, stamp_s)
        else:
            notes.append(f"the fix was not refined by tracking ({track.reason or 'it moved beyond the check tolerance'})")
        self.state, self.since_check, self._check = "localised", 0, None
        timings["total"] = time.perf_counter() - started
        return LocalizeStep(pose.copy(), fix.covariance, "localised", None, "global", timings, fix.best.submap, notes)


@dataclass
class CheckOutcome:
    """A periodic check: why the track is ``lost`` (None when it stands), a one-line ``text``, the
    scan's ``features`` (reused by a global search in line) and its ``timings`` (describe, check)."""

    lost: str | None
    text: str
    features: Features
    timings: dict[str, float]


def check_pose(points: np.ndarray, pose: np.ndarray, submaps: list[Submap], centres: np.ndarray,
               config: RegistrationConfig, localize: LocalizeConfig) -> CheckOutcome:
    """The learned registration of ``points`` [N, 3] (sensor frame) against the
    ``localize.check_submaps`` submaps nearest the tracked ``pose`` (T_map_sensor; ``centres``
    [S, 3] theirs), from that pose. Lost when an accepted estimate disagrees beyond the check
    tolerance and none agrees; rejected estimates keep the track."""
    stage = time.perf_counter()
    features = compute_features(points, config, "scan")
    timings = {"describe": time.perf_counter() - stage}
    stage = time.perf_counter()
    nearest = np.argsort(np.linalg.norm(centres - pose[:3, 3], axis=1), kind="stable")
    disagreements, reasons, lost, text = [], [], None, None
    for position in nearest[:localize.check_submaps]:
        submap = submaps[position]
        result = register_features(features, submap.features, config, invert_transform(submap.pose) @ pose)
        if not result.accepted:
            reasons.append(f"submap {submap.index}: {result.reason}")
            continue
        difference = invert_transform(pose) @ submap.pose @ result.transformation
        rotation_deg, translation = motion_magnitude(difference)
        if within(difference, localize.check_limits):
            text = f"check agreed within {translation:.2f} m / {rotation_deg:.1f} deg (submap {submap.index})"
            break
        disagreements.append(f"submap {submap.index} {translation:.2f} m / {rotation_deg:.1f} deg away")
    if text is None and disagreements:
        lost = (f"the learned check disagreed beyond {localize.check_tolerance} m / {localize.check_tolerance_deg} "
                f"deg ({'; '.join(disagreements)})")
        text = "check disagreed"
    elif text is None:
        text = f"check rejected ({'; '.join(reasons)}); tracking kept"
    timings["check"] = time.perf_counter() - stage
    return CheckOutcome(lost, text, features, timings)
