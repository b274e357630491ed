"""Training losses: FCGF's hardest-contrastive loss and DBENet's optional distillation loss.

Hardest-contrastive loss (FCGF, Choy et al. 2019; DESIGN section 2.5), per sample::

    L = w_p * mean_i [ ||f0_i - f1_j|| - m_p ]_+^2
      + w_n * 1/2 * ( mean_i [ m_n - min_k ||f0_i - f1_k|| ]_+^2 + mean_j [ m_n - min_k ||f1_j - f0_k|| ]_+^2 )

over ``num_positives`` sampled ground-truth pairs (i, j), with the hardest negative k searched among
``num_negative_candidates`` random points of the other cloud. A candidate closer than
``false_negative_radius`` (metres, after mapping both clouds into one frame) to the anchor is a
false negative (it lies on the same surface patch) and is never chosen. The positive term follows the
FCGF paper's equation (squared hinge on the distance); FCGF's code uses ``relu(d^2 - m_p)``, which has
the same zero set.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from dbenet_core.errors import InputError


class LossError(InputError):
    """Inputs to a training loss are inconsistent (shapes, empty pair lists)."""


@dataclass
class ContrastiveLossConfig:
    """Hyper-parameters of the hardest-contrastive loss (FCGF / DBENet released configs)."""

    num_positives: int = 1024
    num_negative_candidates: int = 256
    positive_margin: float = 0.1
    negative_margin: float = 1.4
    positive_weight: float = 1.0
    negative_weight: float = 1.0


@dataclass
class LossTerms:
    """Scalar loss tensors of one batch; ``total`` is the one to back-propagate."""

    total: torch.Tensor
    positive: torch.Tensor
    negative: torch.Tensor
    distillation: torch.Tensor


def _check_sample(features0: torch.Tensor, features1: torch.Tensor, points0: torch.Tensor,
                  points1: torch.Tensor, pairs: torch.Tensor) -> None:
    if features0.ndim != 2 or features1.ndim != 2 or features0.shape[1] != features1.shape[1]:
        raise LossError(f"features must be [N, C] with equal C, got {tuple(features0.shape)} and {tuple(features1.shape)}")
    if points0.shape != (len(features0), 3) or points1.shape != (len(features1), 3):
        raise LossError(f"points must be [N, 3] matching the features, got {tuple(points0.shape)} and {tuple(points1.shape)}")
    if pairs.ndim != 2 or pairs.shape[1] != 2 or len(pairs) == 0:
        raise LossError(f"positive pairs must be a non-empty [P, 2] index array, got shape {tuple(pairs.shape)}")
    if int(pairs[:, 0].max()) >= len(features0) or int(pairs[:, 1].max()) >= len(features1) or int(pairs.min()) < 0:
        raise LossError("positive pair indices are out of range of the feature arrays")


def _sample(count: int, limit: int, generator: torch.Generator) -> torch.Tensor:
    """``min(count, limit)`` distinct indices in ``[0, count)`` (all of them when count <= limit)."""
    if count <= limit:
        return torch.arange(count)
    return torch.randperm(count, generator=generator)[:limit]


def _hardest_negative_term(anchors: torch.Tensor, anchor_points: torch.Tensor, candidates: torch.Tensor,
                           candidate_points: torch.Tensor, margin: float, radius: float) -> torch.Tensor:
    """Mean of ``[margin - min_k ||a - c_k||]_+^2`` over anchors, skipping spatially close candidates."""
    feature_dist = torch.cdist(anchors, candidates)
    too_close = torch.cdist(anchor_points, candidate_points) < radius
    feature_dist = feature_dist.masked_fill(too_close, float("inf"))
    hardest, _ = feature_dist.min(dim=1)
    valid = torch.isfinite(hardest)
    if not bool(valid.any()):
        return anchors.sum() * 0.0
    return F.relu(margin - hardest[valid]).pow(2).mean()


def hardest_contrastive_loss(features0: torch.Tensor, features1: torch.Tensor, points0: torch.Tensor,
                             points1: torch.Tensor, pairs: torch.Tensor, false_negative_radius: float,
                             config: ContrastiveLossConfig = ContrastiveLossConfig(),
                             generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Positive and negative hardest-contrastive terms of one sample (unweighted).

    features0 [N0, C], features1 [N1, C]: descriptors of the two clouds. points0 [N0, 3], points1 [N1, 3]:
    their positions in metres in ONE common frame (map cloud 0 by the ground truth first). pairs [P, 2]:
    ground-truth correspondences (row of cloud 0, row of cloud 1). Returns (positive, negative) scalars.
    """
    _check_sample(features0, features1, points0, points1, pairs)
    generator = generator if generator is not None else torch.Generator().manual_seed(0)
    pairs = pairs[_sample(len(pairs), config.num_positives, generator)].to(features0.device)
    sel0 = _sample(len(features0), config.num_negative_candidates, generator).to(features0.device)
    sel1 = _sample(len(features1), config.num_negative_candidates, generator).to(features0.device)
    anchors0, anchors1 = features0[pairs[:, 0]], features1[pairs[:, 1]]
    distance = (anchors0 - anchors1).norm(dim=1)
    positive = F.relu(distance - config.positive_margin).pow(2).mean()
    negative0 = _hardest_negative_term(anchors0, points0[pairs[:, 0]], features1[sel1], points1[sel1],
                                       config.negative_margin, false_negative_radius)
    negative1 = _hardest_negative_term(anchors1, points1[pairs[:, 1]], features0[sel0], points0[sel0],
                                       config.negative_margin, false_negative_radius)
    return positive, 0.5 * (negative0 + negative1)


def distillation_loss(student_fused: torch.Tensor, teacher_fused: torch.Tensor, temperature: float = 1.0) -> torch.Tensor:
    """Point-to-point KL(teacher || student) of channel-wise softmax, averaged over C x N' (DBENet Table 6).

    Both inputs are stride-8 fused features [N', C] (C = 256) of the same voxels in the same order.
    """
    if student_fused.shape != teacher_fused.shape or student_fused.ndim != 2:
        raise LossError(f"student and teacher fused features must share a [N', C] shape, got "
                        f"{tuple(student_fused.shape)} and {tuple(teacher_fused.shape)}")
    log_student = F.log_softmax(student_fused / temperature, dim=1)
    log_teacher = F.log_softmax(teacher_fused.detach() / temperature, dim=1)
    pointwise = F.kl_div(log_student, log_teacher, reduction="none", log_target=True)
    return pointwise.mean() * temperature ** 2
