"""Correspondences in feature space: nearest neighbours (mutual filter on by default) and random
keypoint sampling (the 3DMatch protocol samples 5000 keypoints per fragment)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from dbenet_core.config import MatchConfig
from dbenet_core.geometry import random_sample_indices


def nearest_neighbours(queries: np.ndarray, database: np.ndarray) -> np.ndarray:
    """For each row of ``queries [Q, D]`` the index of its nearest row of ``database [B, D]``
    (exact Euclidean nearest neighbour in feature space, scipy cKDTree on all cores)."""
    _, indices = cKDTree(np.asarray(database, dtype=np.float32)).query(np.asarray(queries, dtype=np.float32), workers=-1)
    return np.asarray(indices, dtype=np.int64)


def match_features(
    source_descriptors: np.ndarray, target_descriptors: np.ndarray, mutual: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Correspondences ``(source_indices [K], target_indices [K])``: each source descriptor's
    nearest target descriptor, kept only when the source is also the target's nearest if ``mutual``."""
    if len(source_descriptors) == 0 or len(target_descriptors) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    forward = nearest_neighbours(source_descriptors, target_descriptors)
    source_indices = np.arange(len(source_descriptors))
    if mutual:
        backward = nearest_neighbours(target_descriptors, source_descriptors)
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
