"""KPConv layers and the KPFCN encoder blocks (rigid kernels, linear influence, sum aggregation)."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from dbenet_core.kpconv.kernel_points import kernel_points

SHADOW_COORDINATE = 1e6
LEAKY_SLOPE = 0.1
# Bytes of per-chunk temporaries (gathered neighbour features, influences) per intra-op thread:
# small enough to stay in cache and to be reused by the allocator instead of freshly mapped pages.
CHUNK_BYTES = 1 << 20


def pad_with_shadow(features: Tensor, value: float = 0.0) -> Tensor:
    """``features`` [S, C] with one more row of ``value`` [S + 1, C], read by the shadow index S."""
    return torch.cat([features, features.new_full((1, features.shape[1]), value)])


def query_chunks(num_queries: int, row_bytes: int) -> list[slice]:
    """Consecutive query slices covering ``num_queries`` rows of ``row_bytes`` each, about
    CHUNK_BYTES per intra-op thread in a slice (one empty slice when there are no queries)."""
    size = max(1, CHUNK_BYTES * torch.get_num_threads() // max(1, row_bytes))
    return [slice(start, start + size) for start in range(0, max(num_queries, 1), size)]


def max_pool(features: Tensor, neighbors: Tensor) -> Tensor:
    """Per query the channel-wise max [Q, C] of ``features`` [S, C] over its neighbours [Q, k],
    the shadow index S reading zeros; neighbour rows are gathered chunk by chunk of queries."""
    padded = pad_with_shadow(features)
    k, width = neighbors.shape[1], features.shape[1]
    chunks = query_chunks(len(neighbors), features.element_size() * k * width)
    return torch.cat(
        [padded.index_select(0, neighbors[rows].reshape(-1)).view(-1, k, width).amax(dim=1) for rows in chunks]
    )


class Neighborhood:
    """Queries [Q, 3], supports [S, 3] (metres) and neighbour indices [Q, k] (shadow index S) of one
    KPConv geometry, with the kernel influences of each (radius, extent) computed once per forward
    and shared by every KPConv of that layer."""

    def __init__(self, queries: Tensor, supports: Tensor, neighbors: Tensor) -> None:
        self.queries, self.supports, self.neighbors = queries, supports, neighbors
        self.counts = (neighbors < len(supports)).sum(dim=1, keepdim=True).clamp(min=1)
        self._influences: dict[tuple[float, float], Tensor] = {}

    def influence(self, kernel: Tensor, radius: float, kp_extent: float) -> Tensor:
        """max(0, 1 - |x_j - q - k_i| / kp_extent) as [Q, K, k] for ``kernel`` [K, 3] of that radius
        (zero for shadow neighbours; a transposed view of a contiguous [Q, k, K] tensor).

        A constant of the geometry (no gradient), computed chunk by chunk of queries with
        |x_j - q - k_i|^2 = |x_j - q|^2 - 2 (x_j - q) . k_i + |k_i|^2.
        """
        key = (radius, kp_extent)
        if key not in self._influences:
            with torch.no_grad():
                self._influences[key] = self._compute_influence(kernel, kp_extent).transpose(1, 2)
        return self._influences[key]

    def _compute_influence(self, kernel: Tensor, kp_extent: float) -> Tensor:
        padded = pad_with_shadow(self.supports, SHADOW_COORDINATE)
        num_queries, k = self.neighbors.shape
        result = self.queries.new_empty((num_queries, k, len(kernel)))
        doubled, kernel_norms = (-2.0 * kernel).T, kernel.square().sum(-1)
        for rows in query_chunks(num_queries, result.element_size() * k * (len(kernel) + 3)):
            gathered = padded.index_select(0, self.neighbors[rows].reshape(-1)).view(-1, k, 3)
            offsets = gathered - self.queries[rows, None, :]
            squared = torch.matmul(offsets, doubled, out=result[rows])
            squared.add_(offsets.square().sum(-1, keepdim=True)).add_(kernel_norms).clamp_(min=0.0).sqrt_()
            squared.div_(-kp_extent).add_(1.0).clamp_(min=0.0)
        return result


class KPConv(nn.Module):
    """Rigid kernel-point convolution.

    For query q with neighbours x_j (within the convolution ``radius``, metres) and kernel points
    k_i (the stored "center" disposition scaled to ``radius``):
    out(q) = (1 / n_q) sum_j sum_i max(0, 1 - |x_j - q - k_i| / kp_extent) W_i^T f_j,
    n_q the number of real (non-shadow) neighbours. ``weight`` is [15, in, out].
    """

    def __init__(self, in_channels: int, out_channels: int, radius: float, kp_extent: float) -> None:
        super().__init__()
        points = torch.from_numpy(kernel_points(radius))
        self.register_buffer("kernel_points", points, persistent=False)
        self.radius = float(radius)
        self.kp_extent = float(kp_extent)
        self.weight = nn.Parameter(torch.empty(len(points), in_channels, out_channels))
        bound = 1.0 / math.sqrt(len(points) * in_channels)
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, hood: Neighborhood, features: Tensor) -> Tensor:
        """Features [Q, out] at ``hood.queries`` from ``features`` [S, in] at ``hood.supports``.

        Chunk by chunk of queries: gather the neighbours' features [n, k, in], weight them by the
        influences (bmm to [n, K, in]), contract kernel points and channels with ``weight``.
        """
        influence = hood.influence(self.kernel_points, self.radius, self.kp_extent)
        padded = pad_with_shadow(features)
        k, width = hood.neighbors.shape[1], features.shape[1]
        weight = self.weight.reshape(-1, self.weight.shape[-1])
        chunks = query_chunks(len(hood.queries), features.element_size() * k * (width + len(self.kernel_points)))
        outs = []
        for rows in chunks:
            neighbours = padded.index_select(0, hood.neighbors[rows].reshape(-1)).view(-1, k, width)
            outs.append(torch.bmm(influence[rows], neighbours).flatten(1) @ weight)
        return torch.cat(outs) / hood.counts


class UnaryBlock(nn.Module):
    """Linear (no bias) -> BatchNorm -> LeakyReLU(0.1) (no activation when ``relu`` is False)."""

    def __init__(self, in_channels: int, out_channels: int, bn_momentum: float, relu: bool = True) -> None:
        super().__init__()
        self.mlp = nn.Linear(in_channels, out_channels, bias=False)
        self.batch_norm = nn.BatchNorm1d(out_channels, momentum=bn_momentum)
        self.relu = relu

    def forward(self, features: Tensor) -> Tensor:
        out = self.batch_norm(self.mlp(features))
        return nn.functional.leaky_relu(out, LEAKY_SLOPE) if self.relu else out


class SimpleBlock(nn.Module):
    """KPFCN "simple" block (also the middle of "resnetb"): KPConv -> BatchNorm -> LeakyReLU(0.1)."""

    def __init__(self, in_channels: int, out_channels: int, radius: float, kp_extent: float, bn_momentum: float) -> None:
        super().__init__()
        self.kpconv = KPConv(in_channels, out_channels, radius, kp_extent)
        self.batch_norm = nn.BatchNorm1d(out_channels, momentum=bn_momentum)

    def forward(self, hood: Neighborhood, features: Tensor) -> Tensor:
        out = self.batch_norm(self.kpconv(hood, features))
        return nn.functional.leaky_relu(out, LEAKY_SLOPE)


class ResnetBottleneckBlock(nn.Module):
    """KPFCN "resnetb" block; ``strided`` makes it "resnetb_strided" (queries on the next layer).

    unary in -> out/4, KPConv out/4 -> out/4, unary out/4 -> out (no activation), plus a shortcut
    (max-pooled over the neighbours when strided, unary when the widths differ), LeakyReLU(0.1).
    """

    def __init__(
        self, in_channels: int, out_channels: int, radius: float, kp_extent: float, bn_momentum: float, strided: bool
    ) -> None:
        super().__init__()
        middle = out_channels // 4
        self.strided = strided
        self.unary1 = UnaryBlock(in_channels, middle, bn_momentum) if in_channels != middle else nn.Identity()
        self.kpconv = SimpleBlock(middle, middle, radius, kp_extent, bn_momentum)
        self.unary2 = UnaryBlock(middle, out_channels, bn_momentum, relu=False)
        self.unary_shortcut = (
            UnaryBlock(in_channels, out_channels, bn_momentum, relu=False) if in_channels != out_channels else nn.Identity()
        )

    def forward(self, hood: Neighborhood, features: Tensor) -> Tensor:
        out = self.unary2(self.kpconv(hood, self.unary1(features)))
        shortcut = max_pool(features, hood.neighbors) if self.strided else features
        return nn.functional.leaky_relu(out + self.unary_shortcut(shortcut), LEAKY_SLOPE)
