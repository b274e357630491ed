"""The motion prior of sequential odometry: the constant-velocity model (the last accepted motion,
scaled to the time since the last pose) and the gap rule.

Frames: a motion is T_sj_sk (the current sensor frame in the previous pose's); seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbenet_core.geometry import scale_motion


@dataclass
class Prior:
    """The prior motion T_previous_current, and a warning when the scan comes after a gap."""

    motion: np.ndarray
    gap: str | None


class MotionModel:
    """Constant velocity over stamps (or over scans when there are none). After more than
    ``max_prior_seconds`` without a pose the scan comes after a gap: the prior is then extrapolated
    over that cap only."""

    def __init__(self, max_prior_seconds: float) -> None:
        self.max_prior_seconds = max_prior_seconds
        self.reset()

    def reset(self) -> None:
        """Forget the motion: the next prior is the identity."""
        self.motion, self.motion_seconds = np.eye(4), None
        self.pose_stamp: float | None = None

    def elapsed(self, stamp_s: float | None) -> float | None:
        """Seconds from the last pose to ``stamp_s`` (None without stamps)."""
        return None if stamp_s is None or self.pose_stamp is None else stamp_s - self.pose_stamp

    def prior(self, stamp_s: float | None, rejections: int) -> Prior:
        """The prior for a scan at ``stamp_s``; without stamps the last one-frame motion,
        compounded once per scan ``rejections`` since."""
        elapsed, gap = self.elapsed(stamp_s), None
        if elapsed is not None and elapsed > self.max_prior_seconds:
            gap = (f"gap of {elapsed:.2f} s > max_prior_seconds {self.max_prior_seconds}: "
                   "registered globally, the prior capped and without jump gates")
            elapsed = self.max_prior_seconds
        if elapsed is not None and self.motion_seconds:
            return Prior(scale_motion(self.motion, elapsed / self.motion_seconds), gap)
        return Prior(np.linalg.matrix_power(self.motion, rejections + 1), gap)

    def extrapolate(self, stamp_s: float) -> np.ndarray | None:
        """The motion over the whole time since the last pose (no cap), None without a velocity."""
        if self.pose_stamp is None or not self.motion_seconds:
            return None
        return scale_motion(self.motion, (stamp_s - self.pose_stamp) / self.motion_seconds)

    def update(self, motion: np.ndarray, stamp_s: float | None, velocity: bool, rejections: int) -> None:
        """A pose was accepted ``motion`` (T_previous_current) after the last one; with ``velocity``
        that motion becomes the constant-velocity model (without stamps only when no scan was
        rejected in between, whose count would be unknown)."""
        elapsed = self.elapsed(stamp_s)
        if velocity and elapsed is not None and elapsed > 0:
            self.motion, self.motion_seconds = motion, elapsed
        elif velocity and rejections == 0:
            self.motion, self.motion_seconds = motion, None
        self.pose_stamp = stamp_s
