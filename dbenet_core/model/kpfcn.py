"""KPFCN: the kernel-point-convolution encoder branch of DBENet (DESIGN 2.4)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from dbenet_core.kpconv.blocks import Neighborhood, ResnetBottleneckBlock, SimpleBlock
from dbenet_core.kpconv.errors import KPConvError
from dbenet_core.kpconv.pyramid import KPConvPyramid
from dbenet_core.model.config import scaled_width

# (block kind, output channels); every strided block moves to the next KPConv layer.
ARCHITECTURE = (
    ("simple", 64),
    ("resnetb", 128),
    ("resnetb_strided", 128),
    ("resnetb", 256),
    ("resnetb", 256),
    ("resnetb_strided", 256),
    ("resnetb", 512),
    ("resnetb", 512),
    ("resnetb_strided", 512),
    ("resnetb", 1024),
)


@dataclass
class KPFCNInput:
    """Torch view of a :class:`~dbenet_core.kpconv.pyramid.KPConvPyramid` (float32 metres, int64 indices)."""

    points: list[Tensor]
    lengths: list[Tensor]
    neighbors: list[Tensor]
    pools: list[Tensor]

    @classmethod
    def from_pyramid(cls, pyramid: KPConvPyramid) -> "KPFCNInput":
        def tensors(arrays, dtype):
            return [torch.as_tensor(a, dtype=dtype) for a in arrays]

        return cls(
            points=tensors(pyramid.points, torch.float32),
            lengths=tensors(pyramid.lengths, torch.int64),
            neighbors=tensors(pyramid.neighbors, torch.int64),
            pools=tensors(pyramid.pools, torch.int64),
        )

    def to(self, device: torch.device | str) -> "KPFCNInput":
        def moved(items):
            return [t.to(device) for t in items]

        return KPFCNInput(moved(self.points), moved(self.lengths), moved(self.neighbors), moved(self.pools))


class KPFCN(nn.Module):
    """simple, resnetb, resnetb_strided, ... resnetb (1024), last unary (-> ``out_channels``).

    Layer l works at dl_l = ``first_subsampling_dl`` * 2**l metres, KPConv radius
    ``conv_radius`` * dl_l, kernel extent ``kp_extent`` * dl_l. Input: one feature (1) per
    layer-0 point; output: ``out_channels`` features per point of the last layer. Every block is
    ``width_scale`` times as wide as in :data:`ARCHITECTURE` (1.0: the paper's KPFCN).
    """

    def __init__(
        self,
        first_subsampling_dl: float,
        in_channels: int = 1,
        out_channels: int = 128,
        conv_radius: float = 2.5,
        kp_extent: float = 2.0,
        bn_momentum: float = 0.02,
        width_scale: float = 1.0,
    ) -> None:
        super().__init__()
        blocks, layers, layer, width = [], [], 0, in_channels
        for kind, base in ARCHITECTURE:
            channels = scaled_width(base, width_scale)
            dl = first_subsampling_dl * 2**layer
            radius, extent = conv_radius * dl, kp_extent * dl
            if kind == "simple":
                blocks.append(SimpleBlock(width, channels, radius, extent, bn_momentum))
            else:
                strided = kind == "resnetb_strided"
                blocks.append(ResnetBottleneckBlock(width, channels, radius, extent, bn_momentum, strided))
            layers.append((layer, kind == "resnetb_strided"))
            layer += kind == "resnetb_strided"
            width = channels
        self.encoder_blocks = nn.ModuleList(blocks)
        self.block_layers = layers
        self.num_layers = layer + 1
        self.last_unary = nn.Linear(width, out_channels)

    def forward(self, inputs: KPFCNInput) -> Tensor:
        """Features [N_last, out_channels] on ``inputs.points[-1]`` (all clouds stacked)."""
        if len(inputs.points) != self.num_layers:
            raise KPConvError(f"KPFCN needs a {self.num_layers}-layer pyramid, got {len(inputs.points)} layers")
        points = inputs.points
        convs = [Neighborhood(p, p, n) for p, n in zip(points, inputs.neighbors)]
        pools = [Neighborhood(q, s, n) for q, s, n in zip(points[1:], points, inputs.pools)]
        features = points[0].new_ones((len(points[0]), 1))
        for block, (layer, strided) in zip(self.encoder_blocks, self.block_layers):
            features = block(pools[layer] if strided else convs[layer], features)
        return self.last_unary(features)
