"""The one per-scan step of sequential mode, shared by the node's callback, ``replay`` and the
benchmark so that the three cannot drift: a scan (points, stamp, frame_id, per-point times) in,
the output messages and a diagnostic report out.

Frames and units as in :mod:`dbenet_ros.outputs`: stamps in nanoseconds (header stamps, never wall
time), points in metres in the scan's sensor frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dbenet_core.config import OdometryConfig, RegistrationConfig
from dbenet_core.errors import DbenetError, InputError
from dbenet_core.odometry import Odometry, OdometryStep
from dbenet_ros.outputs import OutputBuilder, OutputOptions, step_status, step_values
from msg_tools.messages import Flavour


class OdometryStateError(DbenetError):
    """The odometry's own state (not the input) produced an output that cannot be published."""


@dataclass
class ScanReport:
    """What one scan produced: the odometry ``step`` (None when the input was refused), the
    output ``messages`` ({topic: message}, /diagnostics not included), the diagnostic ``level``
    ("OK" / "WARN" / "ERROR"), its ``text`` and figures (``values``)."""

    step: OdometryStep | None
    messages: dict[str, Any]
    level: str
    text: str
    values: dict[str, object] = field(default_factory=dict)


def report_values(step: OdometryStep) -> dict[str, object]:
    """Diagnostic figures of an odometry step (:func:`~dbenet_ros.outputs.step_values`) plus which
    estimator produced the pose, the tracker's figures when it ran, and the last keyframe check."""
    values: dict[str, object] = {**step_values(step), "estimator": step.estimator or "none"}
    if step.tracking is not None:
        tracked = step.tracking
        values.update(tracking_fitness=tracked.fitness, tracking_inlier_rmse_m=tracked.inlier_rmse,
                      tracking_distance_m=tracked.distance)
    values["last_check"] = step.check or "none"
    if step.notes:
        values["note"] = "; ".join(step.notes)
    return values


class SequentialStep:
    """Sequential odometry with its outputs: :meth:`process` one scan, :meth:`refuse` one that
    could not be read. The node gives an asynchronous :class:`Odometry` (keyframe checks on a
    worker thread, tracking never waits); offline (:meth:`offline`) the checks run in line."""

    def __init__(self, odometry: Odometry, outputs: OutputBuilder) -> None:
        self.odometry = odometry
        self.outputs = outputs

    @classmethod
    def offline(cls, config: RegistrationConfig, odometry: OdometryConfig, options: OutputOptions,
                flavour: Flavour = "rclpy") -> "SequentialStep":
        """The step as replay and the benchmark run it: checks in line, deterministic."""
        return cls(Odometry(config, odometry), OutputBuilder(options, flavour))

    def process(self, points: np.ndarray, stamp_ns: int, frame_id: str,
                times: np.ndarray | None = None) -> ScanReport:
        """Register ``[N, 3]`` points (metres, ``frame_id``) stamped ``stamp_ns`` (per-point
        ``times`` in seconds when the cloud has them). Raises the InputError family on an unusable
        cloud, :class:`OdometryStateError` (after re-initialising) when the odometry's own pose
        cannot be published."""
        step = self.odometry.register_frame(points, stamp_ns * 1e-9, frame_id, times)
        try:
            messages = self.outputs.odometry_step(step, points, stamp_ns, frame_id)
        except InputError as err:  # the odometry's own output, not the input: never "input refused"
            self.odometry.reinitialize()
            raise OdometryStateError(f"the odometry's own pose could not be published ({err}); "
                                     "re-initialised from the next scan") from err
        level, text = step_status(step, self.odometry.odometry.max_consecutive_rejections)
        values = {**report_values(step), "refused_stamps": self.odometry.refused_stamps}
        return ScanReport(step, messages, level, text, values)

    def refuse(self, reason: str) -> ScanReport:
        """The report of a scan that could not be used (malformed, unusable): an ERROR."""
        return ScanReport(None, {}, "ERROR", f"input refused: {reason}")

    def diagnostics(self, report: ScanReport, stamp_ns: int, extra: dict[str, object] | None = None,
                    hardware_id: str = "") -> Any:
        """/diagnostics message of ``report`` with ``extra`` figures (the node's counters)."""
        return self.outputs.diagnostics(report.level, report.text, {**report.values, **(extra or {})}, stamp_ns,
                                        hardware_id)

    def close(self) -> None:
        """Stop the check worker."""
        self.odometry.close()
