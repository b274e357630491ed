"""What one :meth:`dbenet_core.odometry.Odometry.register_frame` call did, with one named
constructor per kind of outcome (accepted, rejected, refused, a segment's first scan).

Frames: ``pose`` is T_s0_sk (scan k's sensor frame in the odometry frame of the segment);
``motion`` is T_sj_sk from the previous published pose; ``covariance`` is 6x6 over (x, y, z, roll,
pitch, yaw) on the left, in the frame of the previous published pose. Metres, radians in the
covariance.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from dbenet_core.geometry import symmetric_positive_definite
from dbenet_core.registration import RegistrationResult
from dbenet_core.tracking import TrackResult

Estimator = Literal["learned", "tracking"]


@dataclass
class OdometryStep:
    """One scan's outcome.

    ``pose``: T_s0_sk after this scan; ``accepted``: a pose was estimated (published);
    ``reinitialized``: this scan starts a new segment; ``refused``: the scan was not used (a stamp
    that does not advance), the state is unchanged. ``estimator`` produced the pose (None on a
    first or re-initialising scan); ``motion`` and its ``covariance`` come from it; ``result`` is
    the learned registration when it ran (also when it was rejected), ``tracking`` the tracker's
    estimate when tracking ran. ``reason`` says why a scan was rejected or refused; ``check`` is
    the outcome of the last keyframe check; ``warnings`` what deserves a WARN even when a pose was
    published, ``notes`` what the diagnostics should say without a WARN (a confirmed jump)."""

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
    notes: list[str] = field(default_factory=list)

    @classmethod
    def estimated(cls, pose: np.ndarray, estimator: Estimator, motion: np.ndarray, covariance: np.ndarray,
                  **fields) -> "OdometryStep":
        """A published pose ``pose`` found by ``estimator``: ``motion`` T_sj_sk and its ``covariance``
        (kept symmetric positive definite)."""
        return cls(pose.copy(), True, False, 0, estimator=estimator, motion=motion,
                   covariance=symmetric_positive_definite(covariance), **fields)

    @classmethod
    def rejected(cls, pose: np.ndarray, rejections: int, reason: str, **fields) -> "OdometryStep":
        """No pose for this scan (``reason``); ``pose`` is the last published one."""
        return cls(pose.copy(), False, False, rejections, reason=reason, **fields)

    @classmethod
    def refused_scan(cls, pose: np.ndarray, rejections: int, reason: str, check: str | None) -> "OdometryStep":
        """The scan was not used at all (``reason``): the odometry's state is unchanged."""
        return cls(pose.copy(), False, False, rejections, reason=reason, refused=True, check=check)

    @classmethod
    def first(cls, pose: np.ndarray, reinitialized: bool, check: str | None) -> "OdometryStep":
        """A segment's first scan at ``pose``: the stream's start, or a re-initialisation."""
        return cls(pose.copy(), not reinitialized, reinitialized, 0, check=check)
