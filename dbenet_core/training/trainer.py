"""Descriptor training: transfer, freezing, hardest-contrastive loss, distillation, checkpoints, resume, DDP.

One step reads ``batch`` pairs per process, runs the network on the 2 x batch clouds, finds the
ground-truth positives among the output voxels (within ``positive_radius_factor`` x voxel) and
back-propagates the hardest-contrastive loss (+ optional distillation):
:mod:`dbenet_core.training.batch_loss`. Under ``torchrun`` every process reads its own shard of
each epoch's permutation (like ``DistributedSampler``) and ``DistributedDataParallel`` averages the
gradients (gloo on CPU, nccl on CUDA): :mod:`dbenet_core.training.distributed`. The options are a
:class:`~dbenet_core.training.train_config.TrainConfig`.

Reproducibility: sample ``i`` of epoch ``e`` and the loss sampling of step ``s`` are pure functions of
the seed, so ``resume`` continues from a checkpoint with the same pairs, crops, rotations and loss
samples as the uninterrupted run. ExponentialLR steps once per epoch (FCGF / DBENet released configs).

Files under ``out``: ``checkpoint.safetensors`` + ``.json`` (own model format) and
``training_state.pt`` (optimizer, scheduler, step; loads with ``weights_only=True``) every
``checkpoint_every`` steps (:mod:`dbenet_core.training.run_state`); ``model.safetensors`` + ``.json``
at the end; ``metrics.csv``, ``validation.csv``, ``metrics.json`` and ``curves.png``.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from dbenet_core.checkpoints import import_checkpoint, load_model, save_checkpoint
from dbenet_core.datasets.training_pairs import AugmentConfig, PairDataset, kitti_dataset, threedmatch_dataset
from dbenet_core.model import build_model
from dbenet_core.training.batch_loss import batch_loss
from dbenet_core.training.distributed import ProcessInfo, batch_indices, out_of_time, start_process_group, steps_per_epoch
from dbenet_core.training.metrics_log import MetricsLog
from dbenet_core.training.run_state import STATE_FILE, load_state, save_state
from dbenet_core.training.train_config import TrainConfig, TrainingError, model_config_for
from dbenet_core.training.validation import evaluate_pairs

FINAL_FILE = "model.safetensors"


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
    process = start_process_group(config.device)
    torch.manual_seed(config.seed)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    report = None
    if config.resume and (out / STATE_FILE).is_file():
        model, state = load_state(config)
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
        if out_of_time(config, run_began, process):
            break
        began = time.perf_counter()
        epoch, indices = batch_indices(step, len(train_set), config.batch, process, config.seed)
        pairs = [train_set.sample(index, epoch) for index in indices]
        terms = batch_loss(network, teacher, pairs, config, step)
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
            save_state(config, model, optimizer, scheduler, done)
            log.write(_summary(config, process, done, report, log))
    progress.close()
    model_path = out / FINAL_FILE
    if process.is_main:
        if val_set is not None and (not log.validations or log.validations[-1]["step"] != done):
            validation = _validate(model, val_set, config, log, done)
        if done % config.checkpoint_every != 0 and done != config.steps:
            save_state(config, model, optimizer, scheduler, done)
        save_checkpoint(model, model_path, provenance={"training": config.to_dict(), "step": done})
        log.write(_summary(config, process, done, report, log))
    return TrainResult(done, loss_value, validation, model_path, model, report)


def _validate(model: torch.nn.Module, val_set: PairDataset, config: TrainConfig, log: MetricsLog, step: int) -> dict:
    validation = evaluate_pairs(model, val_set, config.val_pairs, config.val_inlier_factor * model.config.voxel_size,
                                config.device, config.preset if config.fused_loss else None)
    log.add_validation({"step": step, **validation})
    return validation


def _summary(config: TrainConfig, process: ProcessInfo, step: int, report: dict | None, log: MetricsLog) -> dict:
    return {"config": config.to_dict(), "step": step, "world_size": process.world_size,
            "torch_threads": torch.get_num_threads(), "import_report": report,
            "step_seconds_total": sum(row["seconds"] for row in log.steps)}
