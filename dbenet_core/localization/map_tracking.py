"""Scan-to-map tracking in a prior map: GICP (:class:`dbenet_core.tracking.Tracker`, its health
checks and :func:`~dbenet_core.odometry.track.track_scan`'s jump gate and second seeds) against the
whole map, prepared once as a GICP target, from the constant-velocity prior of
:class:`~dbenet_core.odometry.motion.MotionModel`.

Frames: poses T_map_sensor; the target's points in the map frame; metres, seconds.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import small_gicp

from dbenet_core.config import OdometryConfig
from dbenet_core.geometry import invert_transform, motion_magnitude, within
from dbenet_core.localization.global_fix import map_overlap
from dbenet_core.localization.map_files import PriorMap
from dbenet_core.odometry.motion import MotionModel
from dbenet_core.odometry.track import track_scan
from dbenet_core.pointcloud import random_sample_indices
from dbenet_core.tracking import Tracker, TrackResult

OVERLAP_SAMPLE = 2000
"""Scan points (seeded sample) whose distance to the map measures a tracked pose's overlap."""


class MapTarget:
    """The whole map as one small_gicp target (downsampled to ``voxel`` m, covariances, k-d tree),
    prepared once: no scan pays a crop of the map around its pose. It stands in for the tracker's
    keyframe map (:class:`~dbenet_core.tracking.LocalMap`: ``target()``, ``len``)."""

    def __init__(self, prior_map: PriorMap, voxel: float, threads: int) -> None:
        self.prior_map = prior_map
        self._target = small_gicp.preprocess_points(prior_map.points, downsampling_resolution=voxel,
                                                    num_threads=threads)

    def target(self) -> tuple[small_gicp.PointCloud, small_gicp.KdTree]:
        return self._target

    def __len__(self) -> int:
        return self._target[0].size()


@dataclass
class MapTrack:
    """A tracked scan: ``result`` (None when no scan point was in range), ``reason`` None when it stands,
    the ``prior`` pose it was tracked from, the stream ``periods`` since the last pose and a
    ``note`` when it needed a second seed."""

    result: TrackResult | None
    reason: str | None
    prior: np.ndarray
    periods: float = 1.0
    note: str | None = None


class MapTracker:
    """Tracking in the map from the last accepted pose (``odometry``: voxels, ICP, health checks,
    jump gate), never further than ``jump_limits`` (m, deg) from both the prior and the last pose
    (a handheld sensor's turn often stops or reverses between scans), with ``min_overlap``
    = (fraction, distance m) of :data:`OVERLAP_SAMPLE` scan points near the map; :meth:`restart`
    at a fix, :meth:`track` a scan, :meth:`accept` its pose; :meth:`aligner` aligns a scan from guesses."""

    def __init__(self, prior_map: PriorMap, odometry: OdometryConfig, jump_limits: tuple[float, float],
                 min_overlap: tuple[float, float], min_range: float, max_range: float) -> None:
        self.odometry, self.jump_limits, self.min_overlap = odometry, jump_limits, min_overlap
        self.tracker = Tracker(odometry, min_range, max_range)
        self.map = MapTarget(prior_map, odometry.tracking_voxel / 2.0, odometry.threads)
        self.tracker.map = self.map
        self.motion = MotionModel(odometry)
        self.pose: np.ndarray | None = None
        self.moving = False  # whether the prior carries a measured motion (the jump limit applies)

    def restart(self, pose: np.ndarray, stamp_s: float | None) -> None:
        """Track from ``pose`` (T_map_sensor) at rest: a fix or an initial pose."""
        self.tracker.reset()
        self.tracker.map = self.map
        self.motion.reset()
        self.motion.pose_stamp = stamp_s
        self.pose = np.array(pose, dtype=np.float64)
        self.moving = False

    def track(self, points: np.ndarray, stamp_s: float | None, poor_guess: bool = False) -> MapTrack:
        """Track ``[N, 3]`` points (sensor frame) from the prior at ``stamp_s``; ``poor_guess``: the
        seed is uncertain (a fix or an initial pose), the first ICP pass reaches further. Before a
        motion was measured the jump limit does not apply."""
        assert self.pose is not None, "restart() first"
        self.motion.observe(stamp_s)
        prior = self.motion.prior(stamp_s, 0)
        prior_pose = self.pose @ prior.motion
        prepared = self.tracker.prepare(points, None, prior.motion)
        if len(prepared) == 0:
            return MapTrack(None, "tracking: no scan points within range", prior_pose)
        tolerance = (self.odometry.check_tolerance, self.odometry.check_tolerance_deg)
        tracked = track_scan(self.tracker, prepared, self.pose, prior_pose, self.motion.jump_gate(prior.periods),
                             tolerance, poor_guess or prior.gap is not None)
        reason = tracked.result.reason
        if reason is None and self.moving and not any(within(invert_transform(reference) @ tracked.result.pose,
                                                             self.jump_limits) for reference in (prior_pose, self.pose)):
            rotation_deg, translation = motion_magnitude(invert_transform(prior_pose) @ tracked.result.pose)
            reason = (f"tracking jump: {translation:.2f} m / {rotation_deg:.1f} deg from the prior (and beyond the limit "
                      f"from the last pose) > {self.jump_limits[0]:g} m / {self.jump_limits[1]:g} deg")
        if reason is None:
            overlap = self.overlap(prepared, tracked.result.pose)
            if overlap < self.min_overlap[0]:
                reason = f"tracking overlap {overlap:.2f} of the scan within {self.min_overlap[1]:g} m of the map < {self.min_overlap[0]}"
        return MapTrack(tracked.result, reason, prior_pose, prior.periods, tracked.note)

    def overlap(self, points: np.ndarray, pose: np.ndarray) -> float:
        """Fraction of :data:`OVERLAP_SAMPLE` of ``points`` [N, 3] (sensor frame, seeded) within the
        overlap distance of a map point at ``pose`` (T_map_sensor)."""
        sample = points[random_sample_indices(len(points), OVERLAP_SAMPLE, 0)]
        return map_overlap(self.map.prior_map, sample, pose, self.min_overlap[1])

    def aligner(self, points: np.ndarray) -> Callable[[np.ndarray], np.ndarray | None]:
        """GICP of ``points`` [N, 3] (sensor frame, range-cropped once) onto the map from a guess
        (T_map_sensor, a poor one: the first pass reaches far), leaving the tracking state alone:
        the pose, or None when GICP fails its health checks or no point is in range."""
        prepared = self.tracker.prepare(points, None, np.eye(4))

        def align(guess: np.ndarray) -> np.ndarray | None:
            if len(prepared) == 0:
                return None
            result = self.tracker.track(prepared, np.asarray(guess, dtype=np.float64), poor_guess=True)
            return None if result.reason is not None else result.pose

        return align

    def accept(self, track: MapTrack, stamp_s: float | None, velocity: bool = True) -> None:
        """Take the tracked pose; with ``velocity`` its motion becomes the constant-velocity model."""
        result = track.result
        self.tracker.accept(result, track.prior)
        self.motion.record(invert_transform(track.prior) @ result.pose, track.periods)
        self.motion.update(invert_transform(self.pose) @ result.pose, stamp_s, velocity, 0)
        self.pose = result.pose.copy()
        self.moving = self.moving or velocity
