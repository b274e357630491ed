"""The files of a training run that a resume reads: ``checkpoint.safetensors`` + ``.json`` (own
model format) and ``training_state.pt`` (optimizer, scheduler, step, torch RNG; loads with
``weights_only=True``)."""

from __future__ import annotations

from pathlib import Path

import torch

from dbenet_core.checkpoints import load_model, save_checkpoint
from dbenet_core.training.distributed import unwrap
from dbenet_core.training.train_config import TrainConfig, TrainingError

STATE_FILE = "training_state.pt"
CHECKPOINT_FILE = "checkpoint.safetensors"


def save_state(config: TrainConfig, model, optimizer, scheduler, step: int) -> None:
    """Checkpoint (own format) + optimizer / scheduler / step state; written atomically."""
    out = Path(config.out)
    save_checkpoint(unwrap(model), out / CHECKPOINT_FILE,
                    provenance={"training": config.to_dict(), "step": step})
    state = {"step": step, "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
             "torch_rng": torch.get_rng_state(), "variant": config.variant, "preset": config.preset}
    temporary = out / (STATE_FILE + ".tmp")
    torch.save(state, temporary)
    temporary.replace(out / STATE_FILE)


def load_state(config: TrainConfig) -> tuple[torch.nn.Module, dict]:
    """Model and training state of a resumed run; raises :class:`TrainingError` when there is none."""
    out = Path(config.out)
    if not (out / STATE_FILE).is_file() or not (out / CHECKPOINT_FILE).is_file():
        raise TrainingError(f"--resume: no {STATE_FILE} + {CHECKPOINT_FILE} under {out}")
    state = torch.load(out / STATE_FILE, weights_only=True)
    if (state["variant"], state["preset"]) != (config.variant, config.preset):
        raise TrainingError(f"--resume: {out} holds a {state['preset']} {state['variant']} run, not "
                            f"{config.preset} {config.variant}")
    model = load_model(str(out / CHECKPOINT_FILE))
    model.set_freeze(config.freeze)
    return model.to(config.device), state
