"""Figures of an odometry run: ATE / RPE against the ground truth, latency percentiles, the x-y plot.

Poses are 4x4 T_odom_sensor (metres), ``[T, 4, 4]``; the trajectory files are written by
:mod:`dbenet_core.trajectory`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dbenet_core.evaluation.metrics import ErrorStatistics, absolute_trajectory_error, relative_pose_error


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
