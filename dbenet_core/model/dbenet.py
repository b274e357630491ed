"""DBENet (SFCN + KPFCN fused by cross-attention) and its FCGF-only variant; batches and freezing."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from dbenet_core.errors import InputError
from dbenet_core.kpconv.errors import KPConvError
from dbenet_core.kpconv.pyramid import build_pyramid
from dbenet_core.kpconv.subsampling import check_points
from dbenet_core.model.config import ModelConfig, ModelConfigError
from dbenet_core.model.fusion import AttentionFusion
from dbenet_core.model.kpfcn import KPFCN, KPFCNInput
from dbenet_core.model.fpfh_head import FpfhHead
from dbenet_core.model.sfcn import SFCN
from dbenet_core.sparse import SparseTensor, quantize

FREEZE_STRATEGIES = {
    "none": (),
    "encoder": ("encoder",),
    "encoder+attention": ("encoder", "attention"),
    "encoder+attention+decoder": ("encoder", "attention", "decoder"),
    "encoder+decoder": ("encoder", "decoder"),
}


class ModelInputError(InputError):
    """A batch the network cannot take: no clouds, an empty cloud, wrong shape, non-finite points."""


@dataclass
class ModelInput:
    """One batch of clouds, prepared on the CPU by :func:`prepare_batch`.

    ``coords`` [M, 4] int64 voxel sites (batch, x, y, z); ``points`` [M, 3] float32 metres, the
    first input point of each voxel (cloud frame); ``centroids`` [M, 3] float64 metres, the mean of
    each voxel's input points (where registration puts its keypoints); ``batch`` [M] int64 cloud
    index; ``source_indices`` [M] int64 the row of that point in the clouds concatenated;
    ``kpfcn`` the KPConv pyramid (None for the FCGF variant).
    """

    coords: Tensor
    points: Tensor
    batch: Tensor
    source_indices: Tensor
    num_clouds: int
    kpfcn: KPFCNInput | None = None
    centroids: np.ndarray | None = None

    def to(self, device: torch.device | str) -> "ModelInput":
        return ModelInput(
            self.coords.to(device), self.points.to(device), self.batch.to(device), self.source_indices.to(device),
            self.num_clouds, self.kpfcn.to(device) if self.kpfcn is not None else None, self.centroids,
        )


@dataclass
class ModelOutput:
    """``features`` [M, 32] unit L2 norm, row i for ``points[i]`` / ``batch[i]`` of the input;
    ``fused`` [N', 256] the stride-8 fused features (None for FCGF), for distillation."""

    features: Tensor
    points: Tensor
    batch: Tensor
    fused: Tensor | None


def check_cloud(points: np.ndarray, name: str = "cloud") -> np.ndarray:
    """``points`` as a non-empty, finite float64 [N, 3] array (metres), else :class:`ModelInputError`."""
    try:
        array = check_points(points, name)
    except KPConvError as error:
        raise ModelInputError(str(error)) from None
    if len(array) == 0:
        raise ModelInputError(f"{name} is empty (0 points)")
    return array


def prepare_batch(clouds: Sequence[np.ndarray], config: ModelConfig) -> ModelInput:
    """Voxelise clouds (each [N_i, 3] metres) at ``config.voxel_size`` and build the KPConv pyramid.

    Geometry is computed in float64 so that a cloud translated by whole voxels quantises alike.
    """
    if len(clouds) == 0:
        raise ModelInputError("prepare_batch needs at least one cloud")
    arrays = [check_cloud(cloud, f"cloud {i}") for i, cloud in enumerate(clouds)]
    stacked = np.concatenate(arrays)
    batch_ids = np.repeat(np.arange(len(arrays)), [len(a) for a in arrays])
    coords, inverse, first = quantize(stacked, config.voxel_size, batch=batch_ids)
    kpfcn = None
    if config.variant == "dbenet":
        pyramid = build_pyramid(arrays, config.kp_first_subsampling_dl, config.neighbor_limits, config.kp_conv_radius)
        kpfcn = KPFCNInput.from_pyramid(pyramid)
    points = torch.as_tensor(stacked[first.numpy()], dtype=torch.float32)
    return ModelInput(coords=coords, points=points, batch=coords[:, 0].clone(), source_indices=first,
                      num_clouds=len(arrays), kpfcn=kpfcn, centroids=voxel_means(stacked, inverse.numpy(), len(first)))


def voxel_means(points: np.ndarray, inverse: np.ndarray, count: int) -> np.ndarray:
    """Mean ``[count, 3]`` of the ``points`` [N, 3] of each voxel (``inverse`` [N]: point -> voxel row)."""
    sums = np.stack([np.bincount(inverse, weights=points[:, axis], minlength=count) for axis in range(3)], axis=1)
    return sums / np.bincount(inverse, minlength=count)[:, None]


class FCGF(SFCN):
    """SFCN without fusion: FCGF's ResUNetBN2C returning unit-norm descriptors."""

    GROUP_PREFIXES = {"encoder": SFCN.ENCODER_PREFIXES, "decoder": SFCN.DECODER_PREFIXES}

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config.in_channels, config.out_channels, config.conv1_kernel_size, config.bn_momentum,
                         config.sfcn_width)
        self.config = config
        self.frozen_groups: tuple[str, ...] = ()
        self.fpfh_head = (FpfhHead(len(config.fpfh_head_radius_factors), config.fpfh_head_hidden, config.fpfh_head_channels)
                          if config.has_fpfh_head else None)

    def fuse(self, s8: SparseTensor, batch: ModelInput) -> SparseTensor:
        """The stride-8 features passed to the decoder (FCGF: unchanged)."""
        return s8

    def forward(self, batch: ModelInput) -> ModelOutput:
        """Descriptors of every voxel of the batch (see :class:`ModelOutput`)."""
        feats = batch.points.new_ones((len(batch.coords), self.config.in_channels))
        skips = self.encode(SparseTensor(batch.coords, feats))
        fused = self.fuse(skips.s8, batch)
        out = nn.functional.normalize(self.decode(fused, skips), dim=1)
        return ModelOutput(out, batch.points, batch.batch, fused.feats if fused is not skips.s8 else None)

    def group_modules(self, group: str) -> list[nn.Module]:
        """The top-level modules of a parameter group (encoder, decoder, attention, kpfcn)."""
        if group not in self.GROUP_PREFIXES:
            raise ModelConfigError(f"{type(self).__name__} has no parameter group {group!r}; "
                             f"expected one of {sorted(self.GROUP_PREFIXES)}")
        return [getattr(self, name) for name in self.GROUP_PREFIXES[group]]

    def group_parameters(self, group: str) -> Iterator[nn.Parameter]:
        """The parameters of a group's modules."""
        for module in self.group_modules(group):
            yield from module.parameters()

    def encoder_parameters(self) -> Iterator[nn.Parameter]:
        """SFCN encoder parameters (conv1 .. block4)."""
        return self.group_parameters("encoder")

    def decoder_parameters(self) -> Iterator[nn.Parameter]:
        """SFCN decoder parameters (conv4_tr .. final)."""
        return self.group_parameters("decoder")

    def set_freeze(self, strategy: str) -> None:
        """Freeze parameter groups (paper Table 5): their parameters get no gradient and their
        BatchNorms stay in eval mode (statistics fixed) even under ``model.train()``."""
        if strategy not in FREEZE_STRATEGIES:
            raise ModelConfigError(f"unknown freeze strategy {strategy!r}; expected one of {sorted(FREEZE_STRATEGIES)}")
        groups = FREEZE_STRATEGIES[strategy]
        missing = [g for g in groups if g not in self.GROUP_PREFIXES]
        if missing:
            raise ModelConfigError(f"freeze strategy {strategy!r} needs groups {missing} that {type(self).__name__} lacks")
        self.frozen_groups = groups
        for group in self.GROUP_PREFIXES:
            for parameter in self.group_parameters(group):
                parameter.requires_grad_(group not in groups)
        self.train(self.training)

    def train(self, mode: bool = True) -> "FCGF":
        super().train(mode)
        for group in self.frozen_groups:
            for module in self.group_modules(group):
                module.eval()
        return self


class DBENet(FCGF):
    """SFCN encoder -> stride-8 features fused with KPFCN's by cross-attention -> SFCN decoder.

    Fusion, per cloud b of the batch (DESIGN 2.3): the queries are the N'_b stride-8 SFCN sites
    of cloud b (256-d), the context is every point of the last KPFCN layer of cloud b (128-d, at
    8 x dl, SFCN's stride-8 scale). No site-to-point assignment is used: each stride-8 voxel
    attends to all of its own cloud's KPFCN points and to no other cloud's. Both grids are
    anchored at the origin, so with dl = voxel_size (both presets) the last KPFCN layer has one
    point per stride-8 voxel (the barycentre of the cell floor(p / (8 x voxel))), the same cells.
    """

    GROUP_PREFIXES = {**FCGF.GROUP_PREFIXES, "attention": ("attention_fusion",), "kpfcn": ("kpfcn",)}

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config)
        self.kpfcn = KPFCN(
            config.kp_first_subsampling_dl,
            in_channels=config.in_channels,
            out_channels=config.kp_out_channels,
            conv_radius=config.kp_conv_radius,
            kp_extent=config.kp_extent,
            bn_momentum=config.kp_bn_momentum,
            width_scale=config.kpfcn_width,
        )
        self.attention_fusion = AttentionFusion(
            self.bottleneck_channels, config.kp_out_channels, config.attention_head_channels, config.feedforward_mult
        )

    def fuse(self, s8: SparseTensor, batch: ModelInput) -> SparseTensor:
        """Stride-8 features [N', 256] after cross-attention to the same cloud's KPFCN features."""
        if batch.kpfcn is None:
            raise ModelInputError("DBENet needs the KPConv pyramid; prepare the batch with a 'dbenet' config")
        context = self.kpfcn(batch.kpfcn)
        return s8.replace(self.attend(s8, context, batch.kpfcn.lengths[-1]))

    def attend(self, s8: SparseTensor, context: Tensor, context_lengths: Tensor) -> Tensor:
        """Cross-attention per cloud; rows of ``s8`` and of ``context`` are grouped by cloud."""
        fused = torch.empty_like(s8.feats)
        starts = torch.cumsum(context_lengths, 0) - context_lengths
        for cloud, (start, length) in enumerate(zip(starts.tolist(), context_lengths.tolist())):
            rows = torch.nonzero(s8.coords[:, 0] == cloud).squeeze(1)
            fused[rows] = self.attention_fusion(s8.feats[rows], context[start : start + length])
        return fused

    def attention_parameters(self) -> Iterator[nn.Parameter]:
        """Cross-attention parameters (attention_fusion.*)."""
        return self.group_parameters("attention")

    def kpfcn_parameters(self) -> Iterator[nn.Parameter]:
        """KPFCN parameters (kpfcn.*)."""
        return self.group_parameters("kpfcn")


def build_model(config: ModelConfig) -> FCGF:
    """A freshly initialised DBENet (``config.variant == "dbenet"``) or FCGF network."""
    return DBENet(config) if config.variant == "dbenet" else FCGF(config)
