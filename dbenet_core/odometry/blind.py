"""Travel along directions the geometry does not constrain: there the motion comes from the prior,
so its error grows with the time travelled blind, and so must the published covariance.

Along an unconstrained direction the prior's velocity is wrong by at most sigma_v (the prior's
RMS departure per second, or ``blind_speed`` / ``blind_turn_rate_deg`` when that motion was never
observed in the segment) and the robot may accelerate by ``blind_acceleration`` /
``blind_angular_acceleration_deg``, so after t seconds blind the standard deviation is
sigma_v t + a t^2 / 2. A step's covariance adds the growth of the variance, so the variances the
odometry accumulates sum to the square of that standard deviation.

Frames: covariances 6x6 (x, y, z, roll, pitch, yaw; m^2, rad^2) of a small motion on the right of
the pose, in the sensor frame; metres, degrees, seconds.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from dbenet_core.config import OdometryConfig
from dbenet_core.tracking import TrackResult

# Seconds a scan counts for when the stream has no stamps.
UNSTAMPED_SECONDS = 0.1


class BlindTravel:
    """The standard deviation built up along unconstrained directions since the last scan that
    constrained every direction, and whether the segment has observed each kind of motion."""

    def __init__(self, config: OdometryConfig) -> None:
        self.config = config
        self.observed = [False, False]  # translation, rotation
        self.reset()

    def reset(self) -> None:
        """Every direction is constrained again."""
        self.seconds, self.sigma_m, self.sigma_deg = 0.0, 0.0, 0.0

    def forget(self) -> None:
        """A new segment: nothing observed yet."""
        self.observed = [False, False]
        self.reset()

    def covariance(self, tracked: TrackResult, seconds: float | None,
                   departure_per_second: tuple[float, float]) -> tuple[np.ndarray, str | None]:
        """The local covariance of a tracked step ``seconds`` after the last pose, given the
        prior's RMS departure per second (m/s, deg/s), and a WARN text when a direction was
        unconstrained."""
        degeneracy, config = tracked.degeneracy, self.config
        blind = (len(degeneracy.translation) > 0, len(degeneracy.rotation) > 0)
        for index, unconstrained in enumerate(blind):
            self.observed[index] |= not unconstrained
        if not degeneracy.any:
            self.reset()
            return tracked.local_covariance, None
        self.seconds += UNSTAMPED_SECONDS if seconds is None else seconds
        t = self.seconds
        speed = departure_per_second[0] if self.observed[0] else config.blind_speed
        turn_rate = departure_per_second[1] if self.observed[1] else config.blind_turn_rate_deg
        previous_m, previous_deg = self.sigma_m, self.sigma_deg
        self.sigma_m = speed * t + config.blind_acceleration * t**2 / 2.0 if blind[0] else 0.0
        self.sigma_deg = turn_rate * t + config.blind_angular_acceleration_deg * t**2 / 2.0 if blind[1] else 0.0
        keep = scipy.linalg.block_diag(degeneracy.keep_translation, degeneracy.keep_rotation)
        covariance = keep @ tracked.local_covariance @ keep.T
        growth_m = max(self.sigma_m**2 - previous_m**2, 0.0)
        growth_rad = max(np.radians(self.sigma_deg)**2 - np.radians(previous_deg)**2, 0.0)
        for vector in degeneracy.translation:
            covariance[:3, :3] += growth_m * np.outer(vector, vector)
        for vector in degeneracy.rotation:
            covariance[3:, 3:] += growth_rad * np.outer(vector, vector)
        warning = (f"degenerate geometry, unconstrained {degeneracy.describe()}: motion from the prior there, "
                   f"sigma {self.sigma_m:.2f} m / {self.sigma_deg:.1f} deg after {t:.1f} s blind")
        return covariance, warning
