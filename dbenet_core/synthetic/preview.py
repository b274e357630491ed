"""Top-view preview images (matplotlib, PNG) of a generated LiDAR scan and an indoor fragment."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dbenet_core.geometry import transform_points
from dbenet_core.synthetic.errors import SyntheticError
from dbenet_core.synthetic.fragments import Fragment


def _save_top_view(path: Path | str, x: np.ndarray, y: np.ndarray, colors: np.ndarray, title: str,
                   x_label: str, y_label: str, point_size: float, cmap: str | None = None) -> Path:
    from matplotlib.figure import Figure

    if len(x) == 0:
        raise SyntheticError(f"nothing to draw for {path}: the cloud is empty")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure = Figure(figsize=(8, 8))
    axes = figure.subplots()
    drawn = axes.scatter(x, y, c=colors, s=point_size, cmap=cmap, linewidths=0)
    if cmap is not None:
        figure.colorbar(drawn, ax=axes, shrink=0.7, label="height z (m)")
    axes.set_aspect("equal")
    axes.set(title=title, xlabel=x_label, ylabel=y_label)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    return path


def save_scan_preview(scan: np.ndarray, path: Path | str, max_range: float = 50.0) -> Path:
    """Top view (x forward, y left, metres) of a [N, 4] LiDAR scan within ``max_range``, coloured by height."""
    near = np.linalg.norm(scan[:, :2], axis=1) <= max_range
    points = scan[near]
    return _save_top_view(path, points[:, 0], points[:, 1], points[:, 2], f"synthetic LiDAR scan ({len(scan)} points)",
                          "x forward (m)", "y left (m)", 0.3, cmap="viridis")


def save_fragment_preview(fragment: Fragment, path: Path | str) -> Path:
    """Top view of a fragment in the world frame (x, y metres, floor and ceiling cut), in its colours."""
    world = transform_points(fragment.points, fragment.pose)
    keep = (world[:, 2] > 0.03) & (world[:, 2] < 2.2)
    colors = fragment.colors[keep] if fragment.colors is not None else "k"
    return _save_top_view(path, world[keep, 0], world[keep, 1], colors,
                          f"synthetic fragment {fragment.scene} #{fragment.index} ({len(fragment.points)} points)",
                          "world x (m)", "world y (m)", 0.5)
