"""Correspondences in feature space: nearest neighbours (mutual filter on by default) and random
keypoint sampling (the 3DMatch protocol samples 5000 keypoints per fragment).

Nearest neighbours are exact (Euclidean, brute force) and computed with blocked matrix products in
PyTorch: ``|a - b|^2 = |a|^2 - 2 a.b + |b|^2``, one block of query rows at a time, so the distance
matrix never exists whole and both directions of the mutual test come out of the same products.
A k-d tree is no help here: in 32 or 33 dimensions it degenerates towards brute force with a much
worse constant (``bench/matching.py`` measures both: docs/benchmarks/matching.md).

Precision: the expansion loses ``|a|^2 * 2^-24`` of float32 to cancellation, harmless for unit-norm
descriptors (the network's: disagreements with a k-d tree only on ties within 1e-5) but not for
FPFH histograms (norms of 100 to 350, near-duplicate descriptors 0.01 apart: 3.5 % of KITTI
matches changed). Descriptors longer than :data:`FLOAT32_MAX_NORM`, or given in float64, are
therefore matched in float64.
"""

from __future__ import annotations

import numpy as np
import torch

from dbenet_core.config import MatchConfig
from dbenet_core.pointcloud import random_sample_indices

BLOCK_ELEMENTS = 1 << 22
"""Entries of one block of the distance matrix (16 MiB of float32): large enough for an efficient
matrix product, small enough to stay near the CPU caches."""

FLOAT32_MAX_NORM = 2.0
"""Largest descriptor norm matched in float32; longer descriptors are matched in float64."""


def _as_tensors(queries: np.ndarray, database: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Both descriptor sets as tensors of one dtype: float32 when both are float32 (or narrower)
    and every norm is at most :data:`FLOAT32_MAX_NORM`, else float64. Raises ``ValueError`` on
    descriptors of different widths or with NaN / infinite entries (one would silently void the
    mutual test)."""
    arrays = [np.asarray(d) for d in (queries, database)]
    if arrays[0].ndim != 2 or arrays[1].ndim != 2 or arrays[0].shape[1] != arrays[1].shape[1]:
        raise ValueError(f"descriptors must be [N, D] arrays of one width, got {arrays[0].shape} (queries) "
                         f"and {arrays[1].shape} (database)")
    wide = any(a.dtype == np.float64 for a in arrays)
    tensors = [torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64 if wide else np.float32)) for a in arrays]
    for name, tensor in zip(("queries", "database"), tensors):
        if not bool(torch.isfinite(tensor).all()):
            raise ValueError(f"{name}: descriptors hold NaN or infinite values")
    longest = max(float(torch.linalg.vector_norm(t, dim=1).max()) if len(t) else 0.0 for t in tensors)
    if longest > FLOAT32_MAX_NORM:
        tensors = [t.double() for t in tensors]
    return tensors[0], tensors[1]


def nearest_neighbour_pairs(queries: np.ndarray, database: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact Euclidean nearest neighbours both ways between ``queries [Q, D]`` and ``database [B, D]``.

    Returns ``(forward [Q], backward [B])``: ``forward[i]`` is the row of ``database`` nearest to
    query ``i`` and ``backward[j]`` the query nearest to database row ``j`` (int64). Both must be
    non-empty, finite and of one width (``ValueError`` otherwise).
    """
    query, base = _as_tensors(queries, database)
    if len(query) == 0 or len(base) == 0:
        raise ValueError(f"nearest neighbours need non-empty descriptor sets, got {len(query)} and {len(base)} rows")
    return _blocked_nearest(query, base)


def _blocked_nearest(query: torch.Tensor, base: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """:func:`nearest_neighbour_pairs` on checked, non-empty tensors of one dtype."""
    query_norms, base_norms = query.square().sum(1), base.square().sum(1)
    forward = torch.empty(len(query), dtype=torch.int64)
    best_distance = torch.full((len(base),), torch.inf, dtype=base.dtype)
    backward = torch.zeros(len(base), dtype=torch.int64)
    rows = max(1, BLOCK_ELEMENTS // len(base))
    with torch.no_grad():
        for start in range(0, len(query), rows):
            block = slice(start, start + rows)
            distances = torch.addmm(base_norms[None, :], query[block], base.T, alpha=-2.0)
            distances += query_norms[block, None]
            forward[block] = distances.argmin(dim=1)
            block_best, block_arg = distances.min(dim=0)
            better = block_best < best_distance
            best_distance = torch.where(better, block_best, best_distance)
            backward = torch.where(better, block_arg + start, backward)
    return forward.numpy(), backward.numpy()


def match_features(
    source_descriptors: np.ndarray, target_descriptors: np.ndarray, mutual: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Correspondences ``(source_indices [K], target_indices [K])``: each source descriptor's
    nearest target descriptor, kept only when the source is also the target's nearest if ``mutual``."""
    source, target = _as_tensors(source_descriptors, target_descriptors)
    if len(source) == 0 or len(target) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    forward, backward = _blocked_nearest(source, target)
    source_indices = np.arange(len(source_descriptors))
    if mutual:
        source_indices = source_indices[backward[forward] == source_indices]
    return source_indices.astype(np.int64), forward[source_indices].astype(np.int64)


def correspondences(
    source_descriptors: np.ndarray, target_descriptors: np.ndarray, config: MatchConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Sample keypoints on both sides (``config.num_keypoints``, seeded: a cloud gets the same sample
    whichever side it is on), then match; returns indices into the full source / target keypoint arrays."""
    source_sample = random_sample_indices(len(source_descriptors), config.num_keypoints, config.seed)
    target_sample = random_sample_indices(len(target_descriptors), config.num_keypoints, config.seed)
    source_matched, target_matched = match_features(
        source_descriptors[source_sample], target_descriptors[target_sample], config.mutual
    )
    return source_sample[source_matched], target_sample[target_matched]
