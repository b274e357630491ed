"""Typed configuration of the DBENet / FCGF networks (architecture and input conditioning)."""

from __future__ import annotations

import dataclasses
import numbers
from dataclasses import dataclass, field
from typing import Any, Literal

from dbenet_core.errors import InputError

Variant = Literal["dbenet", "fcgf"]
VARIANTS = ("dbenet", "fcgf")

# 80th percentile of KPConv neighbourhood sizes per layer (calibrate_neighbor_limits), measured on
# 3DMatch redkitchen fragments 0 / 5 and the GeoTransformer demo pair (dl 0.025 m), and on KITTI
# sequence 00 scans 0 / 1 (dl 0.3 m).
INDOOR_NEIGHBOR_LIMITS = [36, 36, 36, 37]
OUTDOOR_NEIGHBOR_LIMITS = [24, 26, 27, 28]


class ModelConfigError(InputError):
    """A model configuration that cannot describe a network (bad variant, sizes or limits)."""


# Upper bounds of every size a configuration (a checkpoint's JSON) may ask for: far above any real
# model (the shipped ones: widths 1, channels <= 256, neighbour limits <= 37, conv1 kernel 5, FPFH
# radii 20 voxels with 100 neighbours), so that a corrupt or hostile file is refused before a network
# of gigabytes is allocated.
MAX_WIDTH = 8.0
MAX_CHANNELS = 4096
MAX_IN_CHANNELS = 64
MAX_FEEDFORWARD_MULT = 16
MAX_KERNEL_SIZE = 11
MAX_NEIGHBOR_LIMIT = 1000
MAX_RADIUS_FACTOR = 100.0
MAX_KP_RADIUS = 20.0  # KPConv radius and kernel extent, in multiples of the layer's dl (shipped: 2.5, 2.0)
MAX_FPFH_RADII = 8
MAX_VOXEL_M = 100.0


def bounded(name: str, value: Any, low: float, high: float, integer: bool = False, low_open: bool = False) -> Any:
    """``value`` as an int (``integer``) or a float when it is a finite number in [low, high] (``(low,
    high]`` with ``low_open``); else :class:`ModelConfigError` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ModelConfigError(f"{name} must be a number, got {value!r}")
    inside = (low < value if low_open else low <= value) and value <= high  # False for NaN
    if not inside or (integer and value != int(value)):
        kind = "an integer" if integer else "a number"
        raise ModelConfigError(f"{name} must be {kind} in {'(' if low_open else '['}{low:g}, {high:g}], got {value!r}")
    return int(value) if integer else float(value)


def check_fpfh_head(radius_factors: list[float], max_nn: list[int], hidden: int, channels: int
                    ) -> tuple[list[float], list[int]]:
    """The FPFH head's radii (voxels) and neighbour caps as floats / ints, or :class:`ModelConfigError`
    when they differ in length, a radius is not positive, a cap or a size is below 1 (or any is
    above its bound)."""
    if not isinstance(radius_factors, (list, tuple)) or not isinstance(max_nn, (list, tuple)) or len(radius_factors) != len(max_nn):
        raise ModelConfigError(f"fpfh_head_radius_factors {radius_factors} and fpfh_head_max_nn {max_nn} differ in length")
    if len(radius_factors) > MAX_FPFH_RADII:
        raise ModelConfigError(f"the fpfh head takes at most {MAX_FPFH_RADII} radii, got {len(radius_factors)}")
    radii = [bounded("fpfh_head_radius_factors", factor, 0, MAX_RADIUS_FACTOR, low_open=True) for factor in radius_factors]
    caps = [bounded("fpfh_head_max_nn", limit, 1, MAX_NEIGHBOR_LIMIT, integer=True) for limit in max_nn]
    bounded("fpfh_head_hidden", hidden, 1, MAX_CHANNELS, integer=True)
    bounded("fpfh_head_channels", channels, 1, MAX_CHANNELS, integer=True)
    return radii, caps


def scaled_width(channels: int, width: float) -> int:
    """``channels`` scaled by a layer-width factor (``ModelConfig.sfcn_width`` / ``kpfcn_width``),
    rounded, at least 1; 1.0 keeps the published layout."""
    return max(1, round(channels * width))


@dataclass
class ModelConfig:
    """Architecture of DBENet (``variant="dbenet"``) or its SFCN-only FCGF variant (``"fcgf"``).

    ``voxel_size`` and ``kp_first_subsampling_dl`` are metres. KPConv layer l works at
    dl_l = kp_first_subsampling_dl * 2**l with convolution radius kp_conv_radius * dl_l and kernel
    point extent kp_extent * dl_l; ``neighbor_limits`` holds one neighbour limit per KPConv layer.
    BatchNorm momenta follow torch's convention (as MinkowskiEngine passes them through).

    ``sfcn_width`` and ``kpfcn_width`` scale the channels of every SFCN and KPFCN layer (1.0, the
    default: FCGF's ResUNetBN2C and the paper's KPFCN, the layout FCGF / IMFNet checkpoints have;
    0.5: half as wide, about a quarter of the multiply-adds).

    ``fpfh_weight`` (w in [0, 1)) is the share of the hand-crafted branch in the descriptor the
    registration uses: ``[w * FPFH / |FPFH|, sqrt(1 - w^2) * network]`` (unit length, 65-d), with
    FPFH computed at the network's keypoints (:func:`dbenet_core.descriptors.dbenet_features`). 0 is
    the network alone: FCGF / IMFNet checkpoints import with 0. The weight belongs to the model
    because it is chosen by measuring this network against FPFH (docs/MODELS.md).

    ``fpfh_head_radius_factors`` (x ``voxel_size``, with ``fpfh_head_max_nn`` neighbours each), when
    not empty, give the model a learned FPFH head (:mod:`dbenet_core.model.fpfh_head`, an MLP of
    ``fpfh_head_hidden`` units to ``fpfh_head_channels``): the hand-crafted columns are then the
    head's output on FPFH at those radii. Empty (the default, FCGF / IMFNet imports, older JSONs):
    the preset's single-radius FPFH.
    """

    variant: Variant = "dbenet"
    voxel_size: float = 0.025
    conv1_kernel_size: int = 5
    in_channels: int = 1
    out_channels: int = 32
    bn_momentum: float = 0.05
    kp_first_subsampling_dl: float = 0.025
    kp_bn_momentum: float = 0.02
    neighbor_limits: list[int] = field(default_factory=lambda: list(INDOOR_NEIGHBOR_LIMITS))
    kp_conv_radius: float = 2.5
    kp_extent: float = 2.0
    kp_out_channels: int = 128
    attention_head_channels: int = 128
    feedforward_mult: int = 4
    sfcn_width: float = 1.0
    kpfcn_width: float = 1.0
    fpfh_weight: float = 0.0
    fpfh_head_radius_factors: list[float] = field(default_factory=list)
    fpfh_head_max_nn: list[int] = field(default_factory=list)
    fpfh_head_hidden: int = 256
    fpfh_head_channels: int = 32

    def __post_init__(self) -> None:
        self.fpfh_head_radius_factors, self.fpfh_head_max_nn = check_fpfh_head(
            self.fpfh_head_radius_factors, self.fpfh_head_max_nn, self.fpfh_head_hidden, self.fpfh_head_channels)
        if not isinstance(self.fpfh_weight, numbers.Real) or not 0.0 <= self.fpfh_weight < 1.0:
            raise ModelConfigError(f"fpfh_weight must be in [0, 1), got {self.fpfh_weight!r}")
        if self.variant not in VARIANTS:
            raise ModelConfigError(f"unknown model variant {self.variant!r}; expected one of {VARIANTS}")
        for name, high in (("voxel_size", MAX_VOXEL_M), ("kp_first_subsampling_dl", MAX_VOXEL_M),
                           ("kp_conv_radius", MAX_KP_RADIUS), ("kp_extent", MAX_KP_RADIUS),
                           ("sfcn_width", MAX_WIDTH), ("kpfcn_width", MAX_WIDTH)):
            bounded(name, getattr(self, name), 0, high, low_open=True)
        for name in ("bn_momentum", "kp_bn_momentum"):
            bounded(name, getattr(self, name), 0, 1)
        for name, high in (("in_channels", MAX_IN_CHANNELS), ("out_channels", MAX_CHANNELS),
                           ("kp_out_channels", MAX_CHANNELS), ("attention_head_channels", MAX_CHANNELS),
                           ("feedforward_mult", MAX_FEEDFORWARD_MULT)):
            bounded(name, getattr(self, name), 1, high, integer=True)
        kernel = bounded("conv1_kernel_size", self.conv1_kernel_size, 1, MAX_KERNEL_SIZE, integer=True)
        if kernel % 2 == 0:
            raise ModelConfigError(f"conv1_kernel_size must be odd and positive, got {self.conv1_kernel_size}")
        if not isinstance(self.neighbor_limits, (list, tuple)) or len(self.neighbor_limits) != 4:
            raise ModelConfigError(f"neighbor_limits must be 4 positive counts, got {self.neighbor_limits}")
        self.neighbor_limits = [bounded("neighbor_limits", n, 1, MAX_NEIGHBOR_LIMIT, integer=True)
                                for n in self.neighbor_limits]

    @property
    def has_fpfh_head(self) -> bool:
        return bool(self.fpfh_head_radius_factors)

    @classmethod
    def indoor(cls, variant: Variant = "dbenet") -> "ModelConfig":
        """3DMatch-like depth fragments: voxel 0.025 m, KPConv dl 0.025 m."""
        return cls(variant=variant, voxel_size=0.025, kp_first_subsampling_dl=0.025,
                   neighbor_limits=list(INDOOR_NEIGHBOR_LIMITS))

    @classmethod
    def outdoor(cls, variant: Variant = "dbenet") -> "ModelConfig":
        """KITTI-like LiDAR scans: voxel 0.3 m, KPConv dl 0.3 m (the indoor ratio dl / voxel = 1)."""
        return cls(variant=variant, voxel_size=0.3, kp_first_subsampling_dl=0.3,
                   neighbor_limits=list(OUTDOOR_NEIGHBOR_LIMITS))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ModelConfig":
        """Build from a dict such as :meth:`to_dict`'s; unknown keys raise :class:`ModelConfigError`."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ModelConfigError(f"unknown model configuration keys {sorted(unknown)}")
        return cls(**data)
