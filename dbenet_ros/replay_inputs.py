"""What every replay mode checks and reads before its work: the output folder, the selected
clouds of the bag, and the ground truth (a KITTI file, one pose per cloud, or the bag's own by
stamp: :mod:`dbenet_ros.ground_truth`); and the JSON of its metrics.

Frames and units: poses 4x4 T_world_sensor, stamps in nanoseconds.
"""

from __future__ import annotations

import math
import shutil
import tempfile
from dataclasses import dataclass
from itertools import chain, count
from pathlib import Path
from typing import Any

import numpy as np

from dbenet_core.errors import InputError
from dbenet_core.io import unwritable_reason
from dbenet_core.trajectory import Trajectory
from dbenet_ros.ground_truth import ground_truth_at, ground_truth_from_bag
from msg_tools.bags import ReadReport, count_messages, iter_pointclouds

OUTPUT_NAMES = ("bag", "trajectory_tum.txt", "trajectory_kitti.txt", "trajectory.png", "metrics.json")


class ReplayError(InputError):
    """Unusable replay input: output folder in use, bad parameters file, ground truth that does not fit."""


def json_safe(value: Any) -> Any:
    """``value`` with non-finite floats as strings (JSON has no inf / NaN)."""
    if isinstance(value, dict):
        return {key: json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(item) for item in value]
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def check_out_dir(out_dir: Path, overwrite: bool = False) -> None:
    """Check the output folder before any work, changing nothing: ReplayError for a file, a place
    that cannot be written, or a non-empty folder without ``overwrite``."""
    if out_dir.exists() and not out_dir.is_dir():
        raise ReplayError(f"--out {out_dir} is a file, not a folder")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not overwrite:
        raise ReplayError(f"--out {out_dir} already exists and is not empty; pass --overwrite to replace "
                          "the replay outputs in it")
    if (reason := unwritable_reason(out_dir)) is not None:
        raise ReplayError(f"--out {out_dir} cannot be written: {reason}")


def prepare_out_dir(out_dir: Path) -> None:
    """Create the (checked) output folder, removing replay's own earlier outputs (:data:`OUTPUT_NAMES`,
    ``--overwrite``) and keeping anything else there."""
    try:
        for name in OUTPUT_NAMES:
            target = out_dir / name
            shutil.rmtree(target) if target.is_dir() else target.unlink(missing_ok=True)
        out_dir.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=out_dir).close()
    except OSError as err:
        raise ReplayError(f"--out {out_dir} cannot be written: {err.strerror or err}") from err


@dataclass
class ReplayInputs:
    """A replay's checked inputs: the ``first`` selected cloud and the rest (``clouds``), the bag
    index of the first and the step (``start``, ``every``), how many are selected (``total``), the
    damage ``report``, and the ground truth: ``truth_poses`` (one per cloud of the topic) or
    ``in_bag`` (by stamp), or neither."""

    first: Any
    clouds: Any
    start: int
    every: int
    total: int
    report: ReadReport
    truth_poses: np.ndarray | None
    in_bag: Trajectory | None

    def scans(self):
        """(bag index, cloud) of every selected cloud, in bag order."""
        return zip(count(self.start, self.every), chain([self.first], self.clouds))

    def truth_for(self, stamps_ns: list[int], poses: list[np.ndarray], indices: list[int]
                  ) -> tuple[Trajectory, np.ndarray | None, str | None, str | None]:
        """(the trajectory of ``poses`` at ``stamps_ns``, the truth poses at its clouds (bag
        ``indices``), their source, a note when the bag's truth does not cover them)."""
        trajectory = Trajectory(stamps_ns, poses)
        if self.truth_poses is not None:
            return trajectory, self.truth_poses[indices], "file", None
        truth = None if self.in_bag is None else ground_truth_at(trajectory.stamps_ns, self.in_bag)
        note = None
        if self.in_bag is not None and truth is None and len(trajectory):
            note = (f"{self.in_bag.source} has no pose at every cloud stamp (within 1 ms, or between poses at "
                    "most 0.5 s apart): no ATE / RPE")
        return trajectory, truth, None if truth is None else self.in_bag.source, note


def open_inputs(bag: Path, out_dir: Path, topic: str | None, start: int | None, end: int | None, every: int,
                overwrite: bool, ground_truth_poses: np.ndarray | None, ground_truth_topic: str | None,
                ground_truth_frame: str | None) -> ReplayInputs:
    """Check ``out_dir``, the selection and the ground truth (as :func:`dbenet_ros.replay.replay` says) before any
    work, then prepare ``out_dir``. ReplayError, BagError, GroundTruthError, TrajectoryError."""
    check_out_dir(out_dir, overwrite)
    report = ReadReport()
    clouds = iter_pointclouds(bag, topic, start, end, every, on_error="report", report=report)
    first = next(clouds, None)
    if first is None:
        raise ReplayError(f"{bag}: no cloud selected (start={start}, end={end}, every={every})")
    selected = range(*slice(start, end, every).indices(count_messages(bag, first.topic)))
    if ground_truth_poses is not None and len(ground_truth_poses) < selected[-1] + 1:
        raise ReplayError(f"--gt has {len(ground_truth_poses)} poses, the selection reaches cloud {selected[-1]} "
                          f"of {first.topic}: one pose per cloud is needed")
    in_bag = None if ground_truth_poses is not None else ground_truth_from_bag(
        bag, first.frame_id, ground_truth_topic, ground_truth_frame)
    prepare_out_dir(out_dir)
    return ReplayInputs(first, clouds, start or 0, every, len(selected), report, ground_truth_poses, in_bag)
