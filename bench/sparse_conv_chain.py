"""The network of the sparse-convolution benchmark (bench/sparse_conv.py): FCGF ResUNetBN2C's
convolution chain without batch norm, and the 3DMatch fragment it runs on."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from dbenet_core.datasets.paths import shared_data_folder
from dbenet_core.sparse import SparseConv3d, SparseTensor, cat

REPO_ROOT = Path(__file__).resolve().parents[1]
FRAGMENT = shared_data_folder() / "3dmatch" / "redkitchen_0_5" / "cloud_bin_0.npy"
VOXEL_SIZE = 0.025


@dataclass(frozen=True)
class LayerSpec:
    """One convolution of the chain."""

    name: str
    in_channels: int
    out_channels: int
    kernel_size: int
    stride: int = 1
    transposed: bool = False
    bias: bool = False


def resunet_layers(conv1_kernel_size: int = 5) -> list[LayerSpec]:
    """The convolutions of FCGF's ResUNetBN2C (channels 32, 64, 128, 256; decoder 64, 64, 64, 128)."""
    layers = [LayerSpec("conv1", 1, 32, conv1_kernel_size)]

    def block(name: str, channels: int) -> list[LayerSpec]:
        return [LayerSpec(f"{name}_conv{i}", channels, channels, 3) for i in (1, 2)]

    layers += block("block1", 32)
    for level, (cin, cout) in enumerate([(32, 64), (64, 128), (128, 256)], start=2):
        layers += [LayerSpec(f"conv{level}", cin, cout, 3, stride=2)] + block(f"block{level}", cout)
    for level, (cin, cout) in [(4, (256, 128)), (3, (256, 64)), (2, (128, 64))]:
        layers += [LayerSpec(f"conv{level}_tr", cin, cout, 3, stride=2, transposed=True)]
        layers += block(f"block{level}_tr", cout)
    layers += [LayerSpec("conv1_tr", 96, 64, 1), LayerSpec("final", 64, 32, 1, bias=True)]
    return layers


class ConvChain(nn.Module):
    """ResUNetBN2C's data flow over :func:`resunet_layers` (ReLU, residual blocks, U-Net skips)."""

    def __init__(self, specs: list[LayerSpec]) -> None:
        super().__init__()
        self.specs = {spec.name: spec for spec in specs}
        self.convs = nn.ModuleDict(
            {
                s.name: SparseConv3d(s.in_channels, s.out_channels, s.kernel_size, s.stride, s.bias, s.transposed)
                for s in specs
            }
        )
        self.calls: dict[str, tuple[SparseTensor, SparseTensor | None]] = {}

    def conv(self, name: str, x: SparseTensor, target: SparseTensor | None = None) -> SparseTensor:
        """Apply one convolution and remember its input (for the per-layer measurements)."""
        self.calls[name] = (x, target)
        return self.convs[name](x, target)

    def block(self, name: str, x: SparseTensor) -> SparseTensor:
        """Residual BasicBlock without batch norm: relu(x + conv2(relu(conv1(x))))."""
        hidden = relu(self.conv(f"{name}_conv1", x))
        return relu(x.replace(self.conv(f"{name}_conv2", hidden).feats + x.feats))

    def forward(self, x: SparseTensor) -> SparseTensor:
        """Stride-1 input [N, 1] -> stride-1 output [N, 32]."""
        s1 = self.block("block1", relu(self.conv("conv1", x)))
        s2 = self.block("block2", relu(self.conv("conv2", s1)))
        s4 = self.block("block3", relu(self.conv("conv3", s2)))
        s8 = self.block("block4", relu(self.conv("conv4", s4)))
        up4 = cat(self.block("block4_tr", relu(self.conv("conv4_tr", s8, s4))), s4)
        up2 = cat(self.block("block3_tr", relu(self.conv("conv3_tr", up4, s2))), s2)
        up1 = cat(self.block("block2_tr", relu(self.conv("conv2_tr", up2, s1))), s1)
        return self.conv("final", relu(self.conv("conv1_tr", up1)))


def relu(x: SparseTensor) -> SparseTensor:
    """ReLU on the features."""
    return x.replace(torch.relu(x.feats))


def distinct_layers(chain: ConvChain) -> dict[tuple, list[str]]:
    """Layer names grouped by (input stride, shape, kernel, stride, transposed): same shape and same kernel map."""
    groups: dict[tuple, list[str]] = {}
    for name, (x, _) in chain.calls.items():
        spec = chain.specs[name]
        key = (x.stride, spec.in_channels, spec.out_channels, spec.kernel_size, spec.stride, spec.transposed)
        groups.setdefault(key, []).append(name)
    return groups

