"""The map seen from above, with the trajectory, as a PNG (matplotlib, no display needed).

The map's points are binned on an x-y raster (the map frame's axes, at most :data:`MAX_PIXELS`
pixels along the longer side, no finer than the map's voxel) and each pixel is shaded by how many
points lie above it (log scale): walls and poles, many points stacked, are dark; open ground light.
The raster keeps the figure's cost and size fixed however large the map.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

MAX_PIXELS = 1600


def plot_map(path: Path | str, points: np.ndarray, positions: np.ndarray, voxel: float, title: str = "") -> None:
    """Write the PNG of ``points`` [V, 3] and the sensor ``positions`` [T, 3] (metres, map frame)
    to ``path``; axes in metres relative to the first position (UTM-sized numbers stay readable)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot

    origin = positions[0, :2] if len(positions) else points[:, :2].min(axis=0)
    xy = points[:, :2] - origin
    low, high = xy.min(axis=0), xy.max(axis=0)
    pixel = max(float((high - low).max()) / MAX_PIXELS, voxel)
    bins = np.maximum(np.ceil((high - low) / pixel).astype(int), 1)
    density, x_edges, y_edges = np.histogram2d(xy[:, 0], xy[:, 1], bins=bins,
                                               range=[[low[0], low[0] + bins[0] * pixel], [low[1], low[1] + bins[1] * pixel]])
    figure, axes = pyplot.subplots(figsize=(8, 8))
    axes.imshow(np.log1p(density.T), origin="lower", cmap="gray_r",
                extent=(x_edges[0], x_edges[-1], y_edges[0], y_edges[-1]), interpolation="nearest")
    track = positions[:, :2] - origin
    axes.plot(track[:, 0], track[:, 1], "r-", linewidth=1.2, label="trajectory")
    if len(track):
        axes.plot(track[0, 0], track[0, 1], "go", label="start")
    axes.set_xlabel(_axis_label("x", origin[0]))
    axes.set_ylabel(_axis_label("y", origin[1]))
    axes.set_aspect("equal")
    axes.legend(loc="upper right")
    axes.set_title(title)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    pyplot.close(figure)


def _axis_label(axis: str, offset: float) -> str:
    """``x (m)``, or ``x - 500000.000 (m)`` for an axis shifted by the first position."""
    return f"{axis} (m)" if abs(offset) < 5e-4 else f"{axis} - {offset:.3f} (m)"
