"""Descriptor training: transfer, freezing, hardest-contrastive loss, distillation, checkpoints, resume, DDP.

One step reads ``batch`` pairs per process, runs the network on the 2 x batch clouds, finds the
ground-truth positives among the output voxels (within ``positive_radius_factor`` x voxel) and
back-propagates the hardest-contrastive loss (+ optional distillation). Under ``torchrun`` every
process reads its own shard of each epoch's permutation (like ``DistributedSampler``) and
``DistributedDataParallel`` averages the gradients (gloo on CPU, nccl on CUDA).

Reproducibility: sample ``i`` of epoch ``e`` and the loss sampling of step ``s`` are pure functions of
the seed, so ``resume`` continues from a checkpoint with the same pairs, crops, rotations and loss
samples as the uninterrupted run. ExponentialLR steps once per epoch (FCGF / DBENet released configs).

Files under ``out``: ``checkpoint.safetensors`` + ``.json`` (own model format) and
``training_state.pt`` (optimizer, scheduler, step; loads with ``weights_only=True``) every
``checkpoint_every`` steps; ``model.safetensors`` + ``.json`` at the end; ``metrics.csv``,
``validation.csv``, ``metrics.json`` and ``curves.png``.
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tqdm import tqdm

from dbenet_core.checkpoints import import_checkpoint, load_model, save_checkpoint
from dbenet_core.datasets.training_pairs import (
    AugmentConfig,
    PairDataset,
    TrainingPair,
    kitti_dataset,
    positive_pairs,
    threedmatch_dataset,
)
from dbenet_core.errors import InputError
from dbenet_core.matching import match_features
from dbenet_core.metrics import feature_match_recall, inlier_ratio
from dbenet_core.model import FREEZE_STRATEGIES, ModelConfig, build_model, prepare_batch
from dbenet_core.training.fused_descriptors import fpfh_settings, training_descriptors
from dbenet_core.training.loss import ContrastiveLossConfig, LossTerms, distillation_loss, hardest_contrastive_loss
from dbenet_core.training.metrics_log import MetricsLog

DatasetKind = Literal["threedmatch", "kitti", "bag"]
PresetName = Literal["indoor", "outdoor"]
InitKind = Literal["imfnet", "fcgf", "own"]
SEED_STRIDE = 1_000_003
"""Seed of step ``s`` of run seed ``r``: ``r * SEED_STRIDE + s``, distinct for every run and step below a million."""
STATE_FILE = "training_state.pt"
CHECKPOINT_FILE = "checkpoint.safetensors"
FINAL_FILE = "model.safetensors"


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
    network's alone (measured worse on the real-data yardstick so far: docs/MODELS.md).
    ``sfcn_width`` / ``kpfcn_width`` scale the channels of a new (or imported) network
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
        return {key: (str(value) if isinstance(value, Path) else value)
                for key, value in dataclasses.asdict(self).items()}


@dataclass
class TrainResult:
    """Outcome of :func:`train`: final step, last loss, last validation (or None), the written model
    path (by the main process) and this process's trained network."""

    step: int
    loss: float
    validation: dict | None
    model_path: Path
    model: torch.nn.Module
    import_report: dict | None = None


@dataclass
class ProcessInfo:
    """This process's rank and the number of training processes (1 without ``torchrun``)."""

    rank: int = 0
    world_size: int = 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _start_process_group(device: str) -> ProcessInfo:
    """Join the ``torchrun`` process group when WORLD_SIZE > 1 (gloo on CPU, nccl on CUDA)."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return ProcessInfo()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo")
    return ProcessInfo(dist.get_rank(), dist.get_world_size())


def model_config_for(config: TrainConfig) -> ModelConfig:
    """The network configuration of a run: its preset's (indoor 0.025 m or outdoor 0.3 m voxels),
    variant and widths."""
    base = ModelConfig.indoor(variant=config.variant) if config.preset == "indoor" else ModelConfig.outdoor(variant=config.variant)
    return dataclasses.replace(base, sfcn_width=config.sfcn_width, kpfcn_width=config.kpfcn_width)


def build_datasets(config: TrainConfig, voxel_size: float) -> tuple[PairDataset, PairDataset | None]:
    """Training and (optional) validation pairs; validation uses the same augmentation with epoch 0.
    ``bag`` pairs are built by ``dbenet adapt`` and handed to :func:`train` directly."""
    if config.dataset == "bag":
        raise TrainingError("dataset 'bag' has no root layout: its pairs come from dbenet adapt (train(datasets=...))")
    augment_for = AugmentConfig.indoor if config.preset == "indoor" else AugmentConfig.outdoor
    augment = augment_for(voxel_size=voxel_size, crop_voxels=config.crop_voxels)

    def open_root(root: Path, seed: int) -> PairDataset:
        if config.dataset == "threedmatch":
            return threedmatch_dataset(root, augment, seed=seed)
        return kitti_dataset(root, augment, seed=seed, min_distance=config.kitti_min_distance)

    validation = open_root(config.val_root, config.seed + 1) if config.val_root is not None else None
    return open_root(config.root, config.seed), validation


def build_training_model(config: TrainConfig) -> tuple[torch.nn.Module, dict | None]:
    """The network to train: random init, or ``init`` transferred (imfnet / fcgf import, or own), then frozen."""
    model_config = model_config_for(config)
    report = None
    if config.init is None:
        model = build_model(model_config)
    else:
        kind = config.init_kind or ("own" if Path(config.init).suffix == ".safetensors" else None)
        if kind is None:
            raise TrainingError(f"cannot tell the format of {config.init}: pass --init-kind imfnet|fcgf|own")
        if kind == "own":
            model = load_model(str(config.init))
            if model.config.variant != config.variant or model.config.voxel_size != model_config.voxel_size:
                raise TrainingError(f"{config.init} holds a {model.config.variant} model at voxel "
                                    f"{model.config.voxel_size} m; this run trains {config.variant} at "
                                    f"{model_config.voxel_size} m (transfer across variants goes through "
                                    f"an imfnet / fcgf checkpoint)")
        else:
            model, import_report = import_checkpoint(str(config.init), kind, model=build_model(model_config))
            report = {name: len(getattr(import_report, name)) for name in ("loaded", "missing", "unexpected", "mismatched")}
    if config.fpfh_weight is not None:
        model.config = dataclasses.replace(model.config, fpfh_weight=config.fpfh_weight)
    model.set_freeze(config.freeze)
    return model.to(config.device), report


def _optimizer(config: TrainConfig, parameters: list[torch.nn.Parameter]) -> torch.optim.Optimizer:
    if not parameters:
        raise TrainingError(f"freeze strategy {config.freeze!r} leaves no trainable parameter in a {config.variant} model")
    if config.optimizer == "sgd":
        return torch.optim.SGD(parameters, lr=config.lr, momentum=config.momentum, weight_decay=config.weight_decay)
    return torch.optim.Adam(parameters, lr=config.lr, weight_decay=config.weight_decay)


def steps_per_epoch(dataset_size: int, batch: int, world_size: int) -> int:
    """Full batches per epoch across all processes (the remainder of an epoch is dropped)."""
    per_epoch = dataset_size // (batch * world_size)
    if per_epoch == 0:
        raise TrainingError(f"the data set has {dataset_size} pairs, fewer than one batch of {batch} x "
                            f"{world_size} process(es)")
    return per_epoch


def batch_indices(step: int, dataset_size: int, batch: int, process: ProcessInfo, seed: int) -> tuple[int, list[int]]:
    """(epoch, pair indices) of ``step`` for this process: a seeded per-epoch permutation, sharded by rank."""
    epoch, position = divmod(step, steps_per_epoch(dataset_size, batch, process.world_size))
    order = torch.randperm(dataset_size, generator=torch.Generator().manual_seed(seed + epoch)).tolist()
    shard = order[process.rank::process.world_size]
    return epoch, shard[position * batch:(position + 1) * batch]


def _split_clouds(output, cloud: int) -> tuple[torch.Tensor, torch.Tensor]:
    rows = output.batch == cloud
    return output.features[rows], output.points[rows]


def _to_tensor(T: np.ndarray, like: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(T, dtype=like.dtype, device=like.device)


def contrastive_terms(output, pairs: list[TrainingPair], radius: float, loss_config: ContrastiveLossConfig,
                      generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean (positive, negative) loss terms over the pairs of one batch (clouds 2b, 2b + 1 of ``output``).

    ``radius`` (metres) selects the ground-truth positives and excludes false negatives. A pair whose
    output voxels have no positive contributes nothing; a batch without any gives zero losses that still
    reach every parameter (so DDP processes stay in step).
    """
    positives, negatives = [], []
    for index, pair in enumerate(pairs):
        features0, points0 = _split_clouds(output, 2 * index)
        features1, points1 = _split_clouds(output, 2 * index + 1)
        pair_indices = positive_pairs(points0.detach().cpu().numpy(), points1.detach().cpu().numpy(), pair.T_1_0, radius)
        if len(pair_indices) == 0:
            continue
        T = _to_tensor(pair.T_1_0, points0)
        moved0 = points0 @ T[:3, :3].T + T[:3, 3]
        positive, negative = hardest_contrastive_loss(features0, features1, moved0, points1,
                                                      torch.from_numpy(pair_indices), radius, loss_config, generator)
        positives.append(positive)
        negatives.append(negative)
    if not positives:
        zero = output.features.sum() * 0.0
        return zero, zero
    return torch.stack(positives).mean(), torch.stack(negatives).mean()


def _batch_loss(model, teacher, pairs: list[TrainingPair], config: TrainConfig, step: int) -> LossTerms:
    voxel_size = _unwrap(model).config.voxel_size
    clouds = [cloud for pair in pairs for cloud in (pair.points0, pair.points1)]
    model_config = _unwrap(model).config
    batch = prepare_batch(clouds, model_config).to(config.device)
    output = model(batch)
    descriptors = output
    if config.fused_loss:
        viewpoints = [viewpoint for pair in pairs for viewpoint in (pair.viewpoint0, pair.viewpoint1)]
        descriptors = training_descriptors(output, batch, viewpoints, model_config,
                                           fpfh_settings(config.preset, model_config))
    generator = torch.Generator().manual_seed(config.seed * SEED_STRIDE + step)
    positive, negative = contrastive_terms(descriptors, pairs, config.positive_radius_factor * voxel_size,
                                           config.loss, generator)
    distillation = positive.new_zeros(())
    if teacher is not None:
        with torch.no_grad():
            teacher_fused = teacher(batch).fused
        distillation = distillation_loss(output.fused, teacher_fused)
    total = (config.loss.positive_weight * positive + config.loss.negative_weight * negative
             + config.kd_weight * distillation)
    return LossTerms(total, positive, negative, distillation)


def _unwrap(model) -> torch.nn.Module:
    return model.module if hasattr(model, "module") else model


@torch.no_grad()
def evaluate_pairs(model: torch.nn.Module, dataset: PairDataset, count: int, inlier_distance: float,
                   device: str = "cpu", fused_preset: PresetName | None = None) -> dict:
    """Feature-match recall over the first ``count`` pairs (epoch-0 augmentation) of ``dataset``.

    Mutual nearest neighbours in feature space (the network's descriptors, or with ``fused_preset``
    the descriptor fused with FPFH at the model's weight and that preset's radii); a match is an
    inlier when the ground truth puts its two points within ``inlier_distance`` metres; a pair counts
    for FMR when > 5 % of its matches are inliers.
    """
    was_training = model.training
    model.eval()
    ratios = []
    for index in range(min(count, len(dataset))):
        pair = dataset.sample(index, 0)
        batch = prepare_batch([pair.points0, pair.points1], model.config)
        output = model(batch.to(device))
        if fused_preset is not None:
            output = training_descriptors(output, batch, [pair.viewpoint0, pair.viewpoint1], model.config,
                                          fpfh_settings(fused_preset, model.config))
        features0, points0 = (tensor.cpu().numpy() for tensor in _split_clouds(output, 0))
        features1, points1 = (tensor.cpu().numpy() for tensor in _split_clouds(output, 1))
        source, target = match_features(features0, features1, mutual=True)
        ratios.append(inlier_ratio(points0[source], points1[target], pair.T_1_0, inlier_distance))
    model.train(was_training)
    return {"fmr": feature_match_recall(ratios), "inlier_ratio": float(np.mean(ratios)), "pairs": len(ratios)}


def _save_state(config: TrainConfig, model, optimizer, scheduler, step: int) -> None:
    """Checkpoint (own format) + optimizer / scheduler / step state; written atomically."""
    out = Path(config.out)
    save_checkpoint(_unwrap(model), out / CHECKPOINT_FILE,
                    provenance={"training": config.to_dict(), "step": step})
    state = {"step": step, "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
             "torch_rng": torch.get_rng_state(), "variant": config.variant, "preset": config.preset}
    temporary = out / (STATE_FILE + ".tmp")
    torch.save(state, temporary)
    temporary.replace(out / STATE_FILE)


def _load_state(config: TrainConfig) -> tuple[torch.nn.Module, dict]:
    """Model and training state of a resumed run; raises :class:`TrainingError` when there is none."""
    out = Path(config.out)
    if not (out / STATE_FILE).is_file() or not (out / CHECKPOINT_FILE).is_file():
        raise TrainingError(f"--resume: no {STATE_FILE} + {CHECKPOINT_FILE} under {out}")
    state = torch.load(out / STATE_FILE, weights_only=True)
    if (state["variant"], state["preset"]) != (config.variant, config.preset):
        raise TrainingError(f"--resume: {out} holds a {state['preset']} {state['variant']} run, not "
                            f"{config.preset} {config.variant}")
    model = load_model(str(out / CHECKPOINT_FILE))
    model.set_freeze(config.freeze)
    return model.to(config.device), state


def _teacher(config: TrainConfig) -> torch.nn.Module | None:
    if config.kd_teacher is None:
        return None
    teacher = load_model(str(config.kd_teacher)).to(config.device)
    teacher.requires_grad_(False)
    return teacher.eval()


def train(config: TrainConfig, datasets: tuple[PairDataset, PairDataset | None] | None = None) -> TrainResult:
    """Run (or resume) one training; returns the final step, loss, validation and model path.

    ``datasets`` (training, optional validation) replaces the pairs read from ``config.root``."""
    config.validate()
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    process = _start_process_group(config.device)
    torch.manual_seed(config.seed)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    report = None
    if config.resume and (out / STATE_FILE).is_file():
        model, state = _load_state(config)
    elif config.resume:
        raise TrainingError(f"--resume: no {STATE_FILE} under {out}")
    else:
        (model, report), state = build_training_model(config), None
    if config.fused_loss and model.config.fpfh_weight == 0.0:
        raise TrainingError("--fused-loss needs a model with an FPFH weight above 0 (--fpfh-weight)")
    train_set, val_set = datasets if datasets is not None else build_datasets(config, model.config.voxel_size)
    per_epoch = steps_per_epoch(len(train_set), config.batch, process.world_size)
    optimizer = _optimizer(config, [p for p in model.parameters() if p.requires_grad])
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=config.gamma)
    start = 0
    if state is not None:
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["torch_rng"])
        start = int(state["step"])
    teacher = _teacher(config)
    log = MetricsLog(out, resume_step=start)
    network = model
    if process.world_size > 1:
        network = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
    network.train()
    val_every = config.val_every or config.checkpoint_every
    validation, loss_value = None, float("nan")
    progress = tqdm(total=config.steps, initial=start, desc="train", disable=not (config.progress and process.is_main))
    run_began = time.perf_counter()
    done = start
    for step in range(start, config.steps):
        if _out_of_time(config, run_began, process):
            break
        began = time.perf_counter()
        epoch, indices = batch_indices(step, len(train_set), config.batch, process, config.seed)
        pairs = [train_set.sample(index, epoch) for index in indices]
        terms = _batch_loss(network, teacher, pairs, config, step)
        optimizer.zero_grad(set_to_none=True)
        terms.total.backward()
        optimizer.step()
        lr = optimizer.param_groups[0]["lr"]
        if (step + 1) % per_epoch == 0:
            scheduler.step()
        loss_value = float(terms.total.detach())
        log.add_step({"step": step + 1, "epoch": epoch, "loss": loss_value, "positive": float(terms.positive.detach()),
                      "negative": float(terms.negative.detach()), "distillation": float(terms.distillation.detach()), "lr": lr,
                      "seconds": time.perf_counter() - began})
        progress.update(1)
        progress.set_postfix(loss=f"{loss_value:.3f}")
        done = step + 1
        if process.is_main and val_set is not None and (done % val_every == 0 or done == config.steps):
            validation = _validate(model, val_set, config, log, done)
        if process.is_main and (done % config.checkpoint_every == 0 or done == config.steps):
            _save_state(config, model, optimizer, scheduler, done)
            log.write(_summary(config, process, done, report, log))
    progress.close()
    model_path = out / FINAL_FILE
    if process.is_main:
        if val_set is not None and (not log.validations or log.validations[-1]["step"] != done):
            validation = _validate(model, val_set, config, log, done)
        if done % config.checkpoint_every != 0 and done != config.steps:
            _save_state(config, model, optimizer, scheduler, done)
        save_checkpoint(model, model_path, provenance={"training": config.to_dict(), "step": done})
        log.write(_summary(config, process, done, report, log))
    return TrainResult(done, loss_value, validation, model_path, model, report)


def _validate(model: torch.nn.Module, val_set: PairDataset, config: TrainConfig, log: MetricsLog, step: int) -> dict:
    validation = evaluate_pairs(model, val_set, config.val_pairs, config.val_inlier_factor * model.config.voxel_size,
                                config.device, config.preset if config.fused_loss else None)
    log.add_validation({"step": step, **validation})
    return validation


def _out_of_time(config: TrainConfig, run_began: float, process: ProcessInfo) -> bool:
    """Whether ``time_limit_s`` has passed; under DDP every process gets the same answer."""
    if config.time_limit_s is None:
        return False
    over = torch.tensor([float(time.perf_counter() - run_began > config.time_limit_s)], device=config.device)
    if process.world_size > 1:
        import torch.distributed as dist

        dist.all_reduce(over, op=dist.ReduceOp.MAX)
    return bool(over.item())


def _summary(config: TrainConfig, process: ProcessInfo, step: int, report: dict | None, log: MetricsLog) -> dict:
    return {"config": config.to_dict(), "step": step, "world_size": process.world_size,
            "torch_threads": torch.get_num_threads(), "import_report": report,
            "step_seconds_total": sum(row["seconds"] for row in log.steps)}
