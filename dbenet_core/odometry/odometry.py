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
from dbenet_core.features import Features, compute_features
from dbenet_core.geometry import change_frame, invert_transform, motion_magnitude, project_se3
from dbenet_core.odometry.blind import BlindTravel
from dbenet_core.odometry.checks import KeyframeChecks
from dbenet_core.odometry.keyframes import GLOBAL_KEYFRAMES, GlobalKeyframe
from dbenet_core.odometry.motion import MotionModel, Prior
from dbenet_core.odometry.recovery import Recovered, Recovery
from dbenet_core.odometry.step import OdometryStep
from dbenet_core.odometry.track import Tracked, track_scan
from dbenet_core.registration import register_features
from dbenet_core.tracking import Tracker, TrackResult


class Odometry:
    """Sequential odometry over scans (``config`` for the learned registration, ``odometry`` for
    tracking, keyframes, checks and the stream rules; see :class:`OdometryConfig`).

    Stream rules: a stamp that does not advance is refused (the scan is not used, counted in
    ``refused_stamps``), and after ``max_consecutive_rejections`` such scans in a row the stream is
    taken as restarted (a looping bag, a clock reset): the odometry re-initialises on it. A
    frame_id other than the previous scan's re-initialises (a new sensor) unless
    ``odometry.reinitialize_on_frame_change`` is false. The prior and the gap rule are the motion
    model's (:class:`~dbenet_core.odometry.motion.MotionModel`, in periods of the stream). After
    ``max_consecutive_rejections`` failures in a row the next scan starts a new segment (the pose
    continues from the last one). Every pose is kept on SE(3).

    Hybrid mode: every scan is tracked (:func:`~dbenet_core.odometry.track.track_scan`; a
    segment's second scan from rest); a scan whose tracking fails is registered by the learned
    registration against the last keyframes (newest first). Each new map keyframe is checked against the
    previous global keyframe. ``asynchronous``: checks run on a worker thread and their
    corrections apply at a later scan (the node); otherwise they run inside :meth:`register_frame`.
    Only the current pose is kept: callers collect the trajectory from the steps.
    """

    def __init__(self, config: RegistrationConfig, odometry: OdometryConfig | None = None,
                 asynchronous: bool = False) -> None:
        self.config = config
        self.odometry = odometry or OdometryConfig()
        self.tracker = Tracker(self.odometry, config.voxel.min_range, config.voxel.max_range)
        self.tolerance = (self.odometry.check_tolerance, self.odometry.check_tolerance_deg)
        self.checks = KeyframeChecks(config, self.tolerance, self.odometry.min_information_share, asynchronous)
        self.recovery = Recovery(config, self.odometry.recovery_yaws_deg, self.tracker, self.checks.beyond_tolerance)
        self.motion = MotionModel(self.odometry)
        self.blind = BlindTravel(self.odometry)
        self.refused_stamps = 0
        self._refused_in_a_row = 0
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

    def reinitialize(self) -> None:
        """Start a new segment from the next scan; the pose continues from the last one (on SE(3))."""
        self.pose = project_se3(self.pose)
        self._start_segment()

    def close(self) -> None:
        """Stop the check worker (waits for a check in flight)."""
        self.checks.close()

    def _start_segment(self) -> None:
        self._poses_in_segment = 0
        self._keyframes: deque[GlobalKeyframe] = deque(maxlen=GLOBAL_KEYFRAMES)
        self._keyframe_stamp: float | None = None
        self._keyframe_due_now = False
        self.checks.reset()
        self._check_outcome: str | None = None
        self._check_warning: str | None = None
        self.motion.reset()
        self.blind.forget()
        self._rejections = 0
        self.tracker.reset()

    def register_frame(self, points: np.ndarray, stamp_s: float | None = None, frame_id: str | None = None,
                       times: np.ndarray | None = None) -> OdometryStep:
        """Register ``[N, 3]`` points (metres, sensor frame ``frame_id``) taken at ``stamp_s``
        seconds, with per-point ``times`` (s) when the cloud has them (deskewing, hybrid mode).
        Raises :class:`~dbenet_core.features.RegistrationError` on an unusable cloud."""
        warnings: list[str] = []
        if stamp_s is not None and self._stamp is not None and stamp_s <= self._stamp:
            self.refused_stamps += 1
            self._refused_in_a_row += 1
            if self._refused_in_a_row <= self.odometry.max_consecutive_rejections:
                reason = (f"stamp {stamp_s:.6f} s does not advance past {self._stamp:.6f} s "
                          f"({self.refused_stamps} refused)")
                return OdometryStep.refused_scan(self.pose, self._rejections, reason, self._check_outcome)
            warnings.append(f"{self._refused_in_a_row} stamps in a row did not advance past {self._stamp:.6f} s "
                            f"(a looping bag or a clock reset): re-initialised on the new time line")
            self._stamp, self.motion = None, MotionModel(self.odometry)
            self._start_segment()
        self._refused_in_a_row = 0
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
                step = self._hybrid(points, stamp_s, times, prior)
        step.warnings[:0] = warnings
        self.motion.observe(stamp_s)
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
        """Move to ``pose`` (projected onto SE(3)) and return the motion from the previous pose;
        with ``velocity`` that motion becomes the constant-velocity model."""
        pose = project_se3(pose)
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

    def _hybrid(self, points: np.ndarray, stamp_s: float | None, times: np.ndarray | None, prior: Prior) -> OdometryStep:
        """Track the scan from the prior; register it globally when tracking fails, and on the
        segment's second scan (no motion known yet; when that fails, as in a corridor, tracking
        from rest). After a gap a keyframe is due, so the learned registration checks it."""
        self._apply_check()
        prepared = self.tracker.prepare(points, times, prior.motion)
        prior_pose = self.pose @ prior.motion
        first = None
        if self._poses_in_segment < 2:
            first = self.recovery.run(points, prepared, self._keyframes, None, turns=False)
            if first.reason is None:
                return self._recovered(first, prepared, stamp_s, None, velocity=True)
        tracked = track_scan(self.tracker, prepared, self.pose, prior_pose, self.motion.jump_gate(prior.periods),
                             self.tolerance, poor_guess=prior.gap is not None)
        if first is not None and tracked.result.reason is not None:
            return self._reject(f"{first.reason}; tracking from rest failed ({tracked.result.reason})",
                                result=first.result, estimator="learned", tracking=tracked.result)
        if tracked.result.reason is not None:
            return self._recover(points, prepared, stamp_s, prior_pose, tracked.result)
        if first is not None:
            tracked.note = f"{first.reason}; tracked from rest"
        self._keyframe_due_now |= prior.gap is not None or tracked.note is not None
        return self._tracked(tracked, prepared, stamp_s, prior_pose, prior.periods)

    def _tracked(self, tracked: Tracked, prepared: np.ndarray, stamp_s: float | None, prior_pose: np.ndarray,
                 periods: float) -> OdometryStep:
        """Accept a tracked pose; a new map keyframe is checked by the learned registration."""
        result = tracked.result
        self.tracker.accept(result, prior_pose)
        self.motion.record(invert_transform(prior_pose) @ result.pose, periods)
        previous, elapsed = self.pose, self.motion.elapsed(stamp_s)
        motion = self._accept(result.pose, stamp_s)
        local, degenerate = self.blind.covariance(result, elapsed, self.motion.departure_per_second())
        local = local + motion_floor(motion, self.odometry.step_sigma_fraction)
        warnings = [] if degenerate is None else [degenerate]
        if self._keyframe_due(stamp_s):
            keyframe = self.tracker.map.add(self.pose, prepared)
            self._keyframe_stamp, self._keyframe_due_now = stamp_s, False
            self.checks.submit(prepared, keyframe, self._keyframes[-1], self.pose, stamp_s)
            self._apply_check()
        covariance = change_frame(local, motion)
        if self._check_warning is not None:
            warnings, self._check_warning = [*warnings, self._check_warning], None
        return OdometryStep.estimated(self.pose, "tracking", invert_transform(previous) @ self.pose, covariance,
                                      tracking=result, check=self._check_outcome, warnings=warnings,
                                      notes=[] if tracked.note is None else [tracked.note])

    def _recover(self, points: np.ndarray, prepared: np.ndarray, stamp_s: float | None, prior_pose: np.ndarray,
                 tracked: TrackResult) -> OdometryStep:
        """After a tracking failure: the learned registration
        (:class:`~dbenet_core.odometry.recovery.Recovery`) from ``prior_pose`` as a guess, also turned."""
        recovered = self.recovery.run(points, prepared, self._keyframes, prior_pose, turns=True)
        if recovered.reason is not None:
            return self._reject(f"tracking failed ({tracked.reason}); {recovered.reason}", result=recovered.result,
                                estimator="learned", tracking=tracked)
        return self._recovered(recovered, prepared, stamp_s, tracked, velocity=False, prior_pose=prior_pose)

    def _recovered(self, recovered: Recovered, prepared: np.ndarray, stamp_s: float | None,
                   tracked: TrackResult | None, velocity: bool, prior_pose: np.ndarray | None = None) -> OdometryStep:
        """Accept a global registration: tracking resumes from it and the scan becomes a keyframe.
        ``velocity``: the motion found becomes the constant-velocity model; else (after a tracking
        failure, where the scan may have jumped) the last motion carries on, seen from the
        recovered frame (the jump from ``prior_pose``)."""
        previous, elapsed = self.pose, self.motion.elapsed(stamp_s)
        motion = self._accept(recovered.pose, stamp_s, velocity)
        if prior_pose is not None:
            self.motion.restart(invert_transform(prior_pose) @ self.pose)
        covariance = change_frame(recovered.covariance, invert_transform(previous))
        warnings = [] if tracked is None else [f"tracking failed ({tracked.reason}); recovered by the learned registration"]
        refined = recovered.refined
        if refined is not None and refined.degeneracy.any:  # RANSAC's answer there is not checked by the map
            local, degenerate = self.blind.covariance(refined, elapsed, self.motion.departure_per_second())
            covariance, warnings = change_frame(local, motion), [*warnings, degenerate]
        else:
            self.blind.reset()
        self._keyframes.append(GlobalKeyframe(self.pose.copy(), recovered.features, stamp_s))
        self.tracker.map.add(self.pose, prepared)
        self._keyframe_stamp = stamp_s
        return OdometryStep.estimated(self.pose, "learned", motion, covariance, result=recovered.result,
                                      tracking=tracked, check=self._check_outcome, warnings=warnings)

    def _keyframe_due(self, stamp_s: float | None) -> bool:
        """A new map keyframe: ``keyframe_distance`` m, ``keyframe_rotation_deg`` or
        ``keyframe_seconds`` s (at least two periods of the stream) past the last one, or at once
        after a gap or a confirmed jump."""
        rotation_deg, distance = motion_magnitude(invert_transform(self.tracker.map.keyframes[-1].pose) @ self.pose)
        last, period, config = self._keyframe_stamp, self.motion.period or 0.0, self.odometry
        late = stamp_s is not None and last is not None and stamp_s - last >= max(config.keyframe_seconds, 2 * period)
        return (self._keyframe_due_now or distance >= config.keyframe_distance
                or rotation_deg >= config.keyframe_rotation_deg or late)

    def _apply_check(self) -> None:
        """Apply a finished check: its keyframe joins the global keyframes; a correction moves the
        pose and the map from that keyframe on (a WARN)."""
        outcome = self.checks.poll()
        if outcome is None:
            return
        self._check_outcome = outcome.text
        if outcome.correction is not None:
            self.pose = project_se3(outcome.correction @ self.pose)
            self.tracker.map.correct(outcome.correction, outcome.map_keyframe)
            self._check_warning = outcome.text
        self._keyframes.append(outcome.keyframe)


def motion_floor(motion: np.ndarray, fraction: float) -> np.ndarray:
    """6x6 diagonal covariance whose standard deviations are ``fraction`` of a step's translation
    (m, each axis) and rotation (rad, each axis): what a tracked step's covariance gets at least,
    as ICP's own is overconfident along weakly constrained directions."""
    rotation_deg, translation = motion_magnitude(motion)
    return np.diag([(fraction * translation) ** 2] * 3 + [(fraction * np.radians(rotation_deg)) ** 2] * 3)
