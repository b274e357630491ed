"""The two-stage recipe of the shipped ``indoor`` / ``outdoor`` weights (DESIGN 2.5).

Stage 1 trains the FCGF-only network (SFCN encoder + decoder) from scratch. Its weights are then
written as a MinkowskiEngine-layout ``.pth`` (the layout of IMFNet / FCGF releases) and stage 2
builds DBENet and imports that file through :func:`dbenet_core.checkpoints.import_checkpoint`
(``kind="imfnet"``), exactly as a user's IMFNet checkpoint would be transferred; the encoder and
decoder are frozen and KPFCN + attention are trained. The stage-2 model is stored as fp16
safetensors + JSON.

Usage::

    python -m dbenet_core.training.recipes indoor --root DATA --val-root VAL --out runs/indoor \
        --stage1-steps 2000 --stage2-steps 1000 [--ship dbenet_core/model/weights]

Each stage resumes from its own checkpoint when its run folder holds one, so the command can be
repeated after an interruption.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from dbenet_core.checkpoints import load_model, save_checkpoint
from dbenet_core.sparse import SparseConv3d
from dbenet_core.training.provenance import config_provenance
from dbenet_core.training.run_state import STATE_FILE
from dbenet_core.training.train_config import TrainConfig
from dbenet_core.training.trainer import TrainResult, train

DATASET_OF_PRESET = {"indoor": "threedmatch", "outdoor": "kitti"}
TRANSFER_FREEZE = "encoder+decoder"


@dataclass
class RecipeConfig:
    """The two-stage recipe: ``training`` holds the options both stages share (data, batch, lr, crop,
    validation, threads, seed, device; its ``out``, ``steps``, ``variant``, ``init`` and ``freeze`` are
    set per stage), run folders go under ``out``; ``ship`` is a folder that receives
    ``<preset>.safetensors`` + JSON; ``stage*_minutes`` cap a stage's wall time (it stops early,
    checkpointed, and resumes on a re-run)."""

    training: TrainConfig
    out: Path
    stage1_steps: int
    stage2_steps: int
    ship: Path | None = None
    stage1_minutes: float | None = None
    stage2_minutes: float | None = None


@dataclass
class RecipeResult:
    """Both stages' results, the stage-1 transfer file, and the shipped files (or None)."""

    stage1: TrainResult
    stage2: TrainResult
    transfer_path: Path
    shipped: tuple[Path, Path] | None
    wall_seconds: float


def export_me_checkpoint(model: torch.nn.Module, path: Path) -> Path:
    """Write ``model``'s state dict in MinkowskiEngine key layout (``.kernel`` for sparse convolutions)
    as ``{"state_dict": ...}``, loadable with ``torch.load(weights_only=True)``; returns ``path``."""
    conv_weights = {f"{name}.weight" for name, module in model.named_modules() if isinstance(module, SparseConv3d)}
    state = {(key[: -len(".weight")] + ".kernel" if key in conv_weights else key): tensor.detach().cpu()
             for key, tensor in model.state_dict().items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": state}, path)
    return path


def _stage_config(recipe: RecipeConfig, stage: str, **overrides) -> TrainConfig:
    out = recipe.out / stage
    return dataclasses.replace(recipe.training, out=out, resume=(out / STATE_FILE).is_file(), **overrides)


def _seconds(minutes: float | None) -> float | None:
    return None if minutes is None else 60.0 * minutes


def run_two_stage(recipe: RecipeConfig) -> RecipeResult:
    """Stage 1 (FCGF from scratch), transfer through the IMFNet import path, stage 2 (DBENet, encoder +
    decoder frozen); optionally ship the result as fp16 ``<ship>/<preset>.safetensors`` + ``.json``."""
    began = time.perf_counter()
    stage1 = train(_stage_config(recipe, "stage1", variant="fcgf", steps=recipe.stage1_steps, from_scratch=True,
                                 time_limit_s=_seconds(recipe.stage1_minutes)))
    transfer_path = export_me_checkpoint(load_model(stage1.model_path), recipe.out / "stage1" / "sfcn_me_layout.pth")
    stage2 = train(_stage_config(recipe, "stage2", variant="dbenet", steps=recipe.stage2_steps,
                                 init=transfer_path, init_kind="imfnet", freeze=TRANSFER_FREEZE,
                                 time_limit_s=_seconds(recipe.stage2_minutes)))
    wall = time.perf_counter() - began
    shipped = None
    if recipe.ship is not None:
        provenance = {"recipe": "two-stage (DESIGN 2.5)", "training": config_provenance(recipe.training),
                      "stage1_steps": stage1.step, "stage2_steps": stage2.step, "freeze_stage2": TRANSFER_FREEZE,
                      "import_report": stage2.import_report, "wall_seconds": wall,
                      "stage1_validation": stage1.validation, "stage2_validation": stage2.validation}
        shipped = save_checkpoint(load_model(stage2.model_path), recipe.ship / recipe.training.preset,
                                  provenance=provenance, fp16=True)
    return RecipeResult(stage1, stage2, transfer_path, shipped, wall)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m dbenet_core.training.recipes", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("preset", choices=sorted(DATASET_OF_PRESET))
    parser.add_argument("--root", type=Path, required=True)
    parser.add_argument("--val-root", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--stage1-steps", type=int, required=True)
    parser.add_argument("--stage2-steps", type=int, required=True)
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--lr", type=float, default=0.1)
    parser.add_argument("--crop-voxels", type=int, default=3000)
    parser.add_argument("--checkpoint-every", type=int, default=100)
    parser.add_argument("--val-pairs", type=int, default=8)
    parser.add_argument("--threads", type=int)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sfcn-width", type=float, default=1.0, help="channels of the SFCN layers x this")
    parser.add_argument("--kpfcn-width", type=float, default=1.0, help="channels of the KPFCN blocks x this")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--ship", type=Path, help="folder for <preset>.safetensors + .json (fp16)")
    parser.add_argument("--stage1-minutes", type=float, help="wall-time cap of stage 1")
    parser.add_argument("--stage2-minutes", type=float, help="wall-time cap of stage 2")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Command-line entry of the recipe; prints a JSON summary."""
    args = _parser().parse_args(argv)
    training = TrainConfig(dataset=DATASET_OF_PRESET[args.preset], root=args.root, out=args.out, steps=1,
                           preset=args.preset, batch=args.batch, lr=args.lr, crop_voxels=args.crop_voxels or None,
                           checkpoint_every=args.checkpoint_every, val_root=args.val_root, val_pairs=args.val_pairs,
                           threads=args.threads, seed=args.seed, device=args.device, sfcn_width=args.sfcn_width,
                           kpfcn_width=args.kpfcn_width)
    recipe = RecipeConfig(training=training, out=args.out, stage1_steps=args.stage1_steps,
                          stage2_steps=args.stage2_steps, ship=args.ship, stage1_minutes=args.stage1_minutes,
                          stage2_minutes=args.stage2_minutes)
    result = run_two_stage(recipe)
    print(json.dumps({"stage1": {"step": result.stage1.step, "loss": result.stage1.loss,
                                 "validation": result.stage1.validation},
                      "stage2": {"step": result.stage2.step, "loss": result.stage2.loss,
                                 "validation": result.stage2.validation, "import_report": result.stage2.import_report},
                      "shipped": [str(p) for p in result.shipped] if result.shipped else None,
                      "wall_seconds": result.wall_seconds}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
