"""dbenet_core.ransac: the batched correspondence RANSAC (iterations, seeds, samples, rigid fit)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from dbenet_core.config import RansacConfig, RegistrationConfig
from dbenet_core.geometry import transform_errors, transform_points
from dbenet_core.ransac import distinct_samples, ransac, required_iterations, rigid_fit, second_mode

from terrain import fpfh_config, KNOWN_MOTION


def test_required_iterations_follows_the_ransac_formula():
    assert required_iterations(0.5, 3, 0.999) == pytest.approx(np.log(0.001) / np.log(1 - 0.125))
    assert required_iterations(0.0, 3, 0.999) == np.inf
    assert required_iterations(0.5, 3, 1.0) == np.inf, "confidence 1: run to the cap, never log(0)"
    assert required_iterations(0.5, 3, 0.0) == 0.0
    with pytest.raises(ValueError, match="ransac.confidence"):
        RansacConfig(confidence=1.5)


def outlier_correspondences(count: int, inlier_fraction: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(source, target, inlier flags): ``count`` correspondences in a 10 m box, a fraction related by
    KNOWN_MOTION with 5 mm noise, the rest random pairs."""
    rng = np.random.default_rng(seed)
    source = rng.uniform(-5.0, 5.0, (count, 3))
    target = rng.uniform(-5.0, 5.0, (count, 3))
    inliers = np.zeros(count, dtype=bool)
    inliers[: int(round(inlier_fraction * count))] = True
    target[inliers] = transform_points(source[inliers], KNOWN_MOTION) + rng.normal(scale=0.005, size=(int(inliers.sum()), 3))
    return source, target, inliers


def ransac_config(**options) -> RegistrationConfig:
    """Indoor preset at 8 cm voxels: RANSAC inlier distance 0.12 m."""
    config = fpfh_config()
    return config.replace(ransac=dataclasses.replace(config.ransac, **options))


@pytest.mark.parametrize("ransac_n", [3, 4])
def test_ransac_finds_the_motion_among_outliers_and_stops_at_its_confidence(ransac_n):
    source, target, inliers = outlier_correspondences(2000, 0.15)
    estimate = ransac(source, target, ransac_config(ransac_n=ransac_n))
    rotation_error, translation_error = transform_errors(estimate.transformation, KNOWN_MOTION)
    assert rotation_error < 0.5 and translation_error < 0.02
    assert estimate.inlier_mask[inliers].mean() > 0.99 and estimate.inlier_mask[~inliers].mean() < 0.01
    assert estimate.converged
    needed = required_iterations(0.15, ransac_n, 0.999)
    assert needed <= estimate.iterations < 100_000


def test_ransac_is_reproducible_per_seed_and_independent_of_threads():
    source, target, _ = outlier_correspondences(1500, 0.05)
    config = ransac_config(max_iterations=20_000)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        single = ransac(source, target, config)
        torch.set_num_threads(2)
        double = ransac(source, target, config)
    finally:
        torch.set_num_threads(threads)
    assert np.array_equal(single.transformation, double.transformation) and single.iterations == double.iterations
    other_seed = ransac(source, target, ransac_config(max_iterations=20_000, seed=1))
    assert not np.array_equal(other_seed.transformation, single.transformation)


def test_ransac_without_a_consistent_motion_runs_to_its_cap_and_says_so():
    source, target, _ = outlier_correspondences(300, 0.0)
    estimate = ransac(source, target, ransac_config(max_iterations=3000))
    assert estimate.iterations == 3000 and not estimate.converged
    assert estimate.inlier_mask.sum() < 10


def test_ransac_rejects_too_few_or_mismatched_correspondences():
    points = np.zeros((2, 3))
    with pytest.raises(ValueError, match="ransac_n"):
        ransac(points, points, ransac_config())
    with pytest.raises(ValueError, match="ransac_n"):
        ransac(np.zeros((5, 3)), np.zeros((4, 3)), ransac_config())


def test_distinct_samples_are_distinct_and_uniform():
    samples = distinct_samples(5, 3, 60_000, torch.Generator().manual_seed(0)).numpy()
    assert samples.min() == 0 and samples.max() == 4
    assert all(len(set(row)) == 3 for row in samples[:2000])
    assert (np.sort(samples, axis=1)[:, 1:] != np.sort(samples, axis=1)[:, :-1]).all()
    for column in range(3):
        frequencies = np.bincount(samples[:, column], minlength=5) / len(samples)
        assert np.allclose(frequencies, 0.2, atol=0.01)
    ordered = {tuple(row) for row in samples}
    assert len(ordered) == 5 * 4 * 3


def test_rigid_fit_recovers_rotations_without_reflections():
    rng = np.random.default_rng(4)
    source = rng.normal(size=(6, 5, 3))
    source[3, :, 2] = 0.0
    moved = transform_points(source.reshape(-1, 3), KNOWN_MOTION).reshape(source.shape)
    rotations, translations = rigid_fit(torch.from_numpy(source), torch.from_numpy(moved))
    assert np.allclose(rotations.numpy(), KNOWN_MOTION[:3, :3], atol=1e-9)
    assert np.allclose(translations.numpy(), KNOWN_MOTION[:3, 3], atol=1e-9)
    assert np.allclose(np.linalg.det(rotations.numpy()), 1.0)


def test_second_mode_measures_a_repeated_structure_and_not_chance():
    """Half the true matches of a 'corridor' land one period (4 m) further along it: the strongest
    different pose then explains about as many correspondences as the right one; with only random
    outliers beside the true matches it explains a handful."""
    source, target, inliers = outlier_correspondences(600, 0.6, seed=3)
    config = ransac_config(max_iterations=20_000)
    unique = ransac(source, target, config)
    assert transform_errors(unique.transformation, KNOWN_MOTION)[1] < 0.05
    _, chance = second_mode(source, target, unique.transformation, config, unique.iterations)
    assert chance < 0.1 * unique.inlier_mask.sum()

    aliased = target.copy()
    shifted = np.flatnonzero(inliers)[::2]
    aliased[shifted] += np.array([4.0, 0.0, 0.0])
    estimate = ransac(source, aliased, config)
    pose, second = second_mode(source, aliased, estimate.transformation, config, estimate.iterations)
    assert second > 0.8 * estimate.inlier_mask.sum()
    assert second <= estimate.inlier_mask.sum() + 5, "the first search found the stronger mode"
    assert abs(transform_errors(pose, estimate.transformation)[1] - 4.0) < 0.1, "the other mode is one period away"


def test_second_mode_needs_enough_remote_correspondences():
    source, target, _ = outlier_correspondences(50, 1.0)
    assert second_mode(source, target, KNOWN_MOTION, ransac_config(), 1000) == (None, 0)
