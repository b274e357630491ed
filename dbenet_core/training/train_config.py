"""The options of one training run (:class:`TrainConfig`), their checks and the network they describe."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from dbenet_core.errors import InputError
from dbenet_core.model import FREEZE_STRATEGIES, ModelConfig
from dbenet_core.training.loss import ContrastiveLossConfig

DatasetKind = Literal["threedmatch", "kitti", "bag"]
PresetName = Literal["indoor", "outdoor"]
InitKind = Literal["imfnet", "fcgf", "own"]


class TrainingError(InputError):
    """The training configuration is inconsistent or a resume is impossible."""


@dataclass
class TrainConfig:
    """Everything one training run needs; distances are multiples of the model's voxel size (metres).

    ``batch`` is per process. ``init`` is an IMFNet / FCGF checkpoint (``init_kind`` imfnet / fcgf,
    through ``import_checkpoint``) or one of ours (``own``, ``.safetensors``). ``kd_teacher`` is a
    checkpoint of ours whose fused features teach the student's. ``val_inlier_factor`` x voxel is the
    inlier distance of the validation FMR (4 x 0.025 m = the 3DMatch 10 cm). ``fpfh_weight`` sets the
    trained model's FPFH weight (None keeps the initial model's, 0 for a new or imported network).
    ``fused_loss`` trains and validates on the fused descriptor at that weight instead of the
    network's alone. ``sfcn_width`` / ``kpfcn_width`` scale the channels of a new (or imported) network
    (:class:`ModelConfig`); a checkpoint of ours keeps its own.
    """

    dataset: DatasetKind
    root: Path
    out: Path
    steps: int
    preset: PresetName = "indoor"
    variant: Literal["dbenet", "fcgf"] = "dbenet"
    sfcn_width: float = 1.0
    kpfcn_width: float = 1.0
    batch: int = 2
    optimizer: Literal["sgd", "adam"] = "sgd"
    lr: float = 0.1
    momentum: float = 0.8
    weight_decay: float = 1e-4
    gamma: float = 0.99
    init: Path | None = None
    init_kind: InitKind | None = None
    freeze: str = "none"
    from_scratch: bool = False
    kd_teacher: Path | None = None
    kd_weight: float = 1.0
    checkpoint_every: int = 100
    resume: bool = False
    val_root: Path | None = None
    val_every: int | None = None
    val_pairs: int = 8
    val_inlier_factor: float = 4.0
    crop_voxels: int | None = 3000
    positive_radius_factor: float = 1.5
    kitti_min_distance: float = 10.0
    loss: ContrastiveLossConfig = field(default_factory=ContrastiveLossConfig)
    threads: int | None = None
    seed: int = 0
    device: str = "cpu"
    progress: bool = True
    time_limit_s: float | None = None
    fpfh_weight: float | None = None
    fused_loss: bool = False

    def validate(self) -> None:
        """Raise :class:`TrainingError` naming the first inconsistent option."""
        if self.dataset not in ("threedmatch", "kitti", "bag"):
            raise TrainingError(f"unknown dataset {self.dataset!r}; expected 'threedmatch', 'kitti' or 'bag'")
        if self.preset not in ("indoor", "outdoor"):
            raise TrainingError(f"unknown config {self.preset!r}; expected 'indoor' or 'outdoor'")
        if self.steps < 1 or self.batch < 1 or self.checkpoint_every < 1:
            raise TrainingError("steps, batch and checkpoint_every must be positive")
        if self.freeze not in FREEZE_STRATEGIES:
            raise TrainingError(f"unknown freeze strategy {self.freeze!r}; expected one of {sorted(FREEZE_STRATEGIES)}")
        if self.from_scratch and (self.init is not None or self.freeze != "none"):
            raise TrainingError("--from-scratch trains every weight from random init: it excludes --init and --freeze")
        if self.init is None and self.freeze != "none":
            raise TrainingError("--freeze needs --init: freezing randomly initialised weights trains nothing useful")
        if self.optimizer not in ("sgd", "adam"):
            raise TrainingError(f"unknown optimizer {self.optimizer!r}; expected 'sgd' or 'adam'")
        if self.fpfh_weight is not None and not 0.0 <= self.fpfh_weight < 1.0:
            raise TrainingError(f"--fpfh-weight must be in [0, 1), got {self.fpfh_weight}")
        if self.kd_teacher is not None and self.variant != "dbenet":
            raise TrainingError("distillation compares fused features: it needs --variant dbenet")

    def to_dict(self) -> dict:
        """The options as JSON-ready values (paths as strings), for provenance and ``metrics.json``."""
        return {key: (str(value) if isinstance(value, Path) else value)
                for key, value in dataclasses.asdict(self).items()}


def model_config_for(config: TrainConfig) -> ModelConfig:
    """The network configuration of a run: its preset's (indoor 0.025 m or outdoor 0.3 m voxels),
    variant and widths."""
    base = ModelConfig.indoor(variant=config.variant) if config.preset == "indoor" else ModelConfig.outdoor(variant=config.variant)
    return dataclasses.replace(base, sfcn_width=config.sfcn_width, kpfcn_width=config.kpfcn_width)
