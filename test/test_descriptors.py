"""dbenet_core.descriptors: the dbenet descriptor fused with FPFH (the model's fpfh_weight or the
config's), FPFH at the network's keypoints, and the weight's validation."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from dbenet_core.checkpoints import load_model, save_checkpoint
from dbenet_core.config import ConfigError, DescriptorConfig
from dbenet_core.features import compute_features
from dbenet_core.fpfh import fpfh_at, fuse_descriptors
from dbenet_core.geometry import invert_transform, transform_points
from dbenet_core.model import ModelConfig, build_model
from dbenet_core.model.config import ModelConfigError
from dbenet_core.pointcloud import to_open3d
from dbenet_core.presets import with_voxel_size
from dbenet_core.registration import register_features

from terrain import KNOWN_MOTION, fpfh_config, synthetic_terrain


@pytest.fixture(scope="module")
def fused_checkpoint(tmp_path_factory):
    """A random indoor network whose JSON records fpfh_weight 0.6."""
    torch.manual_seed(0)
    model = build_model(dataclasses.replace(ModelConfig.indoor(), fpfh_weight=0.6))
    weights_path, _ = save_checkpoint(model, tmp_path_factory.mktemp("fused") / "random_fused")
    return weights_path


def dbenet_config(model: str, fpfh_weight: float | None = None):
    config = with_voxel_size(fpfh_config(), 0.1)
    return config.replace(descriptor=dataclasses.replace(config.descriptor, name="dbenet", model=model,
                                                         fpfh_weight=fpfh_weight, rescale=True))


def test_the_model_weight_fuses_unit_fpfh_with_the_network(fused_checkpoint):
    cloud = synthetic_terrain(count=3000)
    cloud = cloud - cloud.mean(axis=0)  # described about the origin: FPFH below sees the same coordinates
    fused = compute_features(cloud, dbenet_config(str(fused_checkpoint)))
    network = compute_features(cloud, dbenet_config(str(fused_checkpoint), fpfh_weight=0.0))
    assert fused.descriptors.shape == (len(fused.keypoints), 65) and network.descriptors.shape[1] == 32
    np.testing.assert_array_equal(fused.keypoints, network.keypoints)
    np.testing.assert_allclose(np.linalg.norm(fused.descriptors, axis=1), 1.0, atol=1e-4)
    np.testing.assert_allclose(fused.descriptors[:, 33:], 0.8 * network.descriptors, atol=1e-5)
    # the FPFH part is FPFH of the keypoint cloud itself (normals facing the sensor at the origin)
    fpfh = fpfh_at(to_open3d(fused.keypoints), dbenet_config(str(fused_checkpoint)), np.zeros(3))
    expected = 0.6 * fpfh / np.linalg.norm(fpfh, axis=1, keepdims=True)
    np.testing.assert_allclose(fused.descriptors[:, :33], expected, atol=1e-4)


def test_the_config_weight_overrides_the_model_weight(fused_checkpoint):
    cloud = synthetic_terrain(count=3000)
    heavier = compute_features(cloud, dbenet_config(str(fused_checkpoint), fpfh_weight=0.9)).descriptors
    lighter = compute_features(cloud, dbenet_config(str(fused_checkpoint))).descriptors
    np.testing.assert_allclose(np.linalg.norm(heavier[:, :33], axis=1), 0.9, atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(lighter[:, :33], axis=1), 0.6, atol=1e-4)


def test_fpfh_dominated_fusion_registers_where_a_random_network_alone_cannot(fused_checkpoint):
    target = synthetic_terrain(sample_seed=1)
    source = transform_points(synthetic_terrain(sample_seed=3), invert_transform(KNOWN_MOTION))
    errors = {}
    for weight in (0.0, 0.95):
        config = dbenet_config(str(fused_checkpoint), fpfh_weight=weight)
        result = register_features(compute_features(source, config), compute_features(target, config), config)
        truth_residual = np.linalg.norm(transform_points(source[:50], result.transformation)
                                        - transform_points(source[:50], KNOWN_MOTION), axis=1).max()
        errors[weight] = truth_residual
    assert errors[0.95] < 0.1 < errors[0.0]


def test_old_model_json_without_a_weight_loads_as_the_network_alone(tmp_path):
    weights_path, json_path = save_checkpoint(build_model(ModelConfig.indoor()), tmp_path / "old")
    meta = json.loads(json_path.read_text())
    del meta["config"]["fpfh_weight"]
    json_path.write_text(json.dumps(meta))
    assert load_model(weights_path).config.fpfh_weight == 0.0


def test_weights_outside_zero_to_one_are_refused(tmp_path):
    from dbenet_core.checkpoints import CheckpointError

    with pytest.raises(ModelConfigError, match="fpfh_weight"):
        ModelConfig(fpfh_weight=1.0)
    weights_path, json_path = save_checkpoint(build_model(ModelConfig.indoor()), tmp_path / "bad_weight")
    meta = json.loads(json_path.read_text())
    meta["config"]["fpfh_weight"] = 1.5
    json_path.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="invalid model configuration: fpfh_weight must be in"):
        load_model(weights_path)
    with pytest.raises(ConfigError, match="fpfh_weight"):
        DescriptorConfig(fpfh_weight=-0.1)


def test_fuse_descriptors_keeps_zero_fpfh_rows_finite():
    network = np.eye(2, 32, dtype=np.float32)
    fpfh = np.zeros((2, 33))
    fpfh[1, 0] = 50.0
    fused = fuse_descriptors(network, fpfh, 0.6)
    assert np.isfinite(fused).all()
    np.testing.assert_allclose(np.linalg.norm(fused, axis=1), [0.8, 1.0], atol=1e-6)


def test_registration_keypoints_are_the_voxel_centroids_of_the_points_the_network_describes(fused_checkpoint):
    from dbenet_core.model.inference import extract_features

    model = load_model(fused_checkpoint)
    cloud = synthetic_terrain(count=6000)
    first, described = extract_features(model, cloud, voxel_size=0.1)
    centroids, same = extract_features(model, cloud, voxel_size=0.1, keypoints="centroid")
    np.testing.assert_array_equal(described, same)
    voxels = np.floor(cloud / 0.1).astype(np.int64)
    _, inverse = np.unique(voxels, axis=0, return_inverse=True)
    means = {tuple(voxels[np.flatnonzero(inverse == row)[0]]): cloud[inverse == row].mean(axis=0)
             for row in range(inverse.max() + 1)}
    np.testing.assert_allclose(centroids, [means[tuple(v)] for v in np.floor(first / 0.1).astype(np.int64)], atol=1e-5)
    assert np.abs(centroids - first).max() > 0.01, "several points share a voxel: centroids differ from first points"
