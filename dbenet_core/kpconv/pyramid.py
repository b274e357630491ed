"""KPConv input pyramid of a batch: grid-subsampled layers and their neighbour indices."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dbenet_core.kpconv.errors import KPConvError
from dbenet_core.kpconv.neighbors import SupportTree
from dbenet_core.kpconv.subsampling import grid_subsample


@dataclass
class KPConvPyramid:
    """Layers of a batch of clouds, stacked cloud after cloud (metres, the clouds' own frames).

    ``points[l]`` [N_l, 3] float64: the barycentres of layer l (cell dl_l = dl_0 * 2**l).
    ``lengths[l]`` [B] int64: points of each cloud in layer l.
    ``neighbors[l]`` [N_l, limit_l] int64: layer-l neighbours of layer-l points (radius r_l),
    shadow index N_l. ``pools[l]`` [N_{l+1}, limit_l] int64: layer-l neighbours of layer-(l+1)
    points (radius r_l), shadow index N_l; used by the strided blocks.
    """

    points: list[np.ndarray]
    lengths: list[np.ndarray]
    neighbors: list[np.ndarray]
    pools: list[np.ndarray]

    @property
    def num_layers(self) -> int:
        return len(self.points)


def _stack_indices(per_cloud: list[np.ndarray], support_lengths: np.ndarray) -> np.ndarray:
    """Stack per-cloud neighbour indices (modified in place), offsetting real indices and mapping
    shadows to the total."""
    total, offset = int(support_lengths.sum()), 0
    for indices, length in zip(per_cloud, support_lengths):
        shadows = indices >= length
        indices += offset
        indices[shadows] = total
        offset += int(length)
    return per_cloud[0] if len(per_cloud) == 1 else np.concatenate(per_cloud)


def _search(
    trees: list[SupportTree], queries: list[np.ndarray], radius: float, limit: int, support_lengths: np.ndarray
) -> np.ndarray:
    """Stacked neighbour indices of each cloud's queries among that cloud's tree of supports."""
    return _stack_indices([t.radius_neighbors(q, radius, limit) for t, q in zip(trees, queries)], support_lengths)


def build_pyramid(
    clouds: Sequence[np.ndarray],
    first_subsampling_dl: float,
    neighbor_limits: Sequence[int],
    radius_factor: float = 2.5,
) -> KPConvPyramid:
    """Grid-subsample each cloud into ``len(neighbor_limits)`` layers and search their neighbours.

    Layer 0 is the cloud subsampled at ``first_subsampling_dl`` metres; layer l at dl_0 * 2**l;
    neighbourhood radius r_l = ``radius_factor`` * dl_l; at most ``neighbor_limits[l]`` neighbours
    (the nearest ones) per point. One k-d tree per cloud and layer serves both the layer's own
    neighbours and the pools of the next layer.
    """
    if not clouds:
        raise KPConvError("build_pyramid needs at least one cloud")
    num_layers = len(neighbor_limits)
    if num_layers < 1:
        raise KPConvError("neighbor_limits must name at least one layer")
    layers: list[list[np.ndarray]] = []
    for cloud in clouds:
        points, per_layer = cloud, []
        for layer in range(num_layers):
            points = grid_subsample(points, first_subsampling_dl * 2**layer)
            per_layer.append(points)
        if len(per_layer[0]) == 0:
            raise KPConvError("a cloud of the batch is empty")
        layers.append(per_layer)
    lengths = [np.array([len(c[layer]) for c in layers], dtype=np.int64) for layer in range(num_layers)]
    neighbors, pools = [], []
    for layer in range(num_layers):
        radius = radius_factor * first_subsampling_dl * 2**layer
        limit = int(neighbor_limits[layer])
        trees = [SupportTree(c[layer]) for c in layers]
        neighbors.append(_search(trees, [c[layer] for c in layers], radius, limit, lengths[layer]))
        if layer + 1 < num_layers:
            pools.append(_search(trees, [c[layer + 1] for c in layers], radius, limit, lengths[layer]))
    points = [np.concatenate([c[layer] for c in layers]) for layer in range(num_layers)]
    return KPConvPyramid(points=points, lengths=lengths, neighbors=neighbors, pools=pools)
