"""Trajectories: time-stamped rigid poses, their interpolation in time, TUM and KITTI pose files.

A :class:`Trajectory` holds poses ``T_world_frame`` [T, 4, 4] (metres) at ``stamps_ns`` [T]
(int64 nanoseconds, the clock of message header stamps), in increasing stamp order; a KITTI pose
file carries no stamps (one pose per scan), so its trajectory has ``stamps_ns`` None. Between two
poses a pose is interpolated with its translation linear in time and its rotation along the
geodesic (slerp). Files:

- TUM: one line ``t x y z qx qy qz qw`` a pose (seconds, metres, unit quaternion x, y, z, w);
  ``#`` comment lines and blank lines are skipped;
- KITTI: one line of 12 numbers a pose, the row-major top 3 x 4 of the matrix
  (:mod:`dbenet_core.datasets.kitti`, the one KITTI parser).

Bag pose topics and /tf become trajectories through :mod:`dbenet_core.bag_poses`.
"""

from __future__ import annotations

from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from dbenet_core.datasets.kitti import read_poses, write_poses
from dbenet_core.errors import InputError
from dbenet_core.geometry import invert_transform, make_transform, scale_motion
from msg_tools.quaternions import rotation_to_quaternion

TUM_VALUES = 8
KITTI_VALUES = 12
NANOSECONDS_PER_SECOND = 1_000_000_000


class TrajectoryError(InputError):
    """A pose file or pose source that cannot be read, or stamps a trajectory has no pose at."""


@dataclass
class Trajectory:
    """Poses ``T_world_frame`` [T, 4, 4] (metres) at ``stamps_ns`` [T] int64 ns (None: no stamps, a
    KITTI file), ``source``, what they were read from (for messages and reports), and ``world``,
    the name of the world frame when the source names it (a pose topic's header frame_id), else "".
    Built in stamp order: the poses are sorted by stamp, and of poses at the same stamp the first is kept."""

    stamps_ns: np.ndarray | None
    poses: np.ndarray
    source: str = ""
    world: str = ""

    def __post_init__(self) -> None:
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if self.stamps_ns is None:
            return
        stamps = np.asarray(self.stamps_ns, dtype=np.int64).reshape(-1)
        if len(stamps) != len(self.poses):
            raise ValueError(f"{len(stamps)} stamps for {len(self.poses)} poses")
        order = np.argsort(stamps, kind="stable")
        first = np.concatenate([[True], np.diff(stamps[order]) > 0])
        self.stamps_ns, self.poses = stamps[order][first], self.poses[order][first]

    def __len__(self) -> int:
        return len(self.poses)

    def covers(self, stamps_ns: np.ndarray, tolerance_ns: int = 0, max_gap_ns: int | None = None) -> np.ndarray:
        """Whether :meth:`at` has a pose at each of ``stamps_ns`` (ns): a pose within ``tolerance_ns``
        of it, or poses on both sides at most ``max_gap_ns`` apart (None: any gap); bool [N]."""
        return self._bracket(stamps_ns, tolerance_ns, max_gap_ns)[3]

    def at(self, stamps_ns: np.ndarray, tolerance_ns: int = 0, max_gap_ns: int | None = None) -> np.ndarray:
        """Poses [N, 4, 4] at ``stamps_ns`` (ns): the pose within ``tolerance_ns`` of a stamp as it is,
        else the one interpolated between the poses before and after it (at most ``max_gap_ns``
        apart; None: any gap). Raises :class:`TrajectoryError` for a stamp that :meth:`covers` not
        (outside the trajectory's span, or in a wider gap); mask with :meth:`covers` first to keep the rest."""
        lower, upper, fraction, covered = self._bracket(stamps_ns, tolerance_ns, max_gap_ns)
        if not covered.all():
            outside = int((~covered).sum())
            span = f"{self.stamps_ns[0] / 1e9:.3f}-{self.stamps_ns[-1] / 1e9:.3f} s" if len(self) else "no pose"
            raise TrajectoryError(f"the {self.source or 'trajectory'} ({span}) has no pose at {outside} of "
                                  f"{len(covered)} stamps")
        poses = [self.poses[i] @ scale_motion(invert_transform(self.poses[i]) @ self.poses[j], f)
                 for i, j, f in zip(lower, upper, fraction)]
        return np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)

    def _bracket(self, stamps_ns: np.ndarray, tolerance_ns: int, max_gap_ns: int | None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(pose before, pose after, fraction of the way between them, covered) of each stamp; a
        stamp within the tolerance of a pose has that pose as both."""
        if self.stamps_ns is None:
            raise TrajectoryError(f"the {self.source or 'trajectory'} has no stamps (one pose per scan): "
                                  "it has no pose at a time")
        query = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        known = self.stamps_ns
        if len(known) == 0:
            nothing = np.zeros(len(query), dtype=int)
            return nothing, nothing, np.zeros(len(query)), np.zeros(len(query), dtype=bool)
        after = np.searchsorted(known, query)  # the first pose at or after each stamp
        lower, upper = np.clip(after - 1, 0, len(known) - 1), np.clip(after, 0, len(known) - 1)
        nearest = np.where(np.abs(known[lower] - query) <= np.abs(known[upper] - query), lower, upper)
        exact = np.abs(known[nearest] - query) <= tolerance_ns
        between = (after > 0) & (after < len(known))
        if max_gap_ns is not None:
            between &= known[upper] - known[lower] <= max_gap_ns
        lower, upper = np.where(exact, nearest, lower), np.where(exact, nearest, upper)
        span = known[upper] - known[lower]
        fraction = np.where(span > 0, (query - known[lower]) / np.maximum(span, 1), 0.0)
        return lower, upper, fraction, exact | between


def read_trajectory(path: Path | str) -> Trajectory:
    """The trajectory of a TUM (8 numbers a line, stamped) or KITTI (12 numbers a line, no stamps)
    pose file, told apart by its first line; raises :class:`TrajectoryError` (a KITTI file's
    errors: :class:`~dbenet_core.datasets.kitti.KittiError`) for a file that is neither."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise TrajectoryError(f"cannot read the pose file {path}: {error}") from None
    rows = [(number, line.split()) for number, line in enumerate(lines, start=1)
            if line.strip() and not line.lstrip().startswith("#")]
    if not rows:
        raise TrajectoryError(f"{path}: no poses")
    if len(rows[0][1]) == KITTI_VALUES:
        trajectory = Trajectory(None, read_poses(path), f"KITTI file {path.name}")
    elif len(rows[0][1]) == TUM_VALUES:
        trajectory = _tum_trajectory(path, rows)
    else:
        raise TrajectoryError(f"{path}:{rows[0][0]}: expected TUM rows 't x y z qx qy qz qw' or KITTI rows of 12 "
                              f"numbers, found {len(rows[0][1])} values")
    if not np.isfinite(trajectory.poses).all():
        raise TrajectoryError(f"{path}: poses contain NaN or Inf")
    return trajectory


def _stamp_ns(token: str) -> int:
    """Nanoseconds of a TUM time in seconds, exact for its decimal digits."""
    return int((Decimal(token) * NANOSECONDS_PER_SECOND).to_integral_value())


def _tum_trajectory(path: Path, rows: list[tuple[int, list[str]]]) -> Trajectory:
    stamps, values = [], []
    for number, tokens in rows:
        if len(tokens) != TUM_VALUES:
            raise TrajectoryError(f"{path}:{number}: expected {TUM_VALUES} values 't x y z qx qy qz qw', "
                                  f"found {len(tokens)}")
        try:
            stamps.append(_stamp_ns(tokens[0]))
            values.append([float(token) for token in tokens[1:]])
        except (ValueError, InvalidOperation):
            raise TrajectoryError(f"{path}:{number}: not a list of numbers: {' '.join(tokens)[:60]!r}") from None
    values = np.asarray(values)
    if not np.isfinite(values).all():
        raise TrajectoryError(f"{path}: poses contain NaN or Inf")
    if (np.linalg.norm(values[:, 3:], axis=1) < 1e-12).any():
        raise TrajectoryError(f"{path}: a quaternion of zero norm")
    rotations = Rotation.from_quat(values[:, 3:]).as_matrix()
    poses = [make_transform(rotation, position) for rotation, position in zip(rotations, values[:, :3])]
    return Trajectory(np.asarray(stamps, dtype=np.int64), poses, f"TUM file {path.name}")


def write_tum(path: Path | str, trajectory: Trajectory) -> None:
    """Write a stamped trajectory as TUM lines ``time x y z qx qy qz qw`` (seconds to the ns, metres)."""
    if trajectory.stamps_ns is None:
        raise TrajectoryError(f"the {trajectory.source or 'trajectory'} has no stamps: a TUM file needs them")
    lines = []
    for stamp_ns, pose in zip(trajectory.stamps_ns, trajectory.poses):
        values = " ".join(f"{v:.9f}" for v in (*pose[:3, 3], *rotation_to_quaternion(pose[:3, :3])))
        lines.append(f"{int(stamp_ns) // NANOSECONDS_PER_SECOND}.{int(stamp_ns) % NANOSECONDS_PER_SECOND:09d} {values}\n")
    Path(path).write_text("".join(lines))


def write_kitti(path: Path | str, trajectory: Trajectory) -> None:
    """Write the poses as KITTI lines: the top 3 x 4 of each, 12 numbers a line (no stamps)."""
    write_poses(path, trajectory.poses)
