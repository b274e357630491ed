"""KPConv layers and the KPFCN encoder blocks (rigid kernels, linear influence, sum aggregation)."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from dbenet_core.kpconv.kernel_points import kernel_points

SHADOW_COORDINATE = 1e6
LEAKY_SLOPE = 0.1


def gather_with_shadow(features: Tensor, indices: Tensor) -> Tensor:
    """Rows ``features[indices]`` [Q, k, C], the shadow index (``len(features)``) reading zeros."""
    padded = torch.cat([features, features.new_zeros((1, features.shape[1]))])
    return padded[indices]


class Neighborhood:
    """Queries [Q, 3], supports [S, 3] (metres) and neighbour indices [Q, k] (shadow index S) of one
    KPConv geometry, with the kernel influences of each (radius, extent) computed once per forward
    and shared by every KPConv of that layer."""

    def __init__(self, queries: Tensor, supports: Tensor, neighbors: Tensor) -> None:
        self.queries, self.supports, self.neighbors = queries, supports, neighbors
        self.counts = (neighbors < len(supports)).sum(dim=1, keepdim=True).clamp(min=1)
        self._influences: dict[tuple[float, float], Tensor] = {}

    def influence(self, kernel: Tensor, radius: float, kp_extent: float) -> Tensor:
        """max(0, 1 - |x_j - q - k_i| / kp_extent) as [Q, K, k] for ``kernel`` [K, 3] of that radius."""
        key = (radius, kp_extent)
        if key not in self._influences:
            padded = torch.cat([self.supports, self.supports.new_full((1, 3), SHADOW_COORDINATE)])
            offsets = padded[self.neighbors] - self.queries[:, None, :]
            squared = offsets.square().sum(-1, keepdim=True) - 2.0 * offsets @ kernel.T + kernel.square().sum(-1)
            distances = squared.clamp(min=0.0).sqrt()
            self._influences[key] = torch.clamp(1.0 - distances / kp_extent, min=0.0).transpose(1, 2)
        return self._influences[key]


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
        """Features [Q, out] at ``hood.queries`` from ``features`` [S, in] at ``hood.supports``."""
        influence = hood.influence(self.kernel_points, self.radius, self.kp_extent)
        weighted = torch.bmm(influence, gather_with_shadow(features, hood.neighbors))
        out = weighted.reshape(len(hood.queries), -1) @ self.weight.reshape(-1, self.weight.shape[-1])
        return out / hood.counts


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
        shortcut = gather_with_shadow(features, hood.neighbors).amax(dim=1) if self.strided else features
        return nn.functional.leaky_relu(out + self.unary_shortcut(shortcut), LEAKY_SLOPE)
