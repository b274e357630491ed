"""``dbenet eval real``: the real-data yardstick's command line (:mod:`dbenet_core.evaluation.yardstick`).

:func:`add_trial_arguments` holds the options that choose the pairs, models, descriptors and poses
(shared with the ``bench/`` sweeps that run the yardstick's trials, through :func:`prepare`);
:func:`add_arguments` adds ``--out`` and ``--walk``; :func:`run` runs it from the parsed options.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

from dbenet_core.config import RegistrationConfig
from dbenet_core.datasets.paths import shared_data_folder
from dbenet_core.descriptors import set_torch_threads
from dbenet_core.evaluation.yardstick import (HILTI_TEST_FRAMES, REAL_GROUPS, RealPair, descriptor_configs, hilti_walk,
                                              load_pairs, render_confusion, render_markdown, run_trials, summarise)


def _pose_count(text: str) -> int:
    """``--poses``: a whole number >= 0 (0 registers each pair at its recorded pose only)."""
    try:
        count = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 0, got {text!r}") from None
    if count < 0:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 0, got {count}")
    return count


def add_trial_arguments(parser: argparse.ArgumentParser) -> None:
    """The options that choose the yardstick's pairs, models, descriptors and poses (shared by
    ``dbenet eval real`` and the ``bench/`` sweeps that run its trials)."""
    parser.add_argument("--shared-data", type=Path, default=shared_data_folder(),
                        help="the real data folder (default: $DBENET_SHARED_DATA, else shared/data beside the repository)")
    parser.add_argument("--groups", nargs="+", choices=sorted(REAL_GROUPS), default=list(REAL_GROUPS))
    parser.add_argument("--poses", type=_pose_count, default=10, help="random poses per pair, besides the recorded one")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--indoor-model", help="checkpoint for the indoor groups (default: the shipped 'indoor')")
    parser.add_argument("--outdoor-model", help="checkpoint for the LiDAR groups (default: the shipped 'outdoor')")
    parser.add_argument("--descriptors", nargs="+", choices=("dbenet", "network", "fpfh"), default=["dbenet", "fpfh"],
                        help="dbenet: the model as shipped (fused with FPFH by its own weight); network: the same "
                             "model's network alone; fpfh")
    parser.add_argument("--threads", type=int, help="torch threads (default: %(default)s; None: torch's own setting)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``dbenet eval real``."""
    add_trial_arguments(parser)
    parser.add_argument("--out", type=Path, help="folder for yardstick.json and yardstick.md")
    parser.add_argument("--walk", action="store_true",
                        help="also run sequential odometry over the Hilti keyframes 20-29 with each descriptor")


def prepare(args: argparse.Namespace, hilti_frames: range = HILTI_TEST_FRAMES
            ) -> tuple[list[RealPair], dict[str, dict[str, RegistrationConfig]]]:
    """The pairs and per-descriptor configurations that :func:`add_trial_arguments`' options name;
    applies ``--threads`` to torch once (the library leaves its process-wide setting alone).
    ``hilti_frames``: the Hilti keyframes to pair (the test split unless a sweep on training data asks)."""
    if not (args.shared_data / "3dmatch").is_dir():
        from dbenet_core.io_records import PointCloudIOError

        raise PointCloudIOError(f"{args.shared_data} holds no real data (no 3dmatch/ folder): pass --shared-data")
    set_torch_threads(args.threads)
    configs = descriptor_configs({"indoor": args.indoor_model, "outdoor": args.outdoor_model}, args.threads)
    return load_pairs(args.shared_data, tuple(args.groups), hilti_frames), {label: configs[label] for label in args.descriptors}


def run(args: argparse.Namespace) -> dict:
    """Run the yardstick from parsed options; print the table, write JSON + Markdown to ``--out``."""
    pairs, configs = prepare(args)
    trials = run_trials(pairs, configs, args.poses, args.seed, not args.quiet)
    summary = summarise(trials)
    report = {"poses": args.poses, "seed": args.seed, "groups": args.groups,
              "models": {"indoor": args.indoor_model or "indoor", "outdoor": args.outdoor_model or "outdoor"},
              "summary": summary, "trials": [asdict(t) for t in trials]}
    table = render_markdown(summary) + "\n" + render_confusion(summary)
    if args.walk:
        report["walk"] = hilti_walk(args.shared_data, configs)
        table += "\n| Hilti walk (keyframes 20-29) | scans accepted | ATE m |\n|---|---|---|\n" + "".join(
            f"| {label} | {walk['accepted']} / {walk['scans'] - 1} | {walk['ate_m']:.3f} |\n"
            for label, walk in report["walk"].items())
    print(table)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "yardstick.json").write_text(json.dumps(report, indent=1))
        (args.out / "yardstick.md").write_text(table)
    return report
