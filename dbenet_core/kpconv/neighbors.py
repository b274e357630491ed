"""Radius neighbours with a per-layer neighbour limit, padded with a shadow index."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from dbenet_core.kpconv.errors import KPConvError
from dbenet_core.kpconv.subsampling import check_points, grid_subsample

CALIBRATION_PERCENTILE = 80.0


class SupportTree:
    """A k-d tree over supports [S, 3] (metres) answering radius-neighbour queries, so that one
    tree serves every query set searched against the same supports."""

    def __init__(self, supports: np.ndarray) -> None:
        self.supports = check_points(supports, "supports")
        self.tree = cKDTree(self.supports) if len(self.supports) else None

    def radius_neighbors(self, queries: np.ndarray, radius: float, limit: int) -> np.ndarray:
        """As :func:`radius_neighbors` against this tree's supports."""
        queries = check_points(queries, "queries")
        if not radius > 0:
            raise KPConvError(f"neighbour radius must be positive, got {radius}")
        if limit < 1:
            raise KPConvError(f"neighbour limit must be at least 1, got {limit}")
        if len(queries) == 0 or self.tree is None:
            return np.full((len(queries), limit), len(self.supports), dtype=np.int64)
        _, indices = self.tree.query(queries, k=limit, distance_upper_bound=radius, workers=-1)
        return np.asarray(indices, dtype=np.int64).reshape(len(queries), limit)


def radius_neighbors(queries: np.ndarray, supports: np.ndarray, radius: float, limit: int) -> np.ndarray:
    """Indices [Q, limit] (int64) of the ``limit`` nearest supports within ``radius`` metres of each query.

    Rows are sorted by distance; missing neighbours are the shadow index ``len(supports)``.
    """
    queries = check_points(queries, "queries")
    return SupportTree(supports).radius_neighbors(queries, radius, limit)


def neighborhood_sizes(points: np.ndarray, radius: float) -> np.ndarray:
    """Number of points (the query included) within ``radius`` metres of each point, int64 [N]."""
    points = check_points(points)
    return np.asarray(cKDTree(points).query_ball_point(points, radius, return_length=True, workers=-1), dtype=np.int64)


def calibrate_neighbor_limits(
    clouds: Sequence[np.ndarray],
    first_subsampling_dl: float,
    num_layers: int = 4,
    radius_factor: float = 2.5,
    percentile: float = CALIBRATION_PERCENTILE,
) -> list[int]:
    """Per-layer neighbour limits: the ``percentile`` of neighbourhood sizes over sample clouds.

    Layer l is the cloud grid-subsampled at dl_l = first_subsampling_dl * 2**l (metres) and its
    neighbourhood radius is radius_factor * dl_l, as in :func:`~dbenet_core.kpconv.pyramid.build_pyramid`.
    """
    if not clouds:
        raise KPConvError("calibrate_neighbor_limits needs at least one sample cloud")
    sizes: list[list[np.ndarray]] = [[] for _ in range(num_layers)]
    for cloud in clouds:
        points = check_points(cloud, "sample cloud")
        for layer in range(num_layers):
            cell = first_subsampling_dl * 2**layer
            points = grid_subsample(points, cell)
            sizes[layer].append(neighborhood_sizes(points, radius_factor * cell))
    return [max(1, int(np.ceil(np.percentile(np.concatenate(s), percentile)))) for s in sizes]
