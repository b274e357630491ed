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

import dataclasses
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from dbenet_core.config import OdometryConfig, RegistrationConfig
from dbenet_core.geometry import adjoint, invert_transform, make_transform, motion_magnitude, scale_motion, transform_points
from dbenet_core.registration import Features, RegistrationResult, compute_features, register_features
from dbenet_core.tracking import Keyframe, Tracker, TrackResult

Estimator = Literal["learned", "tracking"]
# Keyframes with learned features kept for recovery (the newest first) and the next check.
GLOBAL_KEYFRAMES = 3


@dataclass
class OdometryStep:
    """What one :meth:`Odometry.register_frame` call did.

    ``pose``: T_s0_sk after this scan; ``accepted``: a pose was estimated (published);
    ``reinitialized``: this scan starts a new segment; ``refused``: the scan was not used (a stamp
    that does not advance), the state is unchanged. ``estimator`` produced the pose (None on a
    first or re-initialising scan); ``motion`` (T_sj_sk from the previous published pose) and its
    ``covariance`` come from it; ``result`` is the learned registration when it produced the pose
    (also when it was rejected), ``tracking`` the tracker's estimate when tracking ran. ``reason``
    says why a scan was rejected or refused; ``check`` is the outcome of the last keyframe check;
    ``warnings`` what deserves a WARN even when a pose was published."""

    pose: np.ndarray
    accepted: bool
    reinitialized: bool
    consecutive_rejections: int
    result: RegistrationResult | None = None
    estimator: Estimator | None = None
    motion: np.ndarray | None = None
    covariance: np.ndarray | None = None
    tracking: TrackResult | None = None
    reason: str | None = None
    refused: bool = False
    check: str | None = None
    warnings: list[str] = field(default_factory=list)


@dataclass
class _GlobalKeyframe:
    """A keyframe that the learned registration can use: pose T_s0_sk, features, stamp (s)."""

    pose: np.ndarray
    features: Features
    stamp: float | None


@dataclass
class _Check:
    """A keyframe check in flight: the keyframe checked against, the new keyframe's tracked pose,
    its map keyframe and stamp (s), and the future of (features, result)."""

    reference: _GlobalKeyframe
    pose: np.ndarray
    keyframe: Keyframe
    stamp: float | None
    future: Future


class _Synchronous:
    """Runs a submitted job at once (offline: checks are synchronous and deterministic)."""

    def submit(self, job, *args) -> Future:
        future: Future = Future()
        future.set_result(job(*args))
        return future

    def shutdown(self, wait: bool = True) -> None:
        """Nothing to stop."""


class Odometry:
    """Sequential odometry over scans (``config`` for the learned registration, ``odometry`` for
    tracking, keyframes, checks and the stream rules; see :class:`OdometryConfig`).

    Stream rules: a stamp that does not advance is refused (the scan is not used, counted in
    ``refused_stamps``); a frame_id other than the previous scan's re-initialises (a new sensor)
    unless ``odometry.reinitialize_on_frame_change`` is false; the constant-velocity prior is the
    last accepted motion scaled to the time since the last pose, and after more than
    ``max_prior_seconds`` without a pose the scan is registered globally without a prior. Without
    stamps the prior is the last one-frame motion, compounded once per scan rejected since. After
    ``max_consecutive_rejections`` failures in a row the next scan starts a new segment (the pose
    continues from the last one).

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
        self._unprimed = config.replace(gates=dataclasses.replace(
            config.gates, max_translation=float("inf"), max_rotation_deg=float("inf")))
        self._runner = ThreadPoolExecutor(1, thread_name_prefix="odometry-check") if asynchronous else _Synchronous()
        self.tracker = Tracker(self.odometry, config.voxel.min_range, config.voxel.max_range)
        self.refused_stamps = 0
        self.checks_skipped = 0
        self._stamp: float | None = None
        self._frame_id: str | None = None
        self._segments = 0
        self.reset()

    def reset(self) -> None:
        """Forget the segment: the next scan starts a new trajectory at the identity pose."""
        self.pose = np.eye(4)
        self._start_segment()
        self._segments = 0

    def close(self) -> None:
        """Stop the check worker (waits for a check in flight)."""
        self._runner.shutdown(wait=True)

    def _start_segment(self) -> None:
        self._poses_in_segment = 0
        self._keyframes: deque[_GlobalKeyframe] = deque(maxlen=GLOBAL_KEYFRAMES)
        self._keyframe_stamp: float | None = None
        self._check: _Check | None = None
        self._check_outcome: str | None = None
        self._check_warning: str | None = None
        self._motion, self._motion_seconds = np.eye(4), None
        self._pose_stamp: float | None = None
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
            return OdometryStep(self.pose.copy(), False, False, self._rejections, reason=reason, refused=True,
                                check=self._check_outcome)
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
            prior, gap = self._prior(stamp_s)
            if gap is not None:
                warnings.append(gap)
            if self.odometry.tracking == "learned":
                step = self._learned(compute_features(points, self.config, "scan"), stamp_s, prior, gap is None)
            else:
                step = self._hybrid(points, stamp_s, times, prior, gap is None)
        step.warnings[:0] = warnings
        return step

    def _initialise(self, points: np.ndarray, stamp_s: float | None) -> OdometryStep:
        """The first scan of a segment: a keyframe at the current pose."""
        features = compute_features(points, self.config, "scan")
        self._keyframes.append(_GlobalKeyframe(self.pose.copy(), features, stamp_s))
        if self.odometry.tracking == "hybrid":
            self.tracker.map.add(self.pose, self.tracker.prepare(points, None, np.eye(4)))
            self._keyframe_stamp = stamp_s
        self._poses_in_segment, self._pose_stamp = 1, stamp_s
        reinitialized, self._segments = self._segments > 0, self._segments + 1
        return OdometryStep(self.pose.copy(), not reinitialized, reinitialized, 0, check=self._check_outcome)

    def _prior(self, stamp_s: float | None) -> tuple[np.ndarray, str | None]:
        """The constant-velocity prior (T_previous_current) and, after a gap longer than
        ``max_prior_seconds``, its warning: the prior is then extrapolated over that cap only."""
        elapsed = None if stamp_s is None or self._pose_stamp is None else stamp_s - self._pose_stamp
        gap = None
        if elapsed is not None and elapsed > self.odometry.max_prior_seconds:
            gap = (f"gap of {elapsed:.2f} s > max_prior_seconds {self.odometry.max_prior_seconds}: "
                   "registered globally, the prior capped and without jump gates")
            elapsed = self.odometry.max_prior_seconds
        if elapsed is not None and self._motion_seconds:
            return scale_motion(self._motion, elapsed / self._motion_seconds), gap
        return np.linalg.matrix_power(self._motion, self._rejections + 1), gap

    def _accept(self, pose: np.ndarray, stamp_s: float | None, velocity: bool = True) -> np.ndarray:
        """Move to ``pose`` and return the motion from the previous pose; with ``velocity`` that
        motion becomes the constant-velocity model."""
        motion = invert_transform(self.pose) @ pose
        elapsed = None if stamp_s is None or self._pose_stamp is None else stamp_s - self._pose_stamp
        if velocity and elapsed is not None and elapsed > 0:
            self._motion, self._motion_seconds = motion, elapsed
        elif velocity and self._rejections == 0:
            self._motion, self._motion_seconds = motion, None
        self.pose, self._pose_stamp, self._rejections = pose, stamp_s, 0
        self._poses_in_segment += 1
        return motion

    def _reject(self, reason: str, **fields) -> OdometryStep:
        self._rejections += 1
        return OdometryStep(self.pose.copy(), False, False, self._rejections, reason=reason,
                            check=self._check_outcome, **fields)

    def _learned(self, features: Features, stamp_s: float | None, prior: np.ndarray, gated: bool) -> OdometryStep:
        """Register ``features`` globally against the previous accepted scan (jump gates when ``gated``)."""
        reference = self._keyframes[-1]
        result = register_features(features, reference.features, self.config if gated else self._unprimed, prior)
        if not result.accepted:
            return self._reject(str(result.reason), result=result, estimator="learned")
        motion = self._accept(reference.pose @ result.transformation, stamp_s)
        self._keyframes.append(_GlobalKeyframe(self.pose.copy(), features, stamp_s))
        return OdometryStep(self.pose.copy(), True, False, 0, result=result, estimator="learned", motion=motion,
                            covariance=result.covariance, check=self._check_outcome)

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
            if step.accepted or self._poses_in_segment < 2 or stamp_s is None or not self._motion_seconds:
                return step
            self._rejections -= 1  # the rejection above is final only if tracking fails too
            extrapolated = scale_motion(self._motion, (stamp_s - self._pose_stamp) / self._motion_seconds)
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
            self._submit_check(prepared, keyframe, stamp_s)
            self._apply_check()
        covariance = _moved(tracked.covariance, invert_transform(previous))
        if self._check_warning is not None:
            warnings, self._check_warning = [*warnings, self._check_warning], None
        return OdometryStep(self.pose.copy(), True, False, 0, estimator="tracking",
                            motion=invert_transform(previous) @ self.pose, covariance=covariance, tracking=tracked,
                            check=self._check_outcome, warnings=warnings)

    def _recover(self, points: np.ndarray, prepared: np.ndarray, stamp_s: float | None, prior_pose: np.ndarray,
                 tracked: TrackResult | None, velocity: bool) -> OdometryStep:
        """Register the scan globally against the last keyframes, newest first, without jump gates
        (``prior_pose``, T_s0_sk, is an extra ICP guess once a motion is known; after a kidnap it
        is wrong, and RANSAC needs no guess), after a tracking failure also with the scan turned by
        ``recovery_yaws_deg`` (learned descriptors are not invariant to large rotations), then refine
        the estimate by tracking from it (kept when its health checks pass and it moved the estimate
        beyond the check tolerance: RANSAC without a guess can under-estimate the motion); on
        success tracking resumes from the result and the scan becomes a keyframe. ``velocity``: the
        motion found becomes the constant-velocity model (not after a tracking failure, where the
        scan may have jumped)."""
        features = compute_features(points, self.config, "scan")
        result = None
        yaws = (0.0, *self.odometry.recovery_yaws_deg) if tracked is not None else (0.0,)
        turned = {0.0: features}  # the scan turned by a yaw; the estimate is turned back below
        for yaw, reference in ((yaw, reference) for yaw in yaws for reference in reversed(self._keyframes)):
            turn = make_transform(Rotation.from_euler("z", yaw, degrees=True).as_matrix(), np.zeros(3))
            if yaw not in turned:
                turned[yaw] = compute_features(transform_points(points, turn), self.config, "scan")
            guess = None if self._poses_in_segment < 2 else invert_transform(reference.pose) @ prior_pose @ \
                invert_transform(turn)
            result = register_features(turned[yaw], reference.features, self._unprimed, guess)
            if not result.accepted:
                continue
            previous = self.pose
            pose = reference.pose @ result.transformation @ turn
            covariance = _moved(result.covariance, invert_transform(previous) @ reference.pose)
            refined = self.tracker.track(prepared, pose, jump_check=False)
            if refined.reason is None and self._beyond_tolerance(invert_transform(pose) @ refined.pose):
                pose, covariance = refined.pose, _moved(refined.covariance, invert_transform(previous))
            elif refined.reason is not None and yaw:  # a turned scan's estimate must pass the tracker's checks too (ground-only scans fool it)
                continue
            motion = self._accept(pose, stamp_s, velocity)
            self._keyframes.append(_GlobalKeyframe(self.pose.copy(), features, stamp_s))
            self.tracker.map.add(self.pose, prepared)
            self._keyframe_stamp = stamp_s
            warnings = [] if tracked is None else [f"tracking failed ({tracked.reason}); "
                                                   "recovered by the learned registration"]
            return OdometryStep(self.pose.copy(), True, False, 0, result=result, estimator="learned",
                                motion=motion, covariance=covariance, tracking=tracked,
                                check=self._check_outcome, warnings=warnings)
        failure = "no keyframe" if result is None else result.reason
        reason = ("" if tracked is None else f"tracking failed ({tracked.reason}); ") + \
            f"learned registration failed ({failure})"
        return self._reject(reason, result=result, estimator="learned", tracking=tracked)

    def _beyond_tolerance(self, difference: np.ndarray) -> bool:
        """Whether two estimates differing by ``difference`` (4x4) disagree beyond the check tolerance."""
        rotation_deg, translation = motion_magnitude(difference)
        return translation > self.odometry.check_tolerance or rotation_deg > self.odometry.check_tolerance_deg

    def _keyframe_due(self, stamp_s: float | None) -> bool:
        """A new map keyframe: ``keyframe_distance`` m or ``keyframe_seconds`` s past the last one."""
        _, distance = motion_magnitude(invert_transform(self.tracker.map.keyframes[-1].pose) @ self.pose)
        last = self._keyframe_stamp
        late = stamp_s is not None and last is not None and stamp_s - last >= self.odometry.keyframe_seconds
        return distance >= self.odometry.keyframe_distance or late

    def _submit_check(self, prepared: np.ndarray, keyframe: Keyframe, stamp_s: float | None) -> None:
        """Check the new keyframe against the newest global keyframe (skipped while one runs)."""
        if self._check is not None:
            self.checks_skipped += 1
            return
        reference = self._keyframes[-1]
        prior = invert_transform(reference.pose) @ self.pose
        future = self._runner.submit(_check_job, prepared.astype(np.float32), reference.features, self.config, prior)
        self._check = _Check(reference, self.pose.copy(), keyframe, stamp_s, future)

    def _apply_check(self) -> None:
        """Apply a finished check: its keyframe joins the global keyframes; an accepted global
        estimate that disagrees with the tracker beyond the tolerance corrects the pose and the map
        from that keyframe on (a WARN)."""
        check = self._check
        if check is None or not check.future.done():
            return
        self._check = None
        features, result = check.future.result()
        pose = check.pose
        if not result.accepted:
            self._check_outcome = f"check rejected ({result.reason}); tracking kept"
        else:
            corrected = check.reference.pose @ result.transformation
            rotation_deg, translation = motion_magnitude(invert_transform(pose) @ corrected)
            agreement = f"{translation:.2f} m / {rotation_deg:.2f} deg"
            if self._beyond_tolerance(invert_transform(pose) @ corrected):
                correction = corrected @ invert_transform(pose)
                self.pose = correction @ self.pose
                self.tracker.map.correct(correction, check.keyframe)
                self._check_outcome = self._check_warning = (
                    f"check disagreed by {agreement}, over the tolerance: pose corrected by the learned registration")
                pose = corrected
            else:
                self._check_outcome = f"check agreed within {agreement}"
        self._keyframes.append(_GlobalKeyframe(pose.copy(), features, check.stamp))


def _check_job(points: np.ndarray, reference: Features, config: RegistrationConfig,
               prior: np.ndarray) -> tuple[Features, RegistrationResult]:
    """Describe a keyframe and register it globally against ``reference`` from the tracker's ``prior``."""
    features = compute_features(points, config, "keyframe")
    return features, register_features(features, reference, config, prior)


def _moved(covariance: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """A left covariance in frame ``b`` expressed in frame ``a`` (``transform`` = T_a_b)."""
    moved = adjoint(transform)
    return moved @ covariance @ moved.T
