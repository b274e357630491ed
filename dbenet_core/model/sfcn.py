"""SFCN: FCGF's ResUNetBN2C on :mod:`dbenet_core.sparse`, with MinkowskiEngine's module names.

The network is split into :meth:`SFCN.encode` (conv1 .. block4, stride 1 -> 8) and
:meth:`SFCN.decode` (conv4_tr .. final, stride 8 -> 1) so that DBENet can fuse the stride-8
features in between. Module names are FCGF's / IMFNet's (``conv1``, ``norm1.bn``, ``block1.conv1``,
..., ``conv4_tr``, ..., ``final``); ME's ``<conv>.kernel`` is this package's ``<conv>.weight``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from dbenet_core.model.config import scaled_width
from dbenet_core.sparse import SparseBatchNorm, SparseConv3d, SparseTensor, cat

CHANNELS = (32, 64, 128, 256)
TR_CHANNELS = (64, 64, 64, 128)


def scaled_channels(width: float) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Encoder and decoder widths of an SFCN ``width`` times as wide as FCGF's (1.0: ResUNetBN2C's
    :data:`CHANNELS` / :data:`TR_CHANNELS`, the layout FCGF and IMFNet checkpoints have)."""
    return tuple(scaled_width(c, width) for c in CHANNELS), tuple(scaled_width(c, width) for c in TR_CHANNELS)


def relu(x: SparseTensor) -> SparseTensor:
    """ReLU of a sparse tensor's features."""
    return x.replace(torch.relu(x.feats))


class BasicBlock(nn.Module):
    """Residual block: conv3 -> BN -> ReLU -> conv3 -> BN -> (+ input) -> ReLU (ME's BasicBlockBN)."""

    def __init__(self, channels: int, bn_momentum: float) -> None:
        super().__init__()
        self.conv1 = SparseConv3d(channels, channels, kernel_size=3)
        self.norm1 = SparseBatchNorm(channels, momentum=bn_momentum)
        self.conv2 = SparseConv3d(channels, channels, kernel_size=3)
        self.norm2 = SparseBatchNorm(channels, momentum=bn_momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        return x.replace(torch.relu(out.feats + x.feats))


@dataclass
class EncoderOutput:
    """SFCN encoder outputs at tensor strides 1, 2, 4 and 8 (after their ReLU)."""

    s1: SparseTensor
    s2: SparseTensor
    s4: SparseTensor
    s8: SparseTensor


class SFCN(nn.Module):
    """ResUNetBN2C layers as direct attributes (so the state-dict keys are ME's)."""

    ENCODER_PREFIXES = tuple(f"{kind}{i}" for i in range(1, 5) for kind in ("conv", "norm", "block"))
    DECODER_PREFIXES = tuple(f"{kind}{i}_tr" for i in range(2, 5) for kind in ("conv", "norm", "block")) + (
        "conv1_tr",
        "final",
    )

    def __init__(self, in_channels: int = 1, out_channels: int = 32, conv1_kernel_size: int = 5, bn_momentum: float = 0.05,
                 width: float = 1.0):
        super().__init__()
        channels, tr_channels = scaled_channels(width)
        self.bottleneck_channels = channels[-1]
        widths = (in_channels,) + channels
        for i in range(1, 5):
            kernel, stride = (conv1_kernel_size, 1) if i == 1 else (3, 2)
            setattr(self, f"conv{i}", SparseConv3d(widths[i - 1], widths[i], kernel_size=kernel, stride=stride))
            setattr(self, f"norm{i}", SparseBatchNorm(widths[i], momentum=bn_momentum))
            setattr(self, f"block{i}", BasicBlock(widths[i], bn_momentum))
        decoder_inputs = {4: channels[3], 3: channels[2] + tr_channels[3], 2: channels[1] + tr_channels[2]}
        for i in (4, 3, 2):
            tr = tr_channels[i - 1]
            setattr(self, f"conv{i}_tr", SparseConv3d(decoder_inputs[i], tr, kernel_size=3, stride=2, transposed=True))
            setattr(self, f"norm{i}_tr", SparseBatchNorm(tr, momentum=bn_momentum))
            setattr(self, f"block{i}_tr", BasicBlock(tr, bn_momentum))
        self.conv1_tr = SparseConv3d(channels[0] + tr_channels[1], tr_channels[0], kernel_size=1)
        self.final = SparseConv3d(tr_channels[0], out_channels, kernel_size=1, bias=True)

    def _stage(self, name: str, x: SparseTensor, target: SparseTensor | None = None) -> SparseTensor:
        conv, norm, block = (getattr(self, f"{kind}{name}") for kind in ("conv", "norm", "block"))
        return relu(block(norm(conv(x, target))))

    def encode(self, x: SparseTensor) -> EncoderOutput:
        """Stride-1 input (one feature per voxel) -> encoder outputs at strides 1, 2, 4, 8."""
        s1 = self._stage("1", x)
        s2 = self._stage("2", s1)
        s4 = self._stage("3", s2)
        return EncoderOutput(s1, s2, s4, self._stage("4", s4))

    def decode(self, s8: SparseTensor, skips: EncoderOutput) -> Tensor:
        """Stride-8 features (fused or not) -> unnormalised descriptors [N_1, out] on ``skips.s1``'s sites."""
        out = cat(self._stage("4_tr", s8, skips.s4), skips.s4)
        out = cat(self._stage("3_tr", out, skips.s2), skips.s2)
        out = cat(self._stage("2_tr", out, skips.s1), skips.s1)
        return self.final(relu(self.conv1_tr(out))).feats
