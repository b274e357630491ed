"""Trajectory outputs of an odometry run: TUM / KITTI files, a plot, and ATE / RPE / latency figures.

Poses are 4x4 T_odom_sensor (metres); stamps are integer nanoseconds (input header stamps).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dbenet_core.datasets.kitti import write_poses
from dbenet_core.geometry import scale_motion
from dbenet_core.metrics import ErrorStatistics, absolute_trajectory_error, relative_pose_error
from msg_tools.poses import matrix_to_pose

MAX_INTERPOLATION_NS = 500_000_000  # truth poses farther apart than this are not interpolated between


@dataclass
class Trajectory:
    """Poses ``[T, 4, 4]`` and their stamps ``[T]`` (ns)."""

    stamps_ns: np.ndarray
    poses: np.ndarray

    @classmethod
    def of(cls, stamps_ns: list[int], poses: list[np.ndarray]) -> Trajectory:
        return cls(np.asarray(stamps_ns, dtype=np.int64), np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4))

    def __len__(self) -> int:
        return len(self.stamps_ns)


def write_tum(path: Path | str, trajectory: Trajectory) -> None:
    """TUM format: one line ``time x y z qx qy qz qw`` per pose (seconds, metres)."""
    lines = []
    for stamp_ns, pose in zip(trajectory.stamps_ns, trajectory.poses):
        position, quaternion = matrix_to_pose(pose)
        values = " ".join(f"{v:.9f}" for v in (*position, *quaternion))
        lines.append(f"{int(stamp_ns) // 10**9}.{int(stamp_ns) % 10**9:09d} {values}\n")
    Path(path).write_text("".join(lines))


def write_kitti(path: Path | str, trajectory: Trajectory) -> None:
    """KITTI format: the first 3 rows of each pose, 12 numbers a line."""
    write_poses(path, trajectory.poses)


def ground_truth_at(stamps_ns: np.ndarray, truth: Trajectory, tolerance_ns: int = 1_000_000,
                    max_interval_ns: int = MAX_INTERPOLATION_NS) -> np.ndarray | None:
    """Ground-truth poses at ``stamps_ns``: the truth pose within ``tolerance_ns`` of a stamp, else
    one interpolated (translation linearly, rotation along its rotation vector) between the truth
    poses just before and after it when they are at most ``max_interval_ns`` apart (ground truth at
    another rate or phase than the clouds, as the /tf of the ROS 1 KITTI converters); None when any
    stamp has neither."""
    if len(truth) == 0:
        return None
    order = np.argsort(truth.stamps_ns, kind="stable")
    sorted_stamps, sorted_poses = truth.stamps_ns[order], truth.poses[order]
    poses = []
    for stamp in np.asarray(stamps_ns, dtype=np.int64):
        after = int(np.searchsorted(sorted_stamps, stamp))
        near = [i for i in (after - 1, after) if 0 <= i < len(order)]
        nearest = min(near, key=lambda i: abs(int(sorted_stamps[i]) - int(stamp)))
        if abs(int(sorted_stamps[nearest]) - int(stamp)) <= tolerance_ns:
            poses.append(sorted_poses[nearest])
            continue
        if len(near) < 2 or int(sorted_stamps[after]) - int(sorted_stamps[after - 1]) > max_interval_ns:
            return None
        before, later = sorted_poses[after - 1], sorted_poses[after]
        fraction = (int(stamp) - int(sorted_stamps[after - 1])) / (int(sorted_stamps[after]) - int(sorted_stamps[after - 1]))
        poses.append(before @ scale_motion(np.linalg.inv(before) @ later, fraction))
    return np.asarray(poses)


def _statistics(statistics: ErrorStatistics) -> dict[str, float]:
    return {"rmse": statistics.rmse, "mean": statistics.mean, "median": statistics.median, "max": statistics.max,
            "count": statistics.count}


def trajectory_errors(estimate: np.ndarray, truth: np.ndarray) -> dict[str, dict[str, float]]:
    """ATE (m, SE(3)-aligned) and one-frame RPE (m, deg) of an estimate against the truth, both
    ``[T, 4, 4]`` with the truth re-expressed relative to its first pose."""
    truth = np.linalg.inv(truth[0]) @ truth
    rpe_translation, rpe_rotation = relative_pose_error(estimate, truth)
    return {
        "ate_m": _statistics(absolute_trajectory_error(estimate, truth)),
        "rpe_translation_m": _statistics(rpe_translation),
        "rpe_rotation_deg": _statistics(rpe_rotation),
    }


def latency_figures(latencies_s: list[float]) -> dict[str, float]:
    """p50 / p95 / max of per-frame processing latencies, in milliseconds."""
    if not latencies_s:
        return {"p50_ms": 0.0, "p95_ms": 0.0, "max_ms": 0.0}
    milliseconds = 1000.0 * np.asarray(latencies_s)
    return {"p50_ms": float(np.percentile(milliseconds, 50)), "p95_ms": float(np.percentile(milliseconds, 95)),
            "max_ms": float(milliseconds.max())}


def plot_trajectory(path: Path | str, estimate: np.ndarray, truth: np.ndarray | None = None, title: str = "") -> None:
    """PNG of the x-y path of ``estimate`` (and ``truth``, re-expressed relative to its first pose)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot

    figure, axes = pyplot.subplots(figsize=(6, 6))
    if truth is not None:
        relative = np.linalg.inv(truth[0]) @ truth
        axes.plot(relative[:, 0, 3], relative[:, 1, 3], "k--", label="ground truth")
    axes.plot(estimate[:, 0, 3], estimate[:, 1, 3], "b.-", label="dbenet odometry")
    axes.set_xlabel("x (m)")
    axes.set_ylabel("y (m)")
    axes.set_aspect("equal", adjustable="datalim")
    axes.grid(True)
    axes.legend()
    axes.set_title(title)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    pyplot.close(figure)
