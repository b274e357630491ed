"""Sequential scan-to-scan odometry (like KISS-ICP's ``register_frame``) on top of
:func:`dbenet_core.registration.register_features`.

Frames: ``pose`` is ``T_odom_base`` (the first scan's sensor frame is ``odom``); metres, seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbenet_core.config import RegistrationConfig
from dbenet_core.geometry import scale_motion
from dbenet_core.registration import Features, RegistrationResult, compute_features, register_features


@dataclass
class OdometryStep:
    """What one :meth:`Odometry.register_frame` call did: ``result`` (None on the first frame and
    on re-initialisation), ``pose`` (4x4 ``T_odom_base`` after this frame), whether the frame was
    accepted, whether the state was re-initialised, and the current run of rejections."""

    result: RegistrationResult | None
    pose: np.ndarray
    accepted: bool
    reinitialized: bool
    consecutive_rejections: int


class Odometry:
    """Sequential scan-to-scan registration with a constant-velocity prior.

    Each frame is registered against the last accepted scan, whose :class:`Features` are reused.
    The prior seeds the ICP refinement and is the reference of the jump gates. When frames come
    with stamps (seconds), it is the last accepted relative motion scaled to the time since the
    reference scan (:func:`~dbenet_core.geometry.scale_motion`), so frames dropped or rejected in
    between (a busy node drops frames) stretch it as they should. Without stamps it is the last
    accepted one-frame motion, compounded once per frame rejected since then (a motion accepted
    across a gap of rejected frames does not replace the one-frame motion). After
    ``max_consecutive_rejections`` rejections in a row the next scan becomes the new reference
    (the pose continues from the last accepted pose, the prior restarts from identity).
    """

    def __init__(self, config: RegistrationConfig, max_consecutive_rejections: int = 5) -> None:
        self.config = config
        self.max_consecutive_rejections = max_consecutive_rejections
        self.reset()

    def reset(self) -> None:
        """Forget everything: the next frame starts a new trajectory at the identity pose."""
        self.pose = np.eye(4)
        self.poses: list[np.ndarray] = []
        self._reference: Features | None = None
        self._reference_stamp: float | None = None
        self._motion = np.eye(4)
        self._motion_seconds: float | None = None
        self._rejections = 0

    def register_frame(self, points: np.ndarray, stamp_s: float | None = None) -> OdometryStep:
        """Register ``[N, 3]`` points (metres, sensor frame), taken at ``stamp_s`` seconds when
        known, against the previous accepted scan."""
        features = compute_features(points, self.config, "scan")
        if self._reference is None or self._rejections >= self.max_consecutive_rejections:
            reinitialized = self._reference is not None
            self._reference, self._reference_stamp = features, stamp_s
            self._motion, self._motion_seconds, self._rejections = np.eye(4), None, 0
            if not reinitialized:
                self.poses.append(self.pose.copy())
            return OdometryStep(None, self.pose.copy(), not reinitialized, reinitialized, 0)
        elapsed = None if stamp_s is None or self._reference_stamp is None else stamp_s - self._reference_stamp
        timed = elapsed is not None and elapsed > 0
        if timed and self._motion_seconds:
            prior = scale_motion(self._motion, elapsed / self._motion_seconds)
        else:
            prior = np.linalg.matrix_power(self._motion, self._rejections + 1)
        result = register_features(features, self._reference, self.config, prior)
        if result.accepted:
            self.pose = self.pose @ result.transformation
            self.poses.append(self.pose.copy())
            if timed:
                self._motion, self._motion_seconds = result.transformation, elapsed
            elif self._rejections == 0:
                self._motion, self._motion_seconds = result.transformation, None
            self._reference, self._reference_stamp, self._rejections = features, stamp_s, 0
        else:
            self._rejections += 1
        return OdometryStep(result, self.pose.copy(), result.accepted, False, self._rejections)
