"""Own checkpoint format, shipped names, and the import of FCGF / IMFNet (MinkowskiEngine) checkpoints."""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from dbenet_core import checkpoints
from dbenet_core.cli import main as dbenet
from dbenet_core.checkpoints import CheckpointError, import_checkpoint, load_model, save_checkpoint
from dbenet_core.model import ModelConfig, build_model, prepare_batch

pytestmark = pytest.mark.usefixtures("one_torch_thread")

VOXEL = 1.0 / 32.0


@pytest.fixture(scope="module")
def cloud() -> np.ndarray:
    rng = np.random.default_rng(0)
    u = rng.uniform(0.0, 1.0, size=(1500, 2))
    return np.c_[u, 0.3 * np.sin(3 * u[:, 0])]


def config(variant: str = "dbenet", conv1_kernel_size: int = 5) -> ModelConfig:
    base = ModelConfig.indoor(variant)
    return dataclasses.replace(base, voxel_size=VOXEL, kp_first_subsampling_dl=VOXEL, conv1_kernel_size=conv1_kernel_size)


def descriptors(model, cloud) -> torch.Tensor:
    with torch.no_grad():
        return model.eval()(prepare_batch([cloud], model.config)).features


def me_resunetbn2c_layout(conv1_kernel_size: int, me_version: str) -> dict[str, tuple[int, ...]]:
    """Key -> shape of MinkowskiEngine's FCGF ResUNetBN2C state dict (in_channels 1, out 32)."""
    layout: dict[str, tuple[int, ...]] = {}

    def conv(name, k, c_in, c_out):
        layout[f"{name}.kernel"] = (c_in, c_out) if k == 1 and me_version == "0.5" else (k**3, c_in, c_out)

    def norm(name, c):
        for suffix in ("weight", "bias", "running_mean", "running_var"):
            layout[f"{name}.bn.{suffix}"] = (c,)
        layout[f"{name}.bn.num_batches_tracked"] = ()

    def block(name, c):
        conv(f"{name}.conv1", 3, c, c), norm(f"{name}.norm1", c), conv(f"{name}.conv2", 3, c, c), norm(f"{name}.norm2", c)

    widths = [1, 32, 64, 128, 256]
    for i in range(1, 5):
        conv(f"conv{i}", conv1_kernel_size if i == 1 else 3, widths[i - 1], widths[i])
        norm(f"norm{i}", widths[i]), block(f"block{i}", widths[i])
    for i, (c_in, c_out) in {4: (256, 128), 3: (256, 64), 2: (128, 64)}.items():
        conv(f"conv{i}_tr", 3, c_in, c_out), norm(f"norm{i}_tr", c_out), block(f"block{i}_tr", c_out)
    conv("conv1_tr", 1, 96, 64)
    conv("final", 1, 64, 32)
    layout["final.bias"] = (1, 32)
    return layout


def imfnet_attention_layout(context_dim: int = 128) -> dict[str, tuple[int, ...]]:
    prefix = "attention_fusion.cross_attend_blocks"
    return {
        f"{prefix}.0.norm.weight": (256,), f"{prefix}.0.norm.bias": (256,),
        f"{prefix}.0.norm_context.weight": (context_dim,), f"{prefix}.0.norm_context.bias": (context_dim,),
        f"{prefix}.0.fn.to_q.weight": (128, 256), f"{prefix}.0.fn.to_kv.weight": (256, context_dim),
        f"{prefix}.0.fn.to_out.weight": (256, 128), f"{prefix}.0.fn.to_out.bias": (256,),
        f"{prefix}.1.norm.weight": (256,), f"{prefix}.1.norm.bias": (256,),
        f"{prefix}.1.fn.net.0.weight": (2048, 256), f"{prefix}.1.fn.net.0.bias": (2048,),
        f"{prefix}.1.fn.net.2.weight": (256, 1024), f"{prefix}.1.fn.net.2.bias": (256,),
    }


IMAGE_ENCODER_LAYOUT = {"img_encoder.conv1.weight": (64, 3, 7, 7), "img_encoder.bn1.running_mean": (64,)}


def random_state(layout: dict[str, tuple[int, ...]], seed: int = 0) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    state = {}
    for key, shape in layout.items():
        if key.endswith("num_batches_tracked"):
            state[key] = torch.tensor(7)
        elif key.endswith("running_var"):
            state[key] = torch.rand(shape, generator=generator) + 0.5
        else:
            state[key] = 0.1 * torch.randn(shape, generator=generator)
    return state


def module_tensor(model, me_key: str) -> torch.Tensor:
    """The model tensor an ME key names, found by attribute path (ME's ``kernel`` is ``weight``)."""
    *path, leaf = me_key.split(".")
    module = model
    for name in path:
        module = getattr(module, name)
    return getattr(module, "weight" if leaf == "kernel" else leaf)


def set_directly(model, state: dict[str, torch.Tensor]) -> None:
    """Assign ME tensors to the modules they belong to, by attribute path (no key mapping code)."""
    with torch.no_grad():
        for key, value in state.items():
            target = module_tensor(model, key)
            target.copy_(value.reshape(target.shape))


def test_save_and_load_round_trip(tmp_path, cloud):
    torch.manual_seed(0)
    model = build_model(config())
    weights, meta = save_checkpoint(model, tmp_path / "run", provenance={"stage": "test"})
    assert weights.name == "run.safetensors" and meta.name == "run.json"
    record = json.loads(meta.read_text())
    assert record["config"] == model.config.to_dict() and record["provenance"] == {"stage": "test"}
    loaded = load_model(weights)
    assert not loaded.training and loaded.config == model.config
    assert torch.equal(descriptors(loaded, cloud), descriptors(model, cloud))


def test_fp16_checkpoint_is_smaller_and_close(tmp_path, cloud):
    torch.manual_seed(0)
    model = build_model(config("fcgf"))
    full, _ = save_checkpoint(model, tmp_path / "full")
    half, _ = save_checkpoint(model, tmp_path / "half", fp16=True)
    assert half.stat().st_size < 0.6 * full.stat().st_size
    loaded = load_model(tmp_path / "half.json")
    assert next(loaded.parameters()).dtype == torch.float32
    torch.testing.assert_close(descriptors(loaded, cloud), descriptors(model, cloud), atol=2e-2, rtol=0)


def test_shipped_names_load_from_the_weights_folder(tmp_path, monkeypatch, cloud):
    monkeypatch.setattr(checkpoints, "WEIGHTS_DIR", tmp_path)
    with pytest.raises(CheckpointError, match="not shipped yet"):
        load_model("indoor")
    model = build_model(config())
    save_checkpoint(model, tmp_path / "indoor")
    assert torch.equal(descriptors(load_model("indoor"), cloud), descriptors(model, cloud))


def test_broken_checkpoints_are_refused(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_model(tmp_path / "absent")
    weights, meta = save_checkpoint(build_model(config("fcgf")), tmp_path / "net")
    record = json.loads(meta.read_text())
    record["config"]["variant"] = "dbenet"
    meta.write_text(json.dumps(record))
    with pytest.raises(CheckpointError, match="does not fit"):
        load_model(weights)
    meta.write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_model(weights)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal of CUDA where CUDA is unavailable")
def test_unavailable_or_unknown_devices_are_refused(tmp_path):
    weights, _ = save_checkpoint(build_model(config("fcgf")), tmp_path / "net")
    with pytest.raises(CheckpointError, match="CUDA"):
        load_model(weights, device="cuda")
    with pytest.raises(CheckpointError, match="not a torch device"):
        load_model(weights, device="gpu0")
    assert next(load_model(weights, device=torch.device("cpu")).parameters()).device.type == "cpu"


@pytest.mark.parametrize("me_version", ["0.4", "0.5"])
def test_fcgf_layout_lands_in_place(tmp_path, cloud, me_version):
    layout = me_resunetbn2c_layout(conv1_kernel_size=7, me_version=me_version)
    state = random_state(layout)
    path = tmp_path / "fcgf.pth"
    torch.save({"state_dict": {f"module.{k}": v for k, v in state.items()}, "epoch": 3}, path)
    model, report = import_checkpoint(path, kind="fcgf")
    assert model.config.conv1_kernel_size == 7
    assert sorted(report.loaded) == sorted(f"module.{k}" for k in layout)
    assert report.missing == [] and report.unexpected == [] and report.mismatched == {} and report.ignored == []
    for key, value in state.items():
        assert torch.equal(module_tensor(model, key).reshape(value.shape), value), key
    assert torch.equal(model.conv1.weight[17], state["conv1.kernel"][17]), "kernel offsets keep their order"
    reference = build_model(model.config)
    set_directly(reference, state)
    assert torch.equal(descriptors(model, cloud), descriptors(reference, cloud))


def test_imfnet_layout_transfers_sfcn_and_attention(tmp_path, cloud):
    layout = {**me_resunetbn2c_layout(5, "0.5"), **imfnet_attention_layout(), **IMAGE_ENCODER_LAYOUT}
    state = random_state(layout, seed=1)
    path = tmp_path / "imfnet.pth"
    torch.save(state, path)
    torch.manual_seed(0)
    model, report = import_checkpoint(path, kind="imfnet")
    assert sorted(report.ignored) == sorted(IMAGE_ENCODER_LAYOUT)
    assert report.unexpected == [] and report.mismatched == {}
    assert report.missing and all(k.startswith("kpfcn.") for k in report.missing)
    assert len(report.loaded) == len(layout) - len(IMAGE_ENCODER_LAYOUT)
    to_kv = model.attention_fusion.cross_attend_blocks[0].fn.to_kv.weight
    assert torch.equal(to_kv, state["attention_fusion.cross_attend_blocks.0.fn.to_kv.weight"])
    torch.manual_seed(0)
    reference = build_model(model.config)
    set_directly(reference, {k: v for k, v in state.items() if k not in IMAGE_ENCODER_LAYOUT})
    assert torch.equal(descriptors(model, cloud), descriptors(reference, cloud))


def test_mismatched_and_unexpected_keys_are_reported(tmp_path):
    layout = {**me_resunetbn2c_layout(5, "0.5"), **imfnet_attention_layout(context_dim=64)}
    layout["extra_head.weight"] = (4, 4)
    path = tmp_path / "other.pth"
    torch.save({"model": random_state(layout)}, path)
    model = build_model(config())
    before = model.attention_fusion.cross_attend_blocks[0].fn.to_kv.weight.clone()
    _, report = import_checkpoint(path, kind="imfnet", model=model)
    key = "attention_fusion.cross_attend_blocks.0.fn.to_kv.weight"
    assert report.mismatched[key] == ((256, 64), (256, 128))
    assert "attention_fusion.cross_attend_blocks.0.norm_context.weight" in report.mismatched
    assert report.unexpected == ["extra_head.weight"]
    assert torch.equal(model.attention_fusion.cross_attend_blocks[0].fn.to_kv.weight, before)
    assert "mismatched" in report.summary()


def test_pickled_objects_need_an_explicit_opt_in(tmp_path):
    state = random_state(me_resunetbn2c_layout(5, "0.5"))
    path = tmp_path / "with_config.pth"
    torch.save({"state_dict": state, "config": argparse.Namespace(voxel_size=0.025)}, path)
    with pytest.raises(CheckpointError, match="allow_unsafe_pickle=True"):
        import_checkpoint(path, kind="fcgf")
    model, report = import_checkpoint(path, kind="fcgf", allow_unsafe_pickle=True)
    assert report.missing == [] and len(report.loaded) == len(state)


def test_non_checkpoints_are_refused(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        import_checkpoint(tmp_path / "absent.pth", kind="fcgf")
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError):
        import_checkpoint(garbage, kind="fcgf")
    torch.save([1, 2, 3], tmp_path / "list.pth")
    with pytest.raises(CheckpointError, match="no state dict"):
        import_checkpoint(tmp_path / "list.pth", kind="fcgf")
    with pytest.raises(CheckpointError, match="unknown checkpoint kind"):
        import_checkpoint(garbage, kind="spconv")


def test_a_narrower_network_travels_in_its_json_and_is_not_confused_with_the_default(tmp_path, cloud):
    """``sfcn_width`` / ``kpfcn_width`` 0.5: a quarter of the parameters, saved and loaded with its
    own configuration; its weights forced into the default (FCGF-wide) layout are refused."""
    torch.manual_seed(0)
    narrow = build_model(dataclasses.replace(config(), sfcn_width=0.5, kpfcn_width=0.5))
    wide = build_model(config())
    ratio = sum(p.numel() for p in narrow.parameters()) / sum(p.numel() for p in wide.parameters())
    assert 0.2 < ratio < 0.3
    weights, meta = save_checkpoint(narrow, tmp_path / "narrow")
    loaded = load_model(weights)
    assert loaded.config.sfcn_width == 0.5 and loaded.config.kpfcn_width == 0.5
    assert torch.equal(descriptors(loaded, cloud), descriptors(narrow, cloud))
    record = json.loads(meta.read_text())
    record["config"].update(sfcn_width=1.0, kpfcn_width=1.0)
    meta.write_text(json.dumps(record))
    with pytest.raises(CheckpointError, match="mismatched shapes"):
        load_model(weights)


def tiny_fcgf() -> torch.nn.Module:
    """The smallest network a checkpoint can hold: FCGF layout at a tenth of the width."""
    torch.manual_seed(0)
    return build_model(dataclasses.replace(config("fcgf"), sfcn_width=0.1))


@pytest.mark.parametrize("edit, field", [({"sfcn_width": 1e6}, "sfcn_width"),
                                         ({"neighbor_limits": [1e9, 36, 36, 37]}, "neighbor_limits")])
def test_oversized_model_json_is_refused_before_building(tmp_path, monkeypatch, edit, field):
    """A sidecar JSON asking for a network of 8-16 GB is refused by its configuration's bounds,
    before any layer is built, and ``dbenet register --model`` exits 2 with one line."""
    weights, meta = save_checkpoint(tiny_fcgf(), tmp_path / "tiny")
    record = json.loads(meta.read_text())
    record["config"].update(edit)
    meta.write_text(json.dumps(record))
    built = []
    monkeypatch.setattr(checkpoints, "build_model", lambda *args: built.append(args))
    with pytest.raises(CheckpointError, match=field):
        load_model(weights)
    assert not built
    monkeypatch.undo()
    cloud_path = tmp_path / "cloud.npy"
    rng = np.random.default_rng(0)
    np.save(cloud_path, rng.uniform(0.0, 2.0, size=(3000, 3)))
    result = subprocess.run([sys.executable, "-m", "dbenet_core.cli", "register", str(cloud_path), str(cloud_path),
                             "--model", str(weights), "--preset", "indoor"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 2, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and field in result.stderr


def test_non_finite_weights_are_refused_by_name(tmp_path, capsys):
    model = tiny_fcgf()
    with torch.no_grad():
        model.state_dict()["conv1.weight"].view(-1)[3] = float("nan")
    weights, _ = save_checkpoint(model, tmp_path / "nan")
    with pytest.raises(CheckpointError, match=r"NaN.*conv1\.weight$"):
        load_model(weights)
    cloud_path = tmp_path / "cloud.npy"
    np.save(cloud_path, np.random.default_rng(0).uniform(0.0, 2.0, size=(3000, 3)))
    code = dbenet(["register", str(cloud_path), str(cloud_path), "--model", str(weights), "--preset", "indoor"])
    error = capsys.readouterr().err.strip()
    assert code == 2 and len(error.splitlines()) == 1 and "conv1.weight" in error
