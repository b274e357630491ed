"""The voxel size from the model: presets take their model's (its JSON), ``with_model`` a checkpoint's,
and the ``dbenet`` descriptor refuses a config / model voxel mismatch unless ``descriptor.rescale``."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch

from dbenet_core import checkpoints
from dbenet_core.checkpoints import CheckpointError, model_config, save_checkpoint
from dbenet_core.config import ConfigError, DescriptorConfig
from dbenet_core.descriptors import DescriptorError
from dbenet_core.features import compute_features
from dbenet_core.model import ModelConfig, build_model
from dbenet_core.presets import preset, with_model, with_voxel_size

from terrain import fpfh_config, synthetic_terrain

MODEL_VOXEL = 0.1


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A random network trained (so its JSON says) at 0.1 m voxels."""
    torch.manual_seed(0)
    config = dataclasses.replace(ModelConfig.indoor(), voxel_size=MODEL_VOXEL, kp_first_subsampling_dl=MODEL_VOXEL)
    weights_path, _ = save_checkpoint(build_model(config), tmp_path_factory.mktemp("voxel") / "net")
    return str(weights_path)


def dbenet_at(voxel: float, model: str, rescale: bool = False):
    config = with_voxel_size(fpfh_config(), voxel)
    return config.replace(descriptor=dataclasses.replace(config.descriptor, name="dbenet", model=model,
                                                         fpfh_weight=0.0, rescale=rescale))


def test_presets_take_the_voxel_their_shipped_model_was_trained_at(tmp_path, monkeypatch):
    for name in ("indoor", "outdoor"):
        assert preset(name).voxel_size == model_config(name).voxel_size
    for name in checkpoints.SHIPPED_MODELS:  # the same weights, their JSON saying 0.5 m
        shutil.copy(checkpoints.WEIGHTS_DIR / f"{name}.safetensors", tmp_path)
        record = json.loads((checkpoints.WEIGHTS_DIR / f"{name}.json").read_text())
        record["config"]["voxel_size"] = 0.5
        (tmp_path / f"{name}.json").write_text(json.dumps(record))
    monkeypatch.setattr(checkpoints, "WEIGHTS_DIR", tmp_path)
    assert preset("indoor").voxel_size == preset("outdoor").voxel_size == 0.5
    assert preset("indoor").ransac_distance == pytest.approx(1.5 * 0.5), "voxel-relative distances follow"


def test_with_model_takes_the_checkpoints_voxel_unless_one_is_given(checkpoint):
    moved = with_model(preset("outdoor"), checkpoint)
    assert moved.descriptor.model == checkpoint and moved.voxel_size == MODEL_VOXEL
    assert moved.voxel.max_range == preset("outdoor").voxel.max_range, "the rest of the preset is kept"
    assert with_model(preset("outdoor"), checkpoint, voxel_size=0.2).voxel_size == 0.2


def test_a_voxel_other_than_the_models_is_refused_unless_rescaling_is_asked_for(checkpoint):
    cloud = synthetic_terrain(count=3000)
    with pytest.raises(DescriptorError, match=r"trained at 0.1 m voxels but the voxel size is 0.2 m.*rescale"):
        compute_features(cloud, dbenet_at(0.2, checkpoint))
    same = compute_features(cloud, dbenet_at(MODEL_VOXEL, checkpoint))
    rescaled = compute_features(cloud, dbenet_at(0.2, checkpoint, rescale=True))
    assert len(rescaled.keypoints) < len(same.keypoints), "described at the coarser voxel, as asked"


def test_the_fpfh_descriptor_has_no_model_voxel_to_match():
    features = compute_features(synthetic_terrain(count=3000), with_voxel_size(fpfh_config(), 0.2))
    assert len(features.keypoints) > 0


def test_unreadable_model_metadata_and_a_non_boolean_rescale_are_refused(tmp_path, checkpoint):
    weights = tmp_path / "broken.safetensors"
    shutil.copy(checkpoint, weights)
    (tmp_path / "broken.json").write_text(json.dumps({"format": "dbenet-checkpoint", "version": 1,
                                                      "config": {"voxel_size": -1.0}}))
    with pytest.raises(CheckpointError, match="invalid model configuration"):
        with_model(preset("indoor"), str(weights))
    with pytest.raises(CheckpointError, match="not found"):
        model_config(tmp_path / "absent")
    with pytest.raises(ConfigError, match="descriptor.rescale must be true or false"):
        DescriptorConfig(rescale="yes")


def test_the_node_parameter_model_brings_its_voxel_and_rescale_lets_another_through(checkpoint):
    from dbenet_ros.params import ParameterError, node_parameters

    assert node_parameters("outdoor", {"model": checkpoint}).registration.voxel_size == MODEL_VOXEL
    given = node_parameters("outdoor", {"model": checkpoint, "voxel_size": 0.2, "rescale": True}).registration
    assert given.voxel_size == 0.2 and given.descriptor.rescale
    fpfh = node_parameters("outdoor", {"model": "/no/such/model", "descriptor": "fpfh"}).registration
    assert fpfh.voxel_size == preset("outdoor").voxel_size, "FPFH reads no model"
    with pytest.raises(ParameterError, match="parameter 'model'.*not found"):
        node_parameters("outdoor", {"model": "/no/such/model"})


def test_the_command_line_model_brings_its_voxel_and_a_mismatch_exits_2_without_rescale(checkpoint, tmp_path, capsys):
    from dbenet_core.cli import build_parser, config_from_args, main

    def config_of(*options: str):
        return config_from_args(build_parser().parse_args(["register", "a.ply", "b.ply", "--preset", "outdoor", *options]))

    assert config_of("--model", checkpoint).voxel_size == MODEL_VOXEL
    assert config_of("--model", checkpoint, "--voxel", "0.2", "--rescale").descriptor.rescale
    cloud = tmp_path / "cloud.npy"
    np.save(cloud, synthetic_terrain(count=3000))
    assert main(["register", str(cloud), str(cloud), "--preset", "outdoor", "--model", checkpoint, "--voxel", "0.2"]) == 2
    assert "trained at 0.1 m voxels" in capsys.readouterr().err
