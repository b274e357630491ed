"""dbenet_core.registration: register() and register_features() on a synthetic terrain with known motion
(FPFH descriptor), far from the origin, on bad input, and the DBENet descriptor path with a random network."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from dbenet_core.checkpoints import save_checkpoint
from dbenet_core.config import DescriptorConfig, GateConfig, RefineConfig
from dbenet_core.features import RegistrationError, compute_features, warm_up
from dbenet_core.geometry import invert_transform, make_transform, transform_errors, transform_points
from dbenet_core.model import ModelConfig, build_model
from dbenet_core.presets import preset, with_voxel_size
from dbenet_core.registration import register, register_features

from terrain import VOXEL, fpfh_config, synthetic_terrain, KNOWN_MOTION, terrain_pair, terrain_features  # noqa: F401 (fixtures)


def test_register_features_recovers_a_known_motion(terrain_features):
    source_features, target_features = terrain_features
    result = register_features(source_features, target_features, fpfh_config())
    rotation_error, translation_error = transform_errors(result.transformation, KNOWN_MOTION)
    assert result.accepted and result.reason is None
    assert rotation_error < 3.0 and translation_error < 0.1
    assert result.num_inliers == int(result.inlier_mask.sum()) >= 30
    assert result.source_keypoints is source_features.keypoints and result.target_keypoints is target_features.keypoints
    pairs = result.correspondences
    assert pairs.dtype == np.int64 and pairs.shape == (result.num_correspondences, 2) == (len(result.inlier_mask), 2)
    assert pairs[:, 0].max() < len(source_features.keypoints) and pairs[:, 1].max() < len(target_features.keypoints)
    assert len(np.unique(pairs[:, 0])) == len(pairs), "mutual matching: each source keypoint at most once"
    source_matched, target_matched = result.matched_points()
    moved = transform_points(source_matched[result.inlier_mask], result.transformation)
    assert np.all(np.linalg.norm(moved - target_matched[result.inlier_mask], axis=1) <= 1.5 * VOXEL + 1e-6)
    assert 0.3 < result.fitness <= 1.0 and 0.0 < result.inlier_rmse < 1.5 * VOXEL
    assert np.allclose(result.covariance, result.covariance.T) and np.all(np.linalg.eigvalsh(result.covariance) > 0)
    assert set(result.timings) >= {"matching", "ransac", "refine", "total"}
    summary = result.to_dict()
    assert summary["accepted"] is True and np.allclose(summary["transformation"], result.transformation)


def test_register_is_deterministic_with_a_fixed_seed_and_reuses_features(terrain_pair, terrain_features):
    first = register(*terrain_pair, fpfh_config())
    second = register_features(*terrain_features, fpfh_config())
    assert np.array_equal(first.transformation, second.transformation)
    assert np.array_equal(first.correspondences, second.correspondences) and first.num_inliers == second.num_inliers
    assert set(first.timings) >= {"features_source", "features_target", "matching", "ransac", "refine", "total"}
    assert first.timings["total"] >= first.timings["features_source"] + first.timings["features_target"]


def test_refinement_starts_from_the_prior_and_uses_icp_information(terrain_features):
    source_features, target_features = terrain_features
    refined = register_features(
        source_features, target_features, fpfh_config(refine=RefineConfig(method="point_to_plane")), prior=KNOWN_MOTION
    )
    rotation_error, translation_error = transform_errors(refined.transformation, KNOWN_MOTION)
    assert refined.accepted and rotation_error < 0.5 and translation_error < 0.01
    unrefined = register_features(source_features, target_features, fpfh_config())
    assert np.trace(refined.covariance[:3, :3]) < np.trace(unrefined.covariance[:3, :3])


def test_gate_rejection_is_reported_with_reason(terrain_features):
    source_features, target_features = terrain_features
    config = fpfh_config(gates=GateConfig(max_translation=0.1))
    result = register_features(source_features, target_features, config, np.eye(4))
    assert not result.accepted and result.reason.startswith("gate max_translation")
    assert register_features(source_features, target_features, config).accepted, "no prior: no jump gates"


def test_a_pair_a_million_metres_from_the_origin_registers_as_near_it(terrain_pair):
    """Map or UTM coordinates: both clouds moved 1e6 m give the same transform (seen from the
    moved frame) as the pair near the origin, where float32 points would be 6 cm apart. (FPFH
    normals face the frame's origin, now far away, so the matches differ; the estimate does not.)"""
    config = fpfh_config(refine=RefineConfig(method="point_to_plane"))
    offset = np.array([1.0e6, -1.0e6, 2.5e5])
    shift = make_transform(np.eye(3), offset)
    near = register(*terrain_pair, config)
    far = register(*(points.astype(np.float64) + offset for points in terrain_pair), config)
    assert near.accepted and far.accepted
    rotation_error, translation_error = transform_errors(invert_transform(shift) @ far.transformation @ shift, near.transformation)
    assert rotation_error < 1e-4 and translation_error < 1e-5
    assert transform_errors(invert_transform(shift) @ far.transformation @ shift, KNOWN_MOTION)[0] < 0.5
    np.testing.assert_allclose(far.source_keypoints - offset, near.source_keypoints, atol=1e-6)
    assert far.fitness == pytest.approx(near.fitness, abs=1e-3) and far.inlier_rmse == pytest.approx(near.inlier_rmse, rel=1e-3)
    np.testing.assert_allclose(far.covariance[3:, 3:], near.covariance[3:, 3:], rtol=1e-4)
    assert np.all(np.diag(far.covariance)[:3] > np.diag(near.covariance)[:3]), \
        "a rotation about the far origin moves the points: the translation variance grows"


@pytest.mark.parametrize(
    "points, message",
    [
        (np.zeros((0, 3), np.float32), "empty"),
        (np.zeros((10, 2), np.float32), "N x 3"),
        (np.array([[0.0, 0.0, np.nan]] * 10, np.float32), "NaN or infinite"),
        (np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], np.float32), "RANSAC needs at least 3"),
    ],
)
def test_unusable_input_raises_registration_error(terrain_pair, points, message):
    with pytest.raises(RegistrationError, match=message) as error:
        register(points, terrain_pair[1], fpfh_config())
    assert str(error.value).startswith("source")


def test_range_crop_that_removes_everything_is_named():
    config = fpfh_config(voxel=dataclasses.replace(fpfh_config().voxel, min_range=100.0))
    with pytest.raises(RegistrationError, match="no points within range"):
        compute_features(synthetic_terrain(), config)


def test_dbenet_descriptor_with_a_random_network_checkpoint(tmp_path):
    torch.manual_seed(0)
    model = build_model(ModelConfig.indoor())
    weights_path, _ = save_checkpoint(model, tmp_path / "random_indoor")
    config = with_voxel_size(fpfh_config(), 0.1)
    config = config.replace(descriptor=dataclasses.replace(config.descriptor, name="dbenet", model=str(weights_path),
                                                           rescale=True))
    small = synthetic_terrain(count=3000)
    features = compute_features(small, config)
    assert features.descriptors.shape == (len(features.keypoints), 32)
    np.testing.assert_allclose(np.linalg.norm(features.descriptors, axis=1), 1.0, atol=1e-4)
    moved_points = transform_points(small, invert_transform(KNOWN_MOTION))
    moved = compute_features(moved_points, config)
    result = register_features(moved, features, config)
    assert result.num_correspondences > 0
    assert _rows_within(result.matched_points()[0], moved.keypoints) and _rows_within(result.matched_points()[1], features.keypoints)
    rotation = result.transformation[:3, :3]
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-6)
    assert np.linalg.det(rotation) == pytest.approx(1.0) and np.array_equal(result.transformation[3], [0, 0, 0, 1])
    assert {"matching", "ransac", "total"} <= set(result.timings)

    threads = torch.get_num_threads()
    try:
        single = config.replace(descriptor=dataclasses.replace(config.descriptor, threads=1))
        torch.set_num_threads(2)
        np.testing.assert_allclose(compute_features(small, single).descriptors, features.descriptors, atol=1e-5)
        with pytest.raises(ValueError, match="at least 1"):
            dataclasses.replace(config.descriptor, threads=0)
        fpfh_single = fpfh_config().replace(descriptor=dataclasses.replace(fpfh_config().descriptor, threads=1))
        register(small, moved_points, fpfh_single)
        assert torch.get_num_threads() == 2, "the library leaves torch's process-wide setting to the entry point"
    finally:
        torch.set_num_threads(threads)


def _rows_within(rows: np.ndarray, array: np.ndarray) -> bool:
    """Whether every row of ``rows`` is a row of ``array``."""
    return set(map(tuple, rows.tolist())) <= set(map(tuple, array.tolist()))


def periodic_terrain(sample_seed: int, length: float = 10.0, period: float = 2.0, count: int = 20000) -> np.ndarray:
    """A 'corridor': the bumps of a 2 x 4 m tile repeated every ``period`` metres along x, sampled at
    ``count`` random points of a ``length`` x 4 m strip (metres, own frame)."""
    layout = np.random.default_rng(5)
    centres, widths, heights = layout.uniform(0, [period, 4], (8, 2)), layout.uniform(0.15, 0.35, 8), layout.uniform(0.2, 0.6, 8)
    xy = np.random.default_rng(sample_seed).uniform(0, [length, 4], (count, 2))
    offsets = xy[:, None, :] - centres[None]
    offsets[..., 0] = (offsets[..., 0] + period / 2) % period - period / 2
    z = (heights * np.exp(-(offsets**2).sum(axis=-1) / (2 * widths**2))).sum(axis=1)
    return np.column_stack([xy, z]).astype(np.float32)


def test_a_repeated_structure_is_refused_as_ambiguous_and_a_unique_one_is_not(terrain_features):
    """A scan of 3 m of a corridor that repeats every 2 m fits the 10 m map in several places
    equally well: under the default ``max_ambiguity`` the estimate is refused with a reason naming
    the gate (whichever place RANSAC picked); the unique terrain passes, its second pose
    overlapping it far less."""
    config = fpfh_config()
    assert math.isfinite(config.gates.max_ambiguity), "on by default"
    target = periodic_terrain(sample_seed=1)
    strip = periodic_terrain(sample_seed=3)
    strip = strip[(strip[:, 0] > 3.5) & (strip[:, 0] < 6.5)]
    source = transform_points(strip, invert_transform(KNOWN_MOTION)).astype(np.float32)
    result = register(source, target, config)
    assert result.ambiguity > config.gates.max_ambiguity and not result.accepted
    assert result.reason.startswith("gate max_ambiguity")
    assert result.to_dict()["ambiguity"] == result.ambiguity
    with_prior = register(source, target, config, prior=KNOWN_MOTION)
    assert with_prior.ambiguity == 0.0 and not (with_prior.reason or "").startswith("gate max_ambiguity"), \
        "a prior picks the mode: the jump gates judge, not the ambiguity gate"
    unique = register_features(*terrain_features, config)
    assert unique.accepted and unique.ambiguity < 0.75 < config.gates.max_ambiguity < result.ambiguity
    assert "second_mode" in unique.timings
    unmeasured = fpfh_config(gates=GateConfig(max_ambiguity=math.inf))
    assert register_features(*terrain_features, unmeasured).ambiguity == 0.0, "inf: not measured"


@pytest.mark.parametrize("name", ["indoor", "outdoor"])
def test_warm_up_describes_its_synthetic_cloud_at_either_preset(name):
    config = preset(name).replace(descriptor=DescriptorConfig(name="fpfh", threads=1))
    assert warm_up(config) > 0.0
