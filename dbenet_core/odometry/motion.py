"""The motion prior of sequential odometry: the stream's measured period, the constant-velocity
model (the last accepted motion scaled to the time since the last pose), the gap rule, and the
statistics of how far tracked poses depart from the prior, which set the jump gate.

Frames: a motion is T_sj_sk (the current sensor frame in the previous pose's); seconds, metres,
degrees. Nothing here assumes a rate: times are measured in periods of the stream.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from dbenet_core.config import OdometryConfig
from dbenet_core.geometry import invert_transform, motion_magnitude, project_se3, scale_motion

# Stamp differences kept to measure the period, and prior deviations kept for the jump gate.
PERIOD_WINDOW = 15
DEVIATION_WINDOW = 30


@dataclass
class Prior:
    """The prior motion T_previous_current, the time since the last pose in ``periods`` of the
    stream (1 when unknown), and a warning when the scan comes after a gap."""

    motion: np.ndarray
    periods: float
    gap: str | None


class MotionModel:
    """Constant velocity over stamps (over scans when there are none), with the stream's period
    measured as the median of the last stamp differences. A scan more than ``gap_periods`` periods
    after the last pose comes after a gap; the prior is extrapolated over the whole time."""

    def __init__(self, config: OdometryConfig) -> None:
        self.config = config
        self._differences: deque[float] = deque(maxlen=PERIOD_WINDOW)
        self._last_stamp: float | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the motion and its statistics (a new segment); the period is the stream's and stays."""
        self.motion, self.motion_seconds = np.eye(4), None
        self.pose_stamp: float | None = None
        self._deviations: deque[tuple[float, float]] = deque(maxlen=DEVIATION_WINDOW)

    def observe(self, stamp_s: float | None) -> None:
        """A scan stamped ``stamp_s`` arrived (refused stamps are not observed)."""
        if stamp_s is not None and self._last_stamp is not None and stamp_s > self._last_stamp:
            self._differences.append(stamp_s - self._last_stamp)
        self._last_stamp = stamp_s if stamp_s is not None else self._last_stamp

    @property
    def period(self) -> float | None:
        """The stream's period (s), None before two stamped scans."""
        return float(np.median(self._differences)) if self._differences else None

    def elapsed(self, stamp_s: float | None) -> float | None:
        """Seconds from the last pose to ``stamp_s`` (None without stamps)."""
        return None if stamp_s is None or self.pose_stamp is None else stamp_s - self.pose_stamp

    def prior(self, stamp_s: float | None, rejections: int) -> Prior:
        """The prior for a scan at ``stamp_s``; without stamps the last one-frame motion,
        compounded once per scan ``rejections`` since."""
        elapsed, period = self.elapsed(stamp_s), self.period
        if elapsed is None or period is None:
            return Prior(np.linalg.matrix_power(self.motion, rejections + 1), float(rejections + 1), None)
        periods = max(elapsed / period, 1.0)
        gap = None
        if periods > self.config.gap_periods:
            gap = (f"gap of {elapsed:.2f} s ({periods:.1f} periods of {period:.3f} s > gap_periods "
                   f"{self.config.gap_periods:g}): prior extrapolated over the gap, jump gate widened")
        motion = scale_motion(self.motion, elapsed / self.motion_seconds) if self.motion_seconds else self.motion
        return Prior(project_se3(motion), periods, gap)

    def update(self, motion: np.ndarray, stamp_s: float | None, velocity: bool, rejections: int) -> None:
        """A pose was accepted ``motion`` (T_previous_current) after the last one; with ``velocity``
        that motion becomes the constant-velocity model (without stamps only when no scan was
        rejected in between, whose count would be unknown)."""
        elapsed = self.elapsed(stamp_s)
        if velocity and elapsed is not None and elapsed > 0:
            self.motion, self.motion_seconds = project_se3(motion), elapsed
        elif velocity and rejections == 0:
            self.motion, self.motion_seconds = project_se3(motion), None
        self.pose_stamp = stamp_s

    def restart(self, jump: np.ndarray) -> None:
        """After a global recovery that moved the estimate by ``jump`` (T_prior_recovered, the
        prior pose's frame): the last motion before the fault, seen from the recovered frame
        (``jump^-1 motion jump``), so a sensor that was moved keeps its way of moving."""
        self.motion = project_se3(invert_transform(jump) @ self.motion @ jump)

    def record(self, deviation: np.ndarray, periods: float) -> None:
        """An accepted tracked pose departed from the prior by ``deviation`` (4x4) over ``periods``."""
        rotation_deg, translation = motion_magnitude(deviation)
        self._deviations.append((translation / periods, rotation_deg / periods))

    def deviation_sigma(self) -> tuple[float, float]:
        """RMS departure of tracked poses from the prior per period (m, deg); zeros before any."""
        if not self._deviations:
            return 0.0, 0.0
        values = np.asarray(self._deviations)
        return float(np.sqrt(np.mean(values[:, 0]**2))), float(np.sqrt(np.mean(values[:, 1]**2)))

    def departure_per_second(self) -> tuple[float, float]:
        """RMS departure of tracked poses from the prior per second (m/s, deg/s); per scan of
        0.1 s without stamps."""
        sigma_m, sigma_deg = self.deviation_sigma()
        period = self.period or 0.1
        return sigma_m / period, sigma_deg / period

    def jump_gate(self, periods: float) -> tuple[float, float]:
        """The largest departure from the prior (m, deg) that tracking may make unconfirmed after
        ``periods``: ``jump_sigmas`` times the RMS departure, at least ``max_correction`` /
        ``max_correction_deg``, per period elapsed."""
        sigma_m, sigma_deg = self.deviation_sigma()
        config = self.config
        return (periods * max(config.max_correction, config.jump_sigmas * sigma_m),
                periods * max(config.max_correction_deg, config.jump_sigmas * sigma_deg))
