"""Grid subsampling anchored at the origin: one barycentre per occupied cell."""

from __future__ import annotations

import numpy as np

from dbenet_core.kpconv.errors import KPConvError


def check_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    """``points`` as a float64 [N, 3] array; raises :class:`KPConvError` unless it is a finite [N, 3] array."""
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] != 3:
        raise KPConvError(f"{name} must be an [N, 3] array, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.number):
        raise KPConvError(f"{name} must be numeric, got dtype {array.dtype}")
    array = array.astype(np.float64, copy=False)
    if not np.isfinite(array).all():
        raise KPConvError(f"{name} contains NaN or infinite coordinates")
    return array


def cell_ranks(cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rank [N] of each integer cell [N, 3] among the distinct cells in lexicographic (x, y, z)
    order, and the number of points [M] of each distinct cell (int64).

    Equivalent to ``np.unique(cells, axis=0, return_inverse=True, return_counts=True)[1:]`` but
    sorts one int64 key per point (the cell's row-major index in the cells' bounding box), which
    has the same order; falls back to the row sort when the box has more than 2**63 cells.
    """
    low, high = cells.min(axis=0), cells.max(axis=0)
    extent = [int(h) - int(l) + 1 for l, h in zip(low, high)]
    if extent[0] * extent[1] * extent[2] < 2**63:
        shifted = cells - low
        key = (shifted[:, 0] * extent[1] + shifted[:, 1]) * extent[2] + shifted[:, 2]
        _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    else:
        _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    return inverse.reshape(-1), counts


def grid_subsample(points: np.ndarray, cell_size: float) -> np.ndarray:
    """Barycentres [M, 3] (float64, metres) of the points in each cell floor(p / cell_size).

    The grid is anchored at the origin of the points' frame, so translating the cloud by a whole
    number of cells translates the result by the same amount. Cells come out in lexicographic
    (x, y, z) order of their integer coordinates.
    """
    points = check_points(points)
    if not cell_size > 0:
        raise KPConvError(f"cell_size must be positive, got {cell_size}")
    if len(points) == 0:
        return np.zeros((0, 3))
    inverse, counts = cell_ranks(np.floor(points / cell_size).astype(np.int64))
    sums = np.stack([np.bincount(inverse, weights=points[:, axis], minlength=len(counts)) for axis in range(3)], axis=1)
    return sums / counts[:, None]
