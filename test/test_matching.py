"""dbenet_core.matching: mutual nearest neighbours (blocked, exact), seeded keypoint sampling."""

from __future__ import annotations

import numpy as np
import pytest

from dbenet_core.config import MatchConfig
from dbenet_core import matching
from dbenet_core.matching import correspondences, match_features
from dbenet_core.pointcloud import random_sample_indices


def test_mutual_matching_keeps_only_mutual_nearest_neighbours():
    source = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.9, 0.1]], np.float32)
    target = np.array([[0.0, 1.05], [1.0, 0.05], [0.05, 0.0]], np.float32)
    source_indices, target_indices = match_features(source, target, mutual=True)
    assert list(zip(source_indices, target_indices)) == [(0, 2), (1, 1), (2, 0)]
    all_source, all_target = match_features(source, target, mutual=False)
    assert list(zip(all_source, all_target)) == [(0, 2), (1, 1), (2, 0), (3, 1)]


def _brute_force_nearest(queries: np.ndarray, database: np.ndarray) -> np.ndarray:
    distances = np.linalg.norm(queries.astype(np.float64)[:, None] - database.astype(np.float64)[None], axis=2)
    return distances.argmin(axis=1)


@pytest.mark.parametrize("kind", ["unit", "histogram"])
def test_blocked_nearest_neighbours_are_exact_in_both_directions(kind, monkeypatch):
    """Blocks smaller than the database (several blocks, a ragged last one) give the exact
    neighbours both ways; FPFH-like histograms (norm ~100, near-duplicates 1e-3 apart, where
    float32 expansion cancels) are still exact because they are matched in float64."""
    rng = np.random.default_rng(3)
    if kind == "unit":
        queries, database = rng.normal(size=(301, 32)), rng.normal(size=(257, 32))
        queries /= np.linalg.norm(queries, axis=1, keepdims=True)
        database /= np.linalg.norm(database, axis=1, keepdims=True)
    else:
        database = rng.random((257, 33)) * 30.0
        queries = database[rng.integers(0, 257, 301)] + rng.normal(scale=1e-3, size=(301, 33))
    queries, database = queries.astype(np.float32), database.astype(np.float32)
    monkeypatch.setattr(matching, "BLOCK_ELEMENTS", 257 * 40)
    forward, backward = matching.nearest_neighbour_pairs(queries, database)
    assert np.array_equal(forward, _brute_force_nearest(queries, database))
    assert np.array_equal(backward, _brute_force_nearest(database, queries))


def test_matching_rejects_descriptors_of_different_widths_or_non_finite_values():
    with pytest.raises(ValueError, match="one width"):
        matching.nearest_neighbour_pairs(np.zeros((3, 32), np.float32), np.zeros((3, 33), np.float32))
    with pytest.raises(ValueError, match="one width"):
        match_features(np.zeros((0, 32), np.float32), np.zeros((3, 33), np.float32))
    poisoned = np.eye(4, dtype=np.float32)
    poisoned[0, 0] = np.nan
    with pytest.raises(ValueError, match="queries: descriptors hold NaN"):
        match_features(poisoned, np.eye(4, dtype=np.float32))


def test_float64_descriptors_keep_their_precision():
    """Two float64 rows 1e-6 apart at value 50 would tie after a cast to float32."""
    database = np.array([[50.0, 0.0], [50.0 + 2e-6, 0.0]])
    queries = np.array([[50.0 + 1.6e-6, 0.0]])
    forward, _ = matching.nearest_neighbour_pairs(queries, database)
    assert forward.tolist() == [1]


def test_keypoint_sampling_is_seeded_and_bounded():
    first = random_sample_indices(1000, 100, seed=4)
    assert len(first) == 100 and len(set(first)) == 100 and np.all(np.diff(first) > 0)
    assert np.array_equal(first, random_sample_indices(1000, 100, seed=4))
    assert not np.array_equal(first, random_sample_indices(1000, 100, seed=5))
    assert np.array_equal(random_sample_indices(50, 100), np.arange(50))
    descriptors = np.random.default_rng(0).random((1000, 8)).astype(np.float32)
    source_indices, target_indices = correspondences(descriptors, descriptors, MatchConfig(num_keypoints=100, seed=4))
    assert np.array_equal(source_indices, first) and np.array_equal(target_indices, first)
