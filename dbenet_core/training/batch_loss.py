"""The loss of one training batch: the network on the batch's clouds, the ground-truth positives
among its output voxels, the hardest-contrastive terms and the optional distillation.

Reproducibility: the loss sampling of step ``s`` is a pure function of the run's seed and ``s``
(:data:`SEED_STRIDE`), so a resumed run draws the same samples as the uninterrupted one.
"""

from __future__ import annotations

import numpy as np
import torch

from dbenet_core.datasets.training_pairs import TrainingPair, positive_pairs
from dbenet_core.model import prepare_batch
from dbenet_core.training.distributed import unwrap
from dbenet_core.training.fused_descriptors import fpfh_settings, training_descriptors
from dbenet_core.training.loss import ContrastiveLossConfig, LossTerms, distillation_loss, hardest_contrastive_loss
from dbenet_core.training.train_config import TrainConfig

SEED_STRIDE = 1_000_003
"""Seed of step ``s`` of run seed ``r``: ``r * SEED_STRIDE + s``, distinct for every run and step below a million."""


def split_clouds(output, cloud: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(features, points) of the output voxels of batch cloud ``cloud`` (points in metres, its frame)."""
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
        features0, points0 = split_clouds(output, 2 * index)
        features1, points1 = split_clouds(output, 2 * index + 1)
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


def batch_loss(model, teacher, pairs: list[TrainingPair], config: TrainConfig, step: int) -> LossTerms:
    """The loss terms of step ``step`` on ``pairs`` (the teacher's fused features distil into the
    student's when ``teacher`` is given)."""
    voxel_size = unwrap(model).config.voxel_size
    clouds = [cloud for pair in pairs for cloud in (pair.points0, pair.points1)]
    model_config = unwrap(model).config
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
