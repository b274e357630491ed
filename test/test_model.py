"""The DBENet / FCGF networks: outputs, invariances, parameter counts, freezing, extraction."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

from dbenet_core.model import FREEZE_STRATEGIES, ModelConfig, ModelConfigError, ModelInputError, build_model, prepare_batch
from dbenet_core.model.inference import extract_features

VOXEL = 1.0 / 32.0  # dyadic, so that whole-voxel translations are exact in float arithmetic


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def scene(rng: np.random.Generator, cells: int = 1500, voxel: float = VOXEL) -> np.ndarray:
    """Points on three box faces and a ball, one per occupied voxel, each well inside its voxel."""
    u = rng.uniform(0.0, 1.2, size=(cells, 2))
    face = rng.integers(0, 4, size=cells)
    points = np.zeros((cells, 3))
    points[face == 0] = np.c_[u[face == 0], np.zeros((face == 0).sum())]
    points[face == 1] = np.c_[u[face == 1, 0], np.zeros((face == 1).sum()), u[face == 1, 1]]
    points[face == 2] = np.c_[np.zeros((face == 2).sum()), u[face == 2]]
    ball = rng.normal(size=((face == 3).sum(), 3))
    points[face == 3] = 0.6 + 0.25 * ball / np.linalg.norm(ball, axis=1, keepdims=True)
    cells_xyz = np.unique(np.floor(points / voxel), axis=0)
    return (cells_xyz + rng.uniform(0.1, 0.9, size=cells_xyz.shape)) * voxel


def small_config(variant: str = "dbenet") -> ModelConfig:
    return dataclasses.replace(ModelConfig.indoor(variant), voxel_size=VOXEL, kp_first_subsampling_dl=VOXEL)


@pytest.fixture(scope="module")
def clouds() -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [scene(rng), scene(rng, cells=1000)]


@pytest.fixture(scope="module")
def dbenet():
    torch.manual_seed(0)
    return build_model(small_config()).eval()


def test_outputs_are_unit_descriptors_one_per_voxel(dbenet, clouds):
    batch = prepare_batch(clouds, dbenet.config)
    with torch.no_grad():
        out = dbenet(batch)
    sizes = [len(np.unique(np.floor(c / VOXEL), axis=0)) for c in clouds]
    assert out.features.shape == (sum(sizes), 32)
    torch.testing.assert_close(out.features.norm(dim=1), torch.ones(sum(sizes)))
    assert torch.equal(torch.bincount(out.batch), torch.tensor(sizes))
    np.testing.assert_array_equal(np.floor(out.points.numpy() / VOXEL), batch.coords[:, 1:].numpy())
    assert out.fused is not None and out.fused.shape[1] == 256
    assert len(out.fused) == int(batch.kpfcn.lengths[-1].sum()), "dl = voxel: one KPFCN point per stride-8 voxel"


def test_eval_forward_is_deterministic_and_per_cloud(dbenet, clouds):
    with torch.no_grad():
        pair = dbenet(prepare_batch(clouds, dbenet.config))
        again = dbenet(prepare_batch(clouds, dbenet.config))
        alone = dbenet(prepare_batch(clouds[:1], dbenet.config))
    assert torch.equal(pair.features, again.features)
    first = pair.batch == 0
    torch.testing.assert_close(pair.features[first], alone.features, atol=1e-5, rtol=0)


@pytest.mark.parametrize("variant", ["dbenet", "fcgf"])
def test_features_are_invariant_to_whole_coarse_voxel_translations(variant, clouds):
    torch.manual_seed(0)
    model = build_model(small_config(variant)).eval()
    shift = 8 * VOXEL * np.array([3.0, -2.0, 5.0])
    keypoints, features = extract_features(model, clouds[0])
    moved_keypoints, moved_features = extract_features(model, clouds[0] + shift)
    np.testing.assert_allclose(moved_keypoints, keypoints + shift, atol=1e-5)
    np.testing.assert_allclose(moved_features, features, atol=1e-4)


def test_fcgf_variant_has_no_fusion(clouds):
    model = build_model(small_config("fcgf")).eval()
    assert not hasattr(model, "kpfcn") and not hasattr(model, "attention_fusion")
    batch = prepare_batch(clouds[:1], model.config)
    assert batch.kpfcn is None
    with torch.no_grad():
        out = model(batch)
    assert out.fused is None and out.features.shape[1] == 32


def count(parameters) -> int:
    return sum(p.numel() for p in parameters)


def test_parameter_counts_match_the_paper_architecture():
    model = build_model(ModelConfig.indoor())
    sfcn = count(model.encoder_parameters()) + count(model.decoder_parameters())
    attention, kpfcn = count(model.attention_parameters()), count(model.kpfcn_parameters())
    print(f"SFCN {sfcn:,}  attention {attention:,}  KPFCN {kpfcn:,}  total {count(model.parameters()):,}")
    assert abs(sfcn - 8.8e6) / 8.8e6 < 0.10
    layer_norms = 2 * 2 * 256 + 2 * 128  # LN_256 twice, LN_128 once
    attend = 256 * 128 + 128 * 256 + 128 * 256 + 256
    feed_forward = 256 * 2048 + 2048 + 1024 * 256 + 256
    assert attention == layer_norms + attend + feed_forward
    assert count(model.parameters()) == sfcn + attention + kpfcn
    fcgf = build_model(ModelConfig.indoor("fcgf"))
    assert count(fcgf.parameters()) == sfcn


def batch_norm_buffers(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in module.named_buffers()}


@pytest.mark.parametrize("strategy", [s for s in FREEZE_STRATEGIES if s != "none"])
def test_frozen_groups_do_not_move_in_a_training_step(strategy, dbenet, clouds):
    model = copy.deepcopy(dbenet)
    model.set_freeze(strategy)
    model.train()
    groups = {"encoder", "decoder", "attention", "kpfcn"}
    frozen = set(FREEZE_STRATEGIES[strategy])
    before = {g: ([p.clone() for p in model.group_parameters(g)],
                  [batch_norm_buffers(m) for m in model.group_modules(g)]) for g in groups}
    optimiser = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.1)
    out = model(prepare_batch(clouds[:1], model.config))
    (out.features[:, 0].sum() + out.fused.square().mean()).backward()
    optimiser.step()
    for group in groups:
        parameters = list(model.group_parameters(group))
        buffers = [batch_norm_buffers(m) for m in model.group_modules(group)]
        if group in frozen:
            assert all(p.grad is None for p in parameters)
            assert all(torch.equal(a, b) for a, b in zip(parameters, before[group][0]))
            assert all(torch.equal(b[k], a[k]) for a, b in zip(before[group][1], buffers) for k in a)
        else:
            assert any(not torch.equal(a, b) for a, b in zip(parameters, before[group][0])), group
    assert model.training


def test_freeze_rejects_unknown_or_unavailable_strategies():
    with pytest.raises(ModelConfigError, match="unknown freeze strategy"):
        build_model(small_config()).set_freeze("everything")
    with pytest.raises(ModelConfigError, match="lacks"):
        build_model(small_config("fcgf")).set_freeze("encoder+attention")


@pytest.mark.parametrize(
    "cloud, message",
    [(np.zeros((0, 3)), "empty"), (np.zeros((10, 2)), "shape"), (np.full((4, 3), np.nan), "NaN")],
)
def test_bad_clouds_are_refused(cloud, message):
    with pytest.raises(ModelInputError, match=message):
        prepare_batch([cloud], small_config())


def test_extract_features_keeps_model_mode_and_honours_voxel_size(dbenet, clouds):
    model = copy.deepcopy(dbenet).train()
    keypoints, features = extract_features(model, clouds[1].astype(np.float32))
    assert model.training
    assert keypoints.dtype == features.dtype == np.float32
    assert features.shape == (len(keypoints), 32)
    coarse_keypoints, coarse_features = extract_features(model, 2.0 * clouds[1], voxel_size=2 * VOXEL)
    np.testing.assert_allclose(coarse_keypoints, 2.0 * keypoints, atol=1e-5)
    np.testing.assert_allclose(coarse_features, features, atol=1e-4)
    with pytest.raises(ModelInputError, match="voxel_size"):
        extract_features(model, clouds[1], voxel_size=0.0)


def test_config_presets_round_trip_and_bad_values_are_refused():
    outdoor = ModelConfig.outdoor()
    assert (outdoor.voxel_size, outdoor.kp_first_subsampling_dl) == (0.3, 0.3)
    assert ModelConfig.from_dict(outdoor.to_dict()) == outdoor
    with pytest.raises(ModelConfigError, match="unknown model configuration keys"):
        ModelConfig.from_dict({**outdoor.to_dict(), "depth": 3})
    with pytest.raises(ModelConfigError, match="variant"):
        ModelConfig(variant="pointnet")
    with pytest.raises(ModelConfigError, match="neighbor_limits"):
        ModelConfig(neighbor_limits=[30, 30])
    with pytest.raises(ModelConfigError, match="conv1_kernel_size"):
        ModelConfig(conv1_kernel_size=4)
    with pytest.raises(ModelConfigError, match="sfcn_width"):
        ModelConfig(sfcn_width=0.0)
    with pytest.raises(ModelConfigError, match="kpfcn_width"):
        ModelConfig(kpfcn_width=-0.5)
