"""Correspondence RANSAC, batched in PyTorch.

Every transform is ``T_target_source`` (maps source points into the target frame), metres.

Hypotheses are drawn, checked and scored thousands at a time, with the checkers and criteria of
Open3D's ``registration_ransac_based_on_correspondence`` (``bench/registration.py`` compares the
two on the same matches: docs/benchmarks/registration.md). Determinism: the samples come from one seeded
``torch.Generator`` in a fixed batch schedule, so a seed gives the same transform on any number
of threads (Open3D's OpenMP threads draw from one shared generator, so its result can depend on
scheduling); only ``time_budget_s`` can end a run at a machine-dependent point.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from dbenet_core.config import RegistrationConfig
from dbenet_core.estimation import inlier_mask, residuals
from dbenet_core.geometry import make_transform

RANSAC_FIRST_BATCH = 256
"""Hypotheses in the first RANSAC batch; each later batch doubles, up to :data:`RANSAC_MAX_BATCH`
(small first batches end easy problems early, large later ones keep the per-batch overhead low)."""
RANSAC_MAX_BATCH = 16384
SCORE_ELEMENTS = 1 << 21
"""Hypothesis x correspondence residuals scored at once (8 MiB of float32)."""
SECOND_MODE_SEPARATION = 3.0
"""x the inlier distance: how far the best pose must miss a correspondence for
:func:`second_mode` to count it toward a different pose."""


@dataclass
class RansacEstimate:
    """Best RANSAC hypothesis: the transform, its correspondence inliers, the number of samples
    drawn and whether the confidence was reached within the caps."""

    transformation: np.ndarray
    inlier_mask: np.ndarray
    iterations: int
    converged: bool


def required_iterations(inlier_ratio: float, sample_size: int, confidence: float) -> float:
    """RANSAC iterations needed to draw one all-inlier sample of ``sample_size`` with ``confidence``
    (in [0, 1]; 1 is never reached, so RANSAC then runs to its iteration cap or time budget)."""
    success = inlier_ratio**sample_size
    if success <= 0.0 or confidence >= 1.0:
        return math.inf
    if success >= 1.0:
        return 1.0
    return math.log(1.0 - confidence) / math.log(1.0 - success)


def ransac(source_points: np.ndarray, target_points: np.ndarray, config: RegistrationConfig) -> RansacEstimate:
    """Correspondence RANSAC on matched pairs ``[N, 3]`` (metres; row ``i`` of each array is
    correspondence ``i``, ``N >= config.ransac.ransac_n``), batched in PyTorch.

    Each hypothesis is ``ransac_n`` distinct correspondences, kept when every edge between them has
    source and target lengths within ``edge_length_threshold`` of each other and, after the
    least-squares rigid fit (Kabsch, float64), every sampled point lies within the inlier
    distance: Open3D's EdgeLength + Distance checkers. Survivors are scored on all
    correspondences; the best has the most inliers (ties: smaller inlier RMSE). Batches grow from
    :data:`RANSAC_FIRST_BATCH`; it stops after the batch in which the best hypothesis meets
    ``confidence``, at ``max_iterations`` samples, or when ``time_budget_s`` is spent.
    """
    options = config.ransac
    source, target = _as_tensors(source_points, target_points, options.ransac_n)
    best, _, iterations, needed = _search(source, target, config, options.max_iterations)
    return RansacEstimate(best, inlier_mask(source_points, target_points, best, config.ransac_distance), iterations,
                          iterations >= needed)


def second_mode(source_points: np.ndarray, target_points: np.ndarray, best: np.ndarray,
                config: RegistrationConfig, iterations: int) -> tuple[np.ndarray | None, int]:
    """The strongest pose that differs from ``best`` (4 x 4 ``T_target_source``) and its
    correspondence inliers: RANSAC with the same settings and at most ``iterations`` samples over
    the correspondences ``[N, 3]`` that ``best`` misses by more than :data:`SECOND_MODE_SEPARATION`
    x the inlier distance, so every hypothesis it scores moves its sampled points at least twice
    that distance away from ``best``. A repeated structure (a corridor, a row of pillars) shows as a
    second mode almost as strong as the first; a unique alignment leaves only chance agreements.
    ``(None, 0)`` when fewer than ``ransac_n`` correspondences remain or no hypothesis passes."""
    distance = config.ransac_distance
    remote = residuals(source_points, target_points, best) > SECOND_MODE_SEPARATION * distance
    if remote.sum() < config.ransac.ransac_n:
        return None, 0
    source, target = _as_tensors(source_points[remote], target_points[remote], config.ransac.ransac_n)
    transform, score, _, _ = _search(source, target, config, max(1, iterations))
    return (transform, score[0]) if score[0] > 0 else (None, 0)


def _as_tensors(source_points: np.ndarray, target_points: np.ndarray, ransac_n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The matched points as float64 tensors, or ``ValueError`` when they are not two ``[N, 3]``
    arrays with ``N >= ransac_n``."""
    source = torch.from_numpy(np.ascontiguousarray(source_points, dtype=np.float64))
    target = torch.from_numpy(np.ascontiguousarray(target_points, dtype=np.float64))
    if len(source) < ransac_n or target.shape != source.shape:
        raise ValueError(
            f"RANSAC needs two [N, 3] arrays with N >= ransac_n = {ransac_n}, "
            f"got {tuple(source.shape)} and {tuple(target.shape)}"
        )
    return source, target


def _search(source: torch.Tensor, target: torch.Tensor, config: RegistrationConfig, max_iterations: int
            ) -> tuple[np.ndarray, tuple[int, float], int, float]:
    """The batched hypothesise-and-score loop of :func:`ransac`, up to ``max_iterations`` samples:
    best transform, its score ``(inliers, -RMSE)``, samples drawn and samples the confidence needs."""
    options = config.ransac
    distance = config.ransac_distance
    source32, target32 = source.float(), target.float()
    generator = torch.Generator().manual_seed(options.seed)
    deadline = time.perf_counter() + options.time_budget_s
    best, best_score, iterations, needed = np.eye(4), (-1, 0.0), 0, math.inf
    batch = RANSAC_FIRST_BATCH
    with torch.no_grad():
        while iterations < max_iterations:
            count = min(batch, max_iterations - iterations)
            iterations += count
            batch = min(2 * batch, RANSAC_MAX_BATCH)
            samples = distinct_samples(len(source), options.ransac_n, count, generator)
            rotations, translations = _checked_hypotheses(source, target, samples, distance, options.edge_length_threshold)
            if len(rotations):
                index, score = _best_hypothesis(source32, target32, rotations, translations, distance)
                if score > best_score:
                    best = make_transform(rotations[index].numpy(), translations[index].numpy())
                    best_score = score
            needed = required_iterations(max(best_score[0], 0) / len(source), options.ransac_n, options.confidence)
            if iterations >= needed or time.perf_counter() >= deadline:
                break
    return best, best_score, iterations, needed


def distinct_samples(num_items: int, sample_size: int, count: int, generator: torch.Generator) -> torch.Tensor:
    """``[count, sample_size]`` rows of distinct indices in ``[0, num_items)``, each row uniform over
    the ordered samples without replacement (the ``j``-th index is drawn from the ``num_items - j``
    not yet taken)."""
    picks = torch.empty(count, sample_size, dtype=torch.long)
    for column in range(sample_size):
        draw = torch.randint(0, num_items - column, (count,), generator=generator)
        for taken in picks[:, :column].sort(dim=1).values.unbind(1):
            draw += draw >= taken
        picks[:, column] = draw
    return picks


def rigid_fit(source: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Least-squares rigid transforms (Kabsch / Umeyama without scale) of point sets ``[B, n, 3]``:
    rotations ``[B, 3, 3]`` and translations ``[B, 3]`` with ``target ~ R source + t``."""
    source_mean, target_mean = source.mean(dim=1, keepdim=True), target.mean(dim=1, keepdim=True)
    covariance = (source - source_mean).transpose(1, 2) @ (target - target_mean)
    left, _, right_t = torch.linalg.svd(covariance)
    right, left_t = right_t.transpose(1, 2), left.transpose(1, 2)
    reflection = torch.ones(len(source), 3, 1, dtype=source.dtype)
    reflection[:, 2, 0] = torch.sign(torch.linalg.det(right @ left_t))
    rotations = right @ (reflection * left_t)
    translations = target_mean.squeeze(1) - (rotations @ source_mean.transpose(1, 2)).squeeze(2)
    return rotations, translations


def _checked_hypotheses(
    source: torch.Tensor, target: torch.Tensor, samples: torch.Tensor, distance: float, edge_threshold: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rigid fits of the samples that pass the edge-length and the distance checks."""
    shape = (*samples.shape, 3)
    sampled_source = source.index_select(0, samples.reshape(-1)).view(shape)
    sampled_target = target.index_select(0, samples.reshape(-1)).view(shape)
    first, second = torch.triu_indices(samples.shape[1], samples.shape[1], 1)
    source_edges = (sampled_source[:, first] - sampled_source[:, second]).norm(dim=2)
    target_edges = (sampled_target[:, first] - sampled_target[:, second]).norm(dim=2)
    similar = ((source_edges >= edge_threshold * target_edges) & (target_edges >= edge_threshold * source_edges)).all(dim=1)
    sampled_source, sampled_target = sampled_source[similar], sampled_target[similar]
    rotations, translations = rigid_fit(sampled_source, sampled_target)
    moved = sampled_source @ rotations.transpose(1, 2) + translations[:, None]
    close = ((moved - sampled_target).norm(dim=2) <= distance).all(dim=1)
    return rotations[close], translations[close]


def _best_hypothesis(
    source32: torch.Tensor, target32: torch.Tensor, rotations: torch.Tensor, translations: torch.Tensor, distance: float
) -> tuple[int, tuple[int, float]]:
    """Index and score ``(inliers, -inlier RMSE)`` of the hypothesis with most correspondence inliers
    (ties: smaller RMSE); residuals of the float32 correspondences, in blocks of :data:`SCORE_ELEMENTS`."""
    rows = max(1, SCORE_ELEMENTS // len(source32))
    counts, squares = [], []
    for start in range(0, len(rotations), rows):
        block = slice(start, start + rows)
        moved = torch.matmul(source32, rotations[block].float().transpose(1, 2)) + translations[block, None].float()
        squared = (moved - target32).square().sum(dim=2)
        inside = squared <= distance * distance
        counts.append(inside.sum(dim=1))
        squares.append(torch.where(inside, squared, 0.0).sum(dim=1))
    count, square = torch.cat(counts), torch.cat(squares)
    most = int(count.max())
    index = int(torch.where(count == most, square, torch.inf).argmin())
    return index, (most, -math.sqrt(float(square[index]) / max(most, 1)))
