"""``dbenet train``: train DBENet or FCGF descriptors on 3DMatch- or KITTI-layout pairs.

Single process: ``dbenet train --dataset threedmatch --root DIR --config indoor --out runs/a --steps 1000``.
Several processes (DDP): ``torchrun --nproc_per_node 2 -m dbenet_core.training.cli --dataset ...``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from dbenet_core.errors import InputError, report_input_error
from dbenet_core.model import FREEZE_STRATEGIES
from dbenet_core.training.loss import ContrastiveLossConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``train`` options to ``parser``."""
    defaults = ContrastiveLossConfig()
    parser.add_argument("--dataset", choices=["threedmatch", "kitti"], required=True,
                        help="layout of --root: FCGF 3DMatch training fragments or KITTI odometry")
    parser.add_argument("--root", type=Path, required=True, help="training data root")
    parser.add_argument("--config", choices=["indoor", "outdoor"], default="indoor",
                        help="network preset: indoor 0.025 m or outdoor 0.3 m voxels (default indoor)")
    parser.add_argument("--variant", choices=["dbenet", "fcgf"], default="dbenet")
    parser.add_argument("--sfcn-width", type=float, default=1.0,
                        help="channels of the SFCN layers x this (1: FCGF's; a new or imported network only)")
    parser.add_argument("--kpfcn-width", type=float, default=1.0,
                        help="channels of the KPFCN blocks x this (1: the paper's; a new or imported network only)")
    parser.add_argument("--out", type=Path, required=True, help="run folder (checkpoints, metrics, curves)")
    parser.add_argument("--steps", type=int, required=True, help="total optimisation steps")
    parser.add_argument("--batch", type=int, default=2, help="pairs per step and process (default 2)")
    parser.add_argument("--optimizer", choices=["sgd", "adam"], default="sgd")
    parser.add_argument("--lr", type=float, default=0.1)
    parser.add_argument("--momentum", type=float, default=0.8)
    parser.add_argument("--weight-decay", type=float, default=1e-4)
    parser.add_argument("--gamma", type=float, default=0.99, help="ExponentialLR factor per epoch")
    parser.add_argument("--init", type=Path, help="initial weights: IMFNet / FCGF .pth or our .safetensors")
    parser.add_argument("--init-kind", choices=["imfnet", "fcgf", "own"],
                        help="format of --init (default: own for .safetensors)")
    parser.add_argument("--freeze", default="none", choices=list(FREEZE_STRATEGIES),
                        help="parts of the initial weights kept fixed (default: none)")
    parser.add_argument("--from-scratch", action="store_true", help="random init of every weight (no --init)")
    parser.add_argument("--kd", type=Path, help="teacher checkpoint (ours) for fused-feature distillation")
    parser.add_argument("--kd-weight", type=float, default=1.0)
    parser.add_argument("--checkpoint-every", type=int, default=100)
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    parser.add_argument("--val-root", type=Path, help="held-out pairs (same layout) for validation FMR")
    parser.add_argument("--val-every", type=int, help="validation period in steps (default --checkpoint-every)")
    parser.add_argument("--val-pairs", type=int, default=8)
    parser.add_argument("--crop-voxels", type=int, default=3000,
                        help="voxels kept per cloud around a random overlap point (0: no crop)")
    parser.add_argument("--min-distance", type=float, default=10.0, help="KITTI: metres between paired scans")
    parser.add_argument("--negative-weight", type=float, default=defaults.negative_weight,
                        help="lambda_n of the hardest-contrastive loss (code 1.0, paper text 0.5)")
    parser.add_argument("--time-limit-min", type=float,
                        help="stop (checkpointed, resumable) after this many minutes")
    parser.add_argument("--fpfh-weight", type=float,
                        help="FPFH share of the trained model's descriptor, in [0, 1) (default: the initial model's, "
                             "0 for a new network)")
    parser.add_argument("--fused-loss", action="store_true",
                        help="train and validate on the descriptor fused with FPFH at that weight, not the network's "
                             "alone (measured worse so far: docs/MODELS.md)")
    parser.add_argument("--threads", type=int, help="torch CPU threads")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (cuda:LOCAL_RANK under torchrun)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true", help="no tqdm bar")


def config_from_args(args: argparse.Namespace):
    """The :class:`TrainConfig` of parsed ``train`` arguments."""
    from dbenet_core.training.train_config import TrainConfig

    device = args.device
    if device == "cuda" and "LOCAL_RANK" in os.environ:
        device = f"cuda:{os.environ['LOCAL_RANK']}"
    return TrainConfig(
        dataset=args.dataset, root=args.root, out=args.out, steps=args.steps, preset=args.config,
        variant=args.variant, sfcn_width=args.sfcn_width, kpfcn_width=args.kpfcn_width, batch=args.batch,
        optimizer=args.optimizer, lr=args.lr, momentum=args.momentum,
        weight_decay=args.weight_decay, gamma=args.gamma, init=args.init, init_kind=args.init_kind,
        freeze=args.freeze, from_scratch=args.from_scratch, kd_teacher=args.kd, kd_weight=args.kd_weight,
        checkpoint_every=args.checkpoint_every, resume=args.resume, val_root=args.val_root,
        val_every=args.val_every, val_pairs=args.val_pairs, crop_voxels=args.crop_voxels or None,
        kitti_min_distance=args.min_distance,
        loss=ContrastiveLossConfig(negative_weight=args.negative_weight), threads=args.threads,
        seed=args.seed, device=device, progress=not args.no_progress,
        time_limit_s=None if args.time_limit_min is None else 60.0 * args.time_limit_min,
        fpfh_weight=args.fpfh_weight, fused_loss=args.fused_loss,
    )


def main(args: argparse.Namespace) -> int:
    """Run ``dbenet train``; prints a JSON summary, returns 0, or 2 with a message on bad input."""
    from dbenet_core.training.trainer import train

    try:
        result = train(config_from_args(args))
    except InputError as error:
        return report_input_error("dbenet train", error)
    print(json.dumps({"step": result.step, "loss": result.loss, "validation": result.validation,
                      "model": str(result.model_path), "import_report": result.import_report}))
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="dbenet train", description=__doc__)
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))
