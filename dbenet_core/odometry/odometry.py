"""Sequential odometry (like KISS-ICP's ``register_frame``): tracking every scan plus the learned
global registration (:func:`dbenet_core.registration.register_features`) at start-up, on keyframes
as a check, and when tracking fails; or, with ``tracking="learned"``, the global registration on
every scan (:class:`dbenet_core.config.OdometryConfig`).

Frames: ``pose`` is the sensor's pose T_s0_sk (scan k's sensor frame in the first scan's, the
odometry frame of a segment); a step's ``motion`` is T_sj_sk from the previous published pose;
covariances are 6x6 over (x, y, z, roll, pitch, yaw) on the left, in the frame the motion maps
into. Metres, seconds, degrees.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from dbenet_core.config import OdometryConfig, RegistrationConfig
from dbenet_core.geometry import change_frame, invert_transform, motion_magnitude
from dbenet_core.odometry.checks import KeyframeChecks
from dbenet_core.odometry.keyframes import GLOBAL_KEYFRAMES, GlobalKeyframe
from dbenet_core.odometry.motion import MotionModel
from dbenet_core.odometry.recovery import Recovery
from dbenet_core.odometry.step import OdometryStep
from dbenet_core.registration import Features, compute_features, register_features
from dbenet_core.tracking import Tracker, TrackResult


class Odometry:
    """Sequential odometry over scans (``config`` for the learned registration, ``odometry`` for
    tracking, keyframes, checks and the stream rules; see :class:`OdometryConfig`).

    Stream rules: a stamp that does not advance is refused (the scan is not used, counted in
    ``refused_stamps``); a frame_id other than the previous scan's re-initialises (a new sensor)
    unless ``odometry.reinitialize_on_frame_change`` is false; the prior is the motion model's
    (:class:`~dbenet_core.odometry.motion.MotionModel`). After ``max_consecutive_rejections``
    failures in a row the next scan starts a new segment (the pose continues from the last one).

    Hybrid mode: the first pair of a segment, a scan after a gap and a scan whose tracking fails
    are registered by the learned registration against the last keyframes (newest first); every
    other scan is tracked. Each new map keyframe is checked against the previous global keyframe.
    ``asynchronous``: checks run on a worker thread and their corrections apply at a later scan
    (the node); otherwise they run inside :meth:`register_frame`. Only the current pose is kept:
    callers collect the trajectory from the steps.
    """

    def __init__(self, config: RegistrationConfig, odometry: OdometryConfig | None = None,
                 asynchronous: bool = False) -> None:
        self.config = config
        self.odometry = odometry or OdometryConfig()
        self.tracker = Tracker(self.odometry, config.voxel.min_range, config.voxel.max_range)
        self.checks = KeyframeChecks(config, (self.odometry.check_tolerance, self.odometry.check_tolerance_deg),
                                     asynchronous)
        self.recovery = Recovery(config, self.odometry.recovery_yaws_deg, self.tracker, self.checks.beyond_tolerance)
        self.motion = MotionModel(self.odometry.max_prior_seconds)
        self.refused_stamps = 0
        self._stamp: float | None = None
        self._frame_id: str | None = None
        self._segments = 0
        self.reset()

    @property
    def checks_skipped(self) -> int:
        """Keyframes not checked because a check was still running."""
        return self.checks.skipped

    def reset(self) -> None:
        """Forget the segment: the next scan starts a new trajectory at the identity pose."""
        self.pose = np.eye(4)
        self._start_segment()
        self._segments = 0

    def close(self) -> None:
        """Stop the check worker (waits for a check in flight)."""
        self.checks.close()

    def _start_segment(self) -> None:
        self._poses_in_segment = 0
        self._keyframes: deque[GlobalKeyframe] = deque(maxlen=GLOBAL_KEYFRAMES)
        self._keyframe_stamp: float | None = None
        self.checks.reset()
        self._check_outcome: str | None = None
        self._check_warning: str | None = None
        self.motion.reset()
        self._rejections = 0
        self.tracker.reset()

    def register_frame(self, points: np.ndarray, stamp_s: float | None = None, frame_id: str | None = None,
                       times: np.ndarray | None = None) -> OdometryStep:
        """Register ``[N, 3]`` points (metres, sensor frame ``frame_id``) taken at ``stamp_s``
        seconds, with per-point ``times`` (s) when the cloud has them (deskewing, hybrid mode).
        Raises :class:`~dbenet_core.registration.RegistrationError` on an unusable cloud."""
        if stamp_s is not None and self._stamp is not None and stamp_s <= self._stamp:
            self.refused_stamps += 1
            reason = (f"stamp {stamp_s:.6f} s does not advance past {self._stamp:.6f} s "
                      f"({self.refused_stamps} refused)")
            return OdometryStep.refused_scan(self.pose, self._rejections, reason, self._check_outcome)
        warnings: list[str] = []
        if frame_id is not None and self._frame_id is not None and frame_id != self._frame_id:
            warnings.append(f"frame_id changed from {self._frame_id!r} to {frame_id!r}")
            if self.odometry.reinitialize_on_frame_change:
                self._start_segment()
        self._stamp = self._stamp if stamp_s is None else stamp_s
        self._frame_id = self._frame_id if frame_id is None else frame_id
        if self._rejections >= self.odometry.max_consecutive_rejections:
            self._start_segment()
        if self._poses_in_segment == 0:
            step = self._initialise(points, stamp_s)
        else:
            prior = self.motion.prior(stamp_s, self._rejections)
            if prior.gap is not None:
                warnings.append(prior.gap)
            if self.odometry.tracking == "learned":
                step = self._learned(compute_features(points, self.config, "scan"), stamp_s, prior.motion,
                                     prior.gap is None)
            else:
                step = self._hybrid(points, stamp_s, times, prior.motion, prior.gap is None)
        step.warnings[:0] = warnings
        return step

    def _initialise(self, points: np.ndarray, stamp_s: float | None) -> OdometryStep:
        """The first scan of a segment: a keyframe at the current pose."""
        features = compute_features(points, self.config, "scan")
        self._keyframes.append(GlobalKeyframe(self.pose.copy(), features, stamp_s))
        if self.odometry.tracking == "hybrid":
            self.tracker.map.add(self.pose, self.tracker.prepare(points, None, np.eye(4)))
            self._keyframe_stamp = stamp_s
        self._poses_in_segment, self.motion.pose_stamp = 1, stamp_s
        reinitialized, self._segments = self._segments > 0, self._segments + 1
        return OdometryStep.first(self.pose, reinitialized, self._check_outcome)

    def _accept(self, pose: np.ndarray, stamp_s: float | None, velocity: bool = True) -> np.ndarray:
        """Move to ``pose`` and return the motion from the previous pose; with ``velocity`` that
        motion becomes the constant-velocity model."""
        motion = invert_transform(self.pose) @ pose
        self.motion.update(motion, stamp_s, velocity, self._rejections)
        self.pose, self._rejections = pose, 0
        self._poses_in_segment += 1
        return motion

    def _reject(self, reason: str, **fields) -> OdometryStep:
        self._rejections += 1
        return OdometryStep.rejected(self.pose, self._rejections, reason, check=self._check_outcome, **fields)

    def _learned(self, features: Features, stamp_s: float | None, prior: np.ndarray, gated: bool) -> OdometryStep:
        """Register ``features`` globally against the previous accepted scan (jump gates when ``gated``)."""
        reference = self._keyframes[-1]
        result = register_features(features, reference.features, self.config if gated else self.recovery.config, prior)
        if not result.accepted:
            return self._reject(str(result.reason), result=result, estimator="learned")
        motion = self._accept(reference.pose @ result.transformation, stamp_s)
        self._keyframes.append(GlobalKeyframe(self.pose.copy(), features, stamp_s))
        return OdometryStep.estimated(self.pose, "learned", motion, result.covariance, result=result,
                                      check=self._check_outcome)

    def _hybrid(self, points: np.ndarray, stamp_s: float | None, times: np.ndarray | None,
                prior: np.ndarray, tracking: bool) -> OdometryStep:
        """Track the scan from the prior (when ``tracking``: not after a gap); register it
        globally on the segment's first pair, after a gap and when tracking fails. After a gap
        that the learned registration cannot bridge, the scan is tracked from the motion
        extrapolated over the whole gap, judged by the health checks without the jump check."""
        self._apply_check()
        prepared = self.tracker.prepare(points, times, prior)
        prior_pose = self.pose @ prior
        if not tracking or self._poses_in_segment < 2:
            step = self._recover(points, prepared, stamp_s, prior_pose, None, velocity=True)
            extrapolated = None if stamp_s is None else self.motion.extrapolate(stamp_s)
            if step.accepted or self._poses_in_segment < 2 or extrapolated is None:
                return step
            self._rejections -= 1  # the rejection above is final only if tracking fails too
            tracked = self.tracker.track(prepared, self.pose @ extrapolated, jump_check=False)
            if tracked.reason is not None:
                return self._reject(f"{step.reason}; tracking across the gap failed ({tracked.reason})",
                                    result=step.result, estimator="learned", tracking=tracked)
            return self._tracked(tracked, prepared, stamp_s, self.pose @ extrapolated,
                                 [f"learned registration failed ({step.result.reason if step.result else step.reason}); "
                                  "tracked across the gap from the extrapolated motion"])
        tracked = self.tracker.track(prepared, prior_pose)
        if tracked.reason is not None:
            return self._recover(points, prepared, stamp_s, prior_pose, tracked, velocity=False)
        return self._tracked(tracked, prepared, stamp_s, prior_pose, [])

    def _tracked(self, tracked: TrackResult, prepared: np.ndarray, stamp_s: float | None, prior_pose: np.ndarray,
                 warnings: list[str]) -> OdometryStep:
        """Accept a tracked pose; a new map keyframe is checked by the learned registration."""
        self.tracker.accept(tracked, prior_pose)
        previous = self.pose
        self._accept(tracked.pose, stamp_s)
        if self._keyframe_due(stamp_s):
            keyframe = self.tracker.map.add(self.pose, prepared)
            self._keyframe_stamp = stamp_s
            self.checks.submit(prepared, keyframe, self._keyframes[-1], self.pose, stamp_s)
            self._apply_check()
        covariance = change_frame(tracked.covariance, invert_transform(previous))
        if self._check_warning is not None:
            warnings, self._check_warning = [*warnings, self._check_warning], None
        return OdometryStep.estimated(self.pose, "tracking", invert_transform(previous) @ self.pose, covariance,
                                      tracking=tracked, check=self._check_outcome, warnings=warnings)

    def _recover(self, points: np.ndarray, prepared: np.ndarray, stamp_s: float | None, prior_pose: np.ndarray,
                 tracked: TrackResult | None, velocity: bool) -> OdometryStep:
        """Recover by the learned registration (:class:`~dbenet_core.odometry.recovery.Recovery`);
        on success tracking resumes from the result and the scan becomes a keyframe. ``velocity``:
        the motion found becomes the constant-velocity model (not after a tracking failure, where
        the scan may have jumped)."""
        guess = None if self._poses_in_segment < 2 else prior_pose
        recovered = self.recovery.run(points, prepared, self._keyframes, guess, turns=tracked is not None)
        if recovered.reason is not None:
            reason = ("" if tracked is None else f"tracking failed ({tracked.reason}); ") + recovered.reason
            return self._reject(reason, result=recovered.result, estimator="learned", tracking=tracked)
        previous = self.pose
        motion = self._accept(recovered.pose, stamp_s, velocity)
        self._keyframes.append(GlobalKeyframe(self.pose.copy(), recovered.features, stamp_s))
        self.tracker.map.add(self.pose, prepared)
        self._keyframe_stamp = stamp_s
        warnings = [] if tracked is None else [f"tracking failed ({tracked.reason}); recovered by the learned registration"]
        return OdometryStep.estimated(self.pose, "learned", motion,
                                      change_frame(recovered.covariance, invert_transform(previous)),
                                      result=recovered.result, tracking=tracked, check=self._check_outcome,
                                      warnings=warnings)

    def _keyframe_due(self, stamp_s: float | None) -> bool:
        """A new map keyframe: ``keyframe_distance`` m or ``keyframe_seconds`` s past the last one."""
        _, distance = motion_magnitude(invert_transform(self.tracker.map.keyframes[-1].pose) @ self.pose)
        last = self._keyframe_stamp
        late = stamp_s is not None and last is not None and stamp_s - last >= self.odometry.keyframe_seconds
        return distance >= self.odometry.keyframe_distance or late

    def _apply_check(self) -> None:
        """Apply a finished check: its keyframe joins the global keyframes; a correction moves the
        pose and the map from that keyframe on (a WARN)."""
        outcome = self.checks.poll()
        if outcome is None:
            return
        self._check_outcome = outcome.text
        if outcome.correction is not None:
            self.pose = outcome.correction @ self.pose
            self.tracker.map.correct(outcome.correction, outcome.map_keyframe)
            self._check_warning = outcome.text
        self._keyframes.append(outcome.keyframe)
