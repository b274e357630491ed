"""Trajectory outputs of an odometry run: TUM / KITTI files, a plot, and ATE / RPE / latency figures.

Poses are 4x4 T_odom_sensor (metres); stamps are integer nanoseconds (input header stamps).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dbenet_core.datasets.kitti import write_poses
from dbenet_core.metrics import ErrorStatistics, absolute_trajectory_error, relative_pose_error
from msg_tools.poses import matrix_to_pose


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


def ground_truth_at(stamps_ns: np.ndarray, truth: Trajectory, tolerance_ns: int = 1_000_000) -> np.ndarray | None:
    """Ground-truth poses at ``stamps_ns`` (nearest stamp within ``tolerance_ns``); None when any is missing."""
    if len(truth) == 0:
        return None
    order = np.argsort(truth.stamps_ns)
    sorted_stamps = truth.stamps_ns[order]
    after = np.searchsorted(sorted_stamps, stamps_ns)
    left, right = np.clip(after - 1, 0, len(order) - 1), np.clip(after, 0, len(order) - 1)
    nearest = np.where(np.abs(sorted_stamps[left] - stamps_ns) <= np.abs(sorted_stamps[right] - stamps_ns), left, right)
    if (np.abs(sorted_stamps[nearest] - stamps_ns) > tolerance_ns).any():
        return None
    return truth.poses[order[nearest]]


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
