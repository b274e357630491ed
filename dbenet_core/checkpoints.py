"""Checkpoints: the package's own format (safetensors + JSON), shipped models, and the import of
FCGF / IMFNet (MinkowskiEngine) ``.pth`` checkpoints.

Own format: ``<stem>.safetensors`` (tensors only, loaded without executing code) next to
``<stem>.json`` (``format``, ``version``, ``config`` = :meth:`ModelConfig.to_dict`, ``dtype``,
``provenance``).

ME key layout (FCGF ``ResUNetBN2C``, IMFNet): ``conv1.kernel`` [k^3, in, out], kernel-size-1 convs
``conv1_tr.kernel`` / ``final.kernel`` [in, out] (ME 0.5) or [1, in, out] (ME 0.4), ``final.bias``
[1, 32], batch norms ``norm1.bn.{weight,bias,running_mean,running_var,num_batches_tracked}``,
blocks ``block1.{conv1,norm1,conv2,norm2}.*``, IMFNet's attention
``attention_fusion.cross_attend_blocks.*``. ``.kernel`` maps to this package's ``.weight``; every
other name is kept. IMFNet's image branch has no counterpart and is ignored by name
(:data:`IGNORED_PREFIXES`: ``img_encoder.`` the image encoder, ``img_decoder.`` and
``fusion_attention.`` the image decoder and local image-point fusion of IMFNet's experimental
variant); a DataParallel ``module.`` prefix is stripped.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from dbenet_core import __version__
from dbenet_core.errors import InputError
from dbenet_core.json_files import read_format_json
from dbenet_core.model.config import ModelConfig, ModelConfigError
from dbenet_core.model.dbenet import FCGF, build_model

FORMAT_NAME = "dbenet-checkpoint"
FORMAT_VERSION = 1
WEIGHTS_DIR = Path(__file__).resolve().parent / "model" / "weights"
SHIPPED_MODELS = ("indoor", "outdoor")
IGNORED_PREFIXES = ("img_encoder.", "img_decoder.", "fusion_attention.")
STATE_DICT_WRAPPERS = ("state_dict", "model_state_dict", "model")
ImportKind = Literal["imfnet", "fcgf"]


class CheckpointError(InputError):
    """A checkpoint that cannot be read, is not shipped, or does not fit the network."""


@dataclass
class ImportReport:
    """Outcome of :func:`import_checkpoint`, by model key (``missing``) or checkpoint key (the rest).

    ``loaded``: copied; ``missing``: model tensors the checkpoint lacks (they keep their
    initialisation, e.g. all of ``kpfcn.*``); ``unexpected``: checkpoint keys with no model tensor;
    ``mismatched``: key -> (checkpoint shape, model shape), not copied; ``ignored``: IMFNet
    image-branch keys.
    """

    loaded: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: dict[str, tuple[tuple[int, ...], tuple[int, ...]]] = field(default_factory=dict)
    ignored: list[str] = field(default_factory=list)

    def summary(self) -> str:
        """One line per category with counts and (for problems) the keys."""
        kpfcn = [k for k in self.missing if k.startswith("kpfcn.")]
        other = [k for k in self.missing if not k.startswith("kpfcn.")]
        lines = [f"loaded {len(self.loaded)} tensors, ignored {len(self.ignored)} image-branch keys",
                 f"missing (keep their initialisation): {len(kpfcn)} KPFCN tensors, {len(other)} others {other}",
                 f"unexpected: {self.unexpected}",
                 f"mismatched shapes (checkpoint, model): {self.mismatched}"]
        return "\n".join(lines)


def _paths(path: str | Path) -> tuple[Path, Path]:
    stem = Path(path)
    if stem.suffix in (".safetensors", ".json"):
        stem = stem.with_suffix("")
    return stem.with_name(stem.name + ".safetensors"), stem.with_name(stem.name + ".json")


def save_checkpoint(
    model: FCGF, path: str | Path, *, provenance: dict | None = None, fp16: bool = False
) -> tuple[Path, Path]:
    """Write ``<stem>.safetensors`` and ``<stem>.json``; ``fp16`` halves floating tensors on disk."""
    weights_path, json_path = _paths(path)
    tensors = {}
    for key, tensor in model.state_dict().items():
        tensor = tensor.detach().to("cpu").contiguous()
        tensors[key] = tensor.half() if fp16 and tensor.is_floating_point() else tensor
    weights_path.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(weights_path))
    meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "dbenet_version": __version__,
            "config": model.config.to_dict(), "dtype": "float16" if fp16 else "float32",
            "provenance": provenance or {}}
    json_path.write_text(json.dumps(meta, indent=2) + "\n")
    return weights_path, json_path


def _read_metadata(json_path: Path) -> dict[str, Any]:
    if not json_path.is_file():
        raise CheckpointError(f"checkpoint metadata {json_path} not found (expected next to the .safetensors)")
    return read_format_json(json_path, FORMAT_NAME, FORMAT_VERSION, CheckpointError)


def _metadata_of(name_or_path: str | Path) -> dict[str, Any]:
    stem = WEIGHTS_DIR / str(name_or_path) if str(name_or_path) in SHIPPED_MODELS else name_or_path
    return _read_metadata(_paths(stem)[1])


def read_provenance(name_or_path: str | Path) -> dict[str, Any]:
    """The ``provenance`` record of a shipped model name or a checkpoint path (empty when absent)."""
    return _metadata_of(name_or_path).get("provenance", {})


def model_config(name_or_path: str | Path) -> ModelConfig:
    """The network configuration of a shipped model name or a checkpoint path (its JSON's
    ``config``), read without loading the weights (a checkpoint path must have them beside it);
    lengths in metres."""
    if str(name_or_path) not in SHIPPED_MODELS:
        model_files(name_or_path)  # a missing checkpoint is named by its weights, as load_model names it
    try:
        return ModelConfig.from_dict(_metadata_of(name_or_path)["config"])
    except (ModelConfigError, KeyError, TypeError) as error:
        raise CheckpointError(f"the metadata of model {str(name_or_path)!r} holds an invalid model "
                              f"configuration: {error}") from None


def model_files(name_or_path: str | Path) -> tuple[Path, Path]:
    """The (``.safetensors`` weights, ``.json`` metadata) files of a shipped model name (``indoor``,
    ``outdoor``: in :data:`WEIGHTS_DIR`) or of a checkpoint path (with or without its suffix), as
    :func:`load_model` reads them. Raises :class:`CheckpointError` when the weights file is absent."""
    if str(name_or_path) in SHIPPED_MODELS:
        weights_path, json_path = _paths(WEIGHTS_DIR / str(name_or_path))
        if not weights_path.is_file():
            raise CheckpointError(
                f"the {name_or_path!r} weights are not shipped yet ({weights_path} is absent); "
                "train them (DESIGN 2.5) or pass the path of a checkpoint"
            )
    else:
        weights_path, json_path = _paths(name_or_path)
        if not weights_path.is_file():
            raise CheckpointError(f"checkpoint weights {weights_path} not found; shipped names are {SHIPPED_MODELS}")
    return weights_path, json_path


def load_model(name_or_path: str | Path, device: str | torch.device = "cpu") -> FCGF:
    """The network of a shipped model name (``indoor``, ``outdoor``) or of a checkpoint path, in eval
    mode on ``device``. Raises :class:`CheckpointError` for an unknown or unavailable device."""
    device = validate_device(device)
    weights_path, json_path = model_files(name_or_path)
    model = build_model(model_config(json_path))
    try:
        tensors = load_file(str(weights_path))
    except (SafetensorError, OSError) as error:
        raise CheckpointError(f"cannot read {weights_path}: {error}") from None
    expected = model.state_dict()
    missing, unexpected = sorted(set(expected) - set(tensors)), sorted(set(tensors) - set(expected))
    mismatched = [k for k in set(expected) & set(tensors) if expected[k].shape != tensors[k].shape]
    if missing or unexpected or mismatched:
        raise CheckpointError(f"{weights_path} does not fit its configuration: missing {missing}, "
                              f"unexpected {unexpected}, mismatched shapes {sorted(mismatched)}")
    non_finite = sorted(k for k, t in tensors.items() if t.is_floating_point() and not torch.isfinite(t).all())
    if non_finite:
        raise CheckpointError(f"{weights_path} holds NaN or infinite values in {len(non_finite)} tensor(s): "
                              f"{', '.join(non_finite[:5])}{', ...' if len(non_finite) > 5 else ''}")
    model.load_state_dict({k: t.to(expected[k].dtype) for k, t in tensors.items()})
    return model.to(device).eval()


def validate_device(device: str | torch.device) -> torch.device:
    """``device`` parsed as a :class:`torch.device`; raises :class:`CheckpointError` when the name is
    not a device or names CUDA on a machine where CUDA is not available."""
    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError) as error:
        raise CheckpointError(f"{device!r} is not a torch device (e.g. 'cpu', 'cuda', 'cuda:0'): {error}") from None
    if parsed.type == "cuda":
        if not torch.cuda.is_available():
            raise CheckpointError(f"device {device!r} asks for CUDA, which this machine / torch build lacks; use 'cpu'")
        if parsed.index is not None and parsed.index >= torch.cuda.device_count():
            raise CheckpointError(f"device {device!r}: only {torch.cuda.device_count()} CUDA device(s) are visible")
    return parsed


def _read_pth(path: Path, allow_unsafe_pickle: bool) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} not found")
    try:
        if allow_unsafe_pickle:  # the caller's explicit opt-in for a file they trust
            content = torch.load(path, map_location="cpu", weights_only=False)
        else:
            content = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        raise CheckpointError(
            f"{path} stores Python objects besides tensors (e.g. a training config), which only unsafe "
            "unpickling can read and which can execute code; if you trust the file, pass "
            f"allow_unsafe_pickle=True. Details: {str(error).splitlines()[0]}"
        ) from None
    except (RuntimeError, EOFError, OSError, ModuleNotFoundError, AttributeError) as error:
        raise CheckpointError(f"cannot read {path} as a PyTorch checkpoint: {error}") from None
    for wrapper in STATE_DICT_WRAPPERS:
        if isinstance(content, dict) and isinstance(content.get(wrapper), dict):
            content = content[wrapper]
            break
    if not isinstance(content, dict) or not all(isinstance(v, torch.Tensor) for v in content.values()):
        raise CheckpointError(f"{path} holds no state dict of tensors (looked for a top level or {STATE_DICT_WRAPPERS})")
    return content


def me_key_to_model_key(key: str) -> str:
    """This package's name of a MinkowskiEngine state-dict key (``module.`` stripped, ``.kernel`` -> ``.weight``)."""
    key = key.removeprefix("module.")
    return key[: -len(".kernel")] + ".weight" if key.endswith(".kernel") else key


def _fitted(source: torch.Tensor, target: torch.Tensor) -> torch.Tensor | None:
    """``source`` in ``target``'s shape, accepting ME's 2-D kernel-size-1 weights and 1-D biases; else None."""
    if source.shape == target.shape:
        return source
    if source.numel() == target.numel() and target.shape[0] == 1 and source.shape == target.shape[1:]:
        return source.reshape(target.shape)
    return None


def import_checkpoint(
    path: str | Path, kind: ImportKind, model: FCGF | None = None, allow_unsafe_pickle: bool = False
) -> tuple[FCGF, ImportReport]:
    """Copy the weights of an FCGF or IMFNet ``.pth`` checkpoint into ``model`` (DESIGN 2.5 transfer).

    Without ``model`` a network is built: ``kind="imfnet"`` -> indoor DBENet, ``kind="fcgf"`` ->
    indoor FCGF, with conv1's kernel size read from the checkpoint (FCGF used 7 indoors). The file is
    read with ``torch.load(weights_only=True)`` unless ``allow_unsafe_pickle``. Returns the model and
    an :class:`ImportReport` of every loaded, missing, unexpected, mismatched and ignored key.
    """
    if kind not in ("imfnet", "fcgf"):
        raise CheckpointError(f"unknown checkpoint kind {kind!r}; expected 'imfnet' or 'fcgf'")
    source = _read_pth(Path(path), allow_unsafe_pickle)
    report = ImportReport()
    mapped: dict[str, torch.Tensor] = {}
    for key, tensor in source.items():
        if key.removeprefix("module.").startswith(IGNORED_PREFIXES):
            report.ignored.append(key)
        else:
            mapped[me_key_to_model_key(key)] = tensor
    if model is None:
        conv1 = mapped.get("conv1.weight")
        kernel = round(conv1.shape[0] ** (1 / 3)) if conv1 is not None and conv1.ndim == 3 else 5
        config = ModelConfig.indoor("dbenet" if kind == "imfnet" else "fcgf")
        model = build_model(dataclasses.replace(config, conv1_kernel_size=kernel))
    targets = model.state_dict()
    reverse = {me_key_to_model_key(k): k for k in source}
    with torch.no_grad():
        for key, tensor in mapped.items():
            if key not in targets:
                report.unexpected.append(reverse[key])
                continue
            fitted = _fitted(tensor, targets[key])
            if fitted is None:
                report.mismatched[reverse[key]] = (tuple(tensor.shape), tuple(targets[key].shape))
                continue
            targets[key].copy_(fitted.to(targets[key].dtype))
            report.loaded.append(reverse[key])
    report.missing = [k for k in targets if k not in mapped]
    return model, report
