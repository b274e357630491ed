"""``dbenet adapt``: fine-tune the descriptor on a robot's own unlabelled bag (SGP-style, DESIGN 2.5).

1. Read the scans of one PointCloud2 topic (:mod:`~dbenet_core.training.adapt_inputs`).
2. Pseudo ground truth: sequential registration with ICP refinement, or a given trajectory (TUM /
   KITTI file, Odometry / PoseStamped / TF topic); candidate pairs a chosen distance apart, checked
   by direct registration and triplet closure (:mod:`~dbenet_core.training.pseudo_poses`).
3. The last fifth of the bag by time is kept out; the input model is measured on it (before).
4. Fine-tune with :func:`dbenet_core.training.trainer.train` (same loss, random-rotation augmentation,
   freeze strategy, checkpoints, progress bar, time budget) on the training pairs.
5. Measure the adapted model on the kept-out part (after), write ``model.safetensors`` +
   ``model.json``, ``report.json``, ``report.md``, ``curves.png``
   (:mod:`~dbenet_core.training.adapt_report`).

Everything is written into ``.<DIR>.adapt-work`` next to ``DIR`` and moved into place at the end, so
``DIR`` is either complete or absent; ``--resume`` continues an interrupted fine-tuning from that
folder's checkpoint, reusing the pseudo poses saved there (``pseudo_poses.json``, keyed by the bag's
digest and every setting they depend on, so another bag or configuration computes them again; the
before measurement is computed again, deterministically). SIGTERM or Ctrl-C stop the run with one
line on stderr naming the kept work folder (exit 143 / 130).
Verdict: ``improved`` (the adapted model is recommended), ``unchanged`` (within the noise margin
of :func:`~dbenet_core.training.adapt_report.compare`; the input model stays recommended) or
``worse``. Exit codes: 0 improved or unchanged, 1 worse (kept-out scores dropped; the input model
stays recommended), 2 bad input, 130 / 143 stopped by SIGINT / SIGTERM.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import shutil
import signal
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dbenet_core.checkpoints import SHIPPED_MODELS, load_model, save_checkpoint
from dbenet_core.config import RefineConfig, RegistrationConfig
from dbenet_core.datasets.training_pairs import AugmentConfig, PairDataset, PairRecord
from dbenet_core.errors import EXIT_BAD_INPUT, EXIT_REJECTED, InputError
from dbenet_core.model import FREEZE_STRATEGIES
from dbenet_core.presets import preset
from dbenet_core.training.adapt_inputs import (
    AdaptInputError,
    BagScans,
    bag_sha256,
    poses_at_scans,
    read_pose_file,
    read_pose_topic,
    read_scans,
)
from dbenet_core.training.adapt_report import compare, evaluate_model, write_report
from dbenet_core.training.pseudo_poses import (
    DISTANCE_RANGE,
    CheckedPair,
    PairCheckConfig,
    PseudoTrajectory,
    candidate_pairs,
    check_pairs,
    load_pseudo_ground_truth,
    save_pseudo_ground_truth,
    sequential_trajectory,
)
from dbenet_core.training.train_config import TrainConfig
from dbenet_core.training.trainer import train

PRESET_OF_VOXEL = {0.025: "indoor", 0.3: "outdoor"}
TEACHERS = ("fpfh", "model")
PSEUDO_POSES_FILE = "pseudo_poses.json"
EXIT_INTERRUPTED, EXIT_TERMINATED = 130, 143  # 128 + SIGINT / SIGTERM, as a shell reports them


@dataclass
class AdaptConfig:
    """One adaptation. ``model``: shipped name or checkpoint path (default: the preset's);
    ``preset``: indoor / outdoor (default: the shipped model's name, or the checkpoint's voxel,
    else outdoor). ``minutes`` bounds the fine-tuning (checkpointed), ``steps`` caps it.

    Defaults: ``freeze="none"``: on the real hilti_os0 bag, 10 minutes of fine-tuning every weight
    raised the kept-out inlier ratio to 0.030 against 0.026 with DBENet Table 5's
    ``encoder+decoder`` (from 0.024; docs/MODELS.md "Adapting to your sensor"); learning rate 0.01
    (a tenth of training from transferred weights: fine-tuning a trained model). ``teacher``: the descriptor
    of the pseudo ground truth, ``fpfh`` (SGP's bootstrap; independent of the model being adapted,
    which may fail on the new sensor: the shipped outdoor model registers a synthetic 16-beam drive
    at identity, FPFH does not) or ``model`` (the input model).
    """

    bag: Path
    out: Path
    topic: str | None = None
    model: str | None = None
    preset: str | None = None
    poses: Path | None = None
    pose_topic: str | None = None
    minutes: float = 10.0
    steps: int = 2000
    device: str = "cpu"
    seed: int = 0
    freeze: str = "none"
    teacher: str = "fpfh"
    lr: float = 0.01
    batch: int = 2
    crop_voxels: int | None = 2000
    checkpoint_every: int = 50
    max_scans: int = 300
    min_scans: int = 10
    held_out_fraction: float = 0.2
    min_survival: float = 0.2
    min_training_pairs: int = 4
    max_eval_pairs: int = 20
    repeats: int = 2
    threads: int | None = None
    resume: bool = False
    progress: bool = True
    checks: PairCheckConfig = field(default_factory=PairCheckConfig)


def resolve_model(config: AdaptConfig) -> tuple[str, str, str]:
    """(model name or path, preset, model variant) of ``config``; checks that the two fit."""
    model = config.model or config.preset or "outdoor"
    network = load_model(model)
    voxel_preset = PRESET_OF_VOXEL.get(round(network.config.voxel_size, 6))
    chosen = config.preset or (model if model in SHIPPED_MODELS else voxel_preset) or "outdoor"
    if chosen not in ("indoor", "outdoor"):
        raise AdaptInputError(f"unknown preset {chosen!r}; expected indoor or outdoor")
    if voxel_preset != chosen:
        raise AdaptInputError(f"model {model} works at a {network.config.voxel_size} m voxel; the {chosen} preset "
                              f"uses {preset(chosen).voxel_size} m: pass the matching --preset / --model")
    return model, chosen, network.config.variant


def teacher_config(base: RegistrationConfig, config: AdaptConfig) -> RegistrationConfig:
    """The preset with the teacher's descriptor, the device and threads, and ICP refinement on."""
    name = "fpfh" if config.teacher == "fpfh" else "dbenet"
    descriptor = dataclasses.replace(base.descriptor, name=name, device=config.device, threads=config.threads)
    refine = base.refine if base.refine.method != "none" else RefineConfig(method="point_to_plane")
    return base.replace(descriptor=descriptor, refine=refine)


def _trajectory(config: AdaptConfig, scans: BagScans, registration: RegistrationConfig) -> PseudoTrajectory:
    if config.poses is None and config.pose_topic is None:
        return sequential_trajectory(scans.points, scans.stamps, registration, config.progress)
    given = read_pose_file(config.poses) if config.poses is not None else \
        read_pose_topic(config.bag, config.pose_topic, scans.frame_id)
    indices, poses = poses_at_scans(given, scans)
    return PseudoTrajectory(indices, poses, np.zeros(len(indices), dtype=int), given.source)


def _checked_pairs(config: AdaptConfig, scans: BagScans, trajectory: PseudoTrajectory, held_out: np.ndarray,
                   registration: RegistrationConfig, setting: str):
    low, high = DISTANCE_RANGE[setting]
    low = config.checks.min_distance if config.checks.min_distance is not None else low
    high = config.checks.max_distance if config.checks.max_distance is not None else high
    positions = trajectory.poses[:, :3, 3]
    extent = float(np.linalg.norm(positions - positions[:1], axis=1).max()) if len(positions) else 0.0
    candidates = candidate_pairs(trajectory, held_out, config.checks, (low, high))
    if not candidates:
        raise AdaptInputError(f"no scan pair is {low}-{high} m apart within one part of the bag (the sensor moved at "
                              f"most {extent:.2f} m from its first pose along the {trajectory.source}): "
                              "adaptation needs a sensor that moves")
    pairs, summary = check_pairs(scans.points, candidates, held_out, registration, config.checks, config.progress)
    if (summary.survived < config.min_survival * summary.candidates or summary.training < config.min_training_pairs
            or summary.held_out < 1):
        raise AdaptInputError(
            f"the pseudo ground truth fails its checks almost everywhere: {summary.survived} of {summary.candidates} "
            f"candidate pairs survived ({summary.training} for training, {summary.held_out} kept out; needs "
            f"{config.min_training_pairs} and 1, and {config.min_survival:.0%} of the candidates); rejected by "
            f"registration {summary.rejected_registration} {summary.rejections}, low overlap {summary.low_overlap}, "
            f"disagreeing with the trajectory {summary.disagreeing}, failed triplets {summary.failed_triplets}")
    return pairs, summary


def pseudo_key(config: AdaptConfig, digest: str, topic: str, setting: str, registration: RegistrationConfig) -> str:
    """Digest of what the pseudo ground truth depends on: the bag, its topic, the teacher's
    registration settings (model included), the pose source and the pair checks."""
    poses = hashlib.sha256(Path(config.poses).read_bytes()).hexdigest() if config.poses is not None else None
    parts = [digest, topic, setting, repr(registration), poses, config.pose_topic, repr(config.checks),
             config.max_scans, config.min_scans, config.held_out_fraction, config.min_survival, config.min_training_pairs]
    return hashlib.sha256(json.dumps(parts, default=str).encode()).hexdigest()


def pseudo_ground_truth(config: AdaptConfig, work: Path, scans: BagScans, held_out: np.ndarray,
                        registration: RegistrationConfig, setting: str, key: str):
    """(trajectory, checked pairs, summary): on ``--resume`` those saved in ``work`` under ``key``,
    else computed and saved there."""
    cache = work / PSEUDO_POSES_FILE
    cached = load_pseudo_ground_truth(cache, key) if config.resume else None
    if cached is not None:
        print(f"dbenet adapt: reusing the pseudo poses saved in {cache}", file=sys.stderr)
        return cached
    trajectory = _trajectory(config, scans, registration)
    pairs, summary = _checked_pairs(config, scans, trajectory, held_out, registration, setting)
    save_pseudo_ground_truth(cache, key, trajectory, pairs, summary)
    return trajectory, pairs, summary


def _datasets(scans: BagScans, pairs: list[CheckedPair], setting: str, voxel: float, crop: int | None, seed: int):
    augment = (AugmentConfig.indoor if setting == "indoor" else AugmentConfig.outdoor)(voxel_size=voxel, crop_voxels=crop)

    def records(held_out: bool) -> list[PairRecord]:
        return [PairRecord(f"{p.source}-{p.target}", p.source, p.target, p.T_target_source)
                for p in pairs if p.held_out == held_out]

    load = scans.points.__getitem__
    return PairDataset(records(False), augment, load, seed), PairDataset(records(True), augment, load, seed + 1)


def _work_dir(out: Path) -> Path:
    return out.parent / f".{out.name}.adapt-work"


def _provenance(config: AdaptConfig, model: str, setting: str, scans: BagScans, trajectory: PseudoTrajectory,
                summary, steps: int, digest: str) -> dict:
    return {"adapted_from": model if model in SHIPPED_MODELS else Path(model).name,
            "bag": {"name": Path(config.bag).resolve().name, "sha256": digest}, "topic": scans.topic,
            "pose_source": trajectory.source, "scans": len(scans.points),
            "pairs": {"training": summary.training, "held_out": summary.held_out}, "steps": steps,
            "preset": setting, "freeze": config.freeze, "lr": config.lr, "seed": config.seed,
            "minutes": config.minutes}


def adapt(config: AdaptConfig) -> dict:
    """Run one adaptation (module docstring); returns the report. Raises :class:`InputError` on bad input."""
    out = Path(config.out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise AdaptInputError(f"output folder {out} already exists and is not empty")
    if config.poses is not None and config.pose_topic is not None:
        raise AdaptInputError("--poses and --pose-topic exclude each other")
    if config.teacher not in TEACHERS:
        raise AdaptInputError(f"unknown teacher {config.teacher!r}; expected one of {TEACHERS}")
    if config.freeze not in FREEZE_STRATEGIES:
        raise AdaptInputError(f"unknown freeze strategy {config.freeze!r}; expected one of {FREEZE_STRATEGIES}")
    model, setting, variant = resolve_model(config)
    work = _work_dir(out)
    if work.exists() and not config.resume:
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    try:
        report = _adapt_in(config, work, model, setting, variant)
    except InputError:
        shutil.rmtree(work, ignore_errors=True)
        raise
    shutil.rmtree(work)
    return report


def held_out_mask(stamps: np.ndarray, fraction: float) -> np.ndarray:
    """Which scans (stamps [N], seconds) lie in the last ``fraction`` of the bag's time span: the
    kept-out part, never trained on."""
    return stamps >= stamps[0] + (1.0 - fraction) * (stamps[-1] - stamps[0])


def _adapt_in(config: AdaptConfig, work: Path, model: str, setting: str, variant: str) -> dict:
    base = preset(setting)
    registration = teacher_config(base.replace(descriptor=dataclasses.replace(base.descriptor, model=model)), config)
    scans = read_scans(config.bag, config.topic, base.voxel_size, config.max_scans, config.min_scans, config.progress)
    digest = bag_sha256(config.bag)
    held_out = held_out_mask(scans.stamps, config.held_out_fraction)
    key = pseudo_key(config, digest, scans.topic, setting, registration)
    trajectory, pairs, summary = pseudo_ground_truth(config, work, scans, held_out, registration, setting, key)
    evaluation_pairs = [p for p in pairs if p.held_out][:config.max_eval_pairs]

    def measure(name: str, label: str) -> dict:
        measured = registration.replace(descriptor=dataclasses.replace(registration.descriptor, name="dbenet", model=name))
        return evaluate_model(scans, evaluation_pairs, trajectory, held_out, measured, setting,
                              config.repeats, config.seed, label, config.progress)

    before = measure(model, "before")
    train_config = TrainConfig(
        dataset="bag", root=Path(config.bag), out=work / "train", steps=config.steps, preset=setting, variant=variant,
        batch=config.batch, lr=config.lr, init=Path(model), init_kind="own", freeze=config.freeze,
        checkpoint_every=config.checkpoint_every, resume=config.resume and (work / "train").is_dir(),
        val_pairs=config.max_eval_pairs, crop_voxels=config.crop_voxels, threads=config.threads, seed=config.seed,
        device=config.device, progress=config.progress, time_limit_s=60.0 * config.minutes)
    began = time.perf_counter()
    trained = train(train_config, _datasets(scans, pairs, setting, base.voxel_size, config.crop_voxels, config.seed))
    seconds = time.perf_counter() - began
    provenance = _provenance(config, model, setting, scans, trajectory, summary, trained.step, digest)
    context = {"input_model": provenance["adapted_from"], "preset": setting, "bag": provenance["bag"],
               "topic": scans.topic, "pose_source": trajectory.source,
               "scans": {"read": len(scans.points), "messages": scans.total_messages,
                         "posed": len(trajectory.indices), "held_out": int(held_out.sum())},
               "pairs": {**dataclasses.asdict(summary), "evaluated": len(evaluation_pairs)},
               "training": {"steps": trained.step, "seconds": seconds, "loss": trained.loss, "freeze": config.freeze,
                            "lr": config.lr, "minutes_budget": config.minutes, "validation": trained.validation}}
    return _publish(Path(config.out), trained.model, provenance, work / "train" / "curves.png", model, before,
                    lambda path: measure(str(path), "after"), context)


def _publish(out: Path, network, provenance: dict, curves: Path, input_model: str, before: dict, measure,
             context: dict) -> dict:
    """Write the model, measure it (after), write the report, then move the folder to ``out``."""
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.adapt-final-", dir=out.parent))
    try:
        os.chmod(staging, 0o755)
        save_checkpoint(network, staging / "model.safetensors", provenance=provenance, fp16=True)
        after = measure(staging / "model.safetensors")
        verdict, dropped = compare(before, after)
        shutil.copy(curves, staging / "curves.png")
        report = {"verdict": verdict, "dropped": dropped,
                  "recommended_model": "model.safetensors" if verdict == "improved" else input_model, **context,
                  "before": before, "after": after}
        write_report(staging, report)
        if out.exists():
            out.rmdir()
        staging.rename(out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return report


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``adapt`` options to ``parser``."""
    defaults = AdaptConfig(bag=Path(), out=Path())
    parser.add_argument("bag", type=Path, help="rosbag2 folder (sqlite3 / mcap) or ROS 1 .bag")
    parser.add_argument("--out", type=Path, required=True, help="folder to create (must not exist or be empty)")
    parser.add_argument("--topic", help="PointCloud2 topic (default: the bag's only one)")
    parser.add_argument("--model", help="shipped model name (indoor, outdoor) or checkpoint path (default: the preset's)")
    parser.add_argument("--preset", choices=["indoor", "outdoor"], help="default: the model's (outdoor)")
    poses = parser.add_mutually_exclusive_group()
    poses.add_argument("--poses", type=Path, help="TUM or KITTI trajectory of the clouds' frame")
    poses.add_argument("--pose-topic", help="Odometry / PoseStamped / TF topic of the bag")
    parser.add_argument("--minutes", type=float, default=defaults.minutes,
                        help="time budget of the fine-tuning (reading, pseudo poses and before / after come on top)")
    parser.add_argument("--steps", type=int, default=defaults.steps, help="fine-tuning steps at most")
    parser.add_argument("--freeze", default=defaults.freeze, help=f"one of {', '.join(FREEZE_STRATEGIES)}")
    parser.add_argument("--lr", type=float, default=defaults.lr)
    parser.add_argument("--teacher", choices=TEACHERS, default=defaults.teacher,
                        help="descriptor of the pseudo ground truth (default fpfh, SGP's bootstrap)")
    parser.add_argument("--min-distance", type=float, help="metres between paired scans (default 2 LiDAR, 0.3 depth)")
    parser.add_argument("--max-distance", type=float, help="metres (default 10 LiDAR, 2 depth)")
    parser.add_argument("--max-scans", type=int, default=defaults.max_scans, help="scans read, spread over the bag")
    parser.add_argument("--crop-voxels", type=int, default=defaults.crop_voxels, help="voxels per training crop")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--threads", type=int, help="torch CPU threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--resume", action="store_true", help="continue an interrupted run from .DIR.adapt-work")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm bars")


def main(args: argparse.Namespace) -> int:
    """Run ``dbenet adapt``; 0 improved / unchanged, 1 kept-out scores dropped, 2 bad input (stderr)."""
    checks = PairCheckConfig(min_distance=args.min_distance, max_distance=args.max_distance)
    config = AdaptConfig(bag=args.bag, out=args.out, topic=args.topic, model=args.model, preset=args.preset,
                         poses=args.poses, pose_topic=args.pose_topic, minutes=args.minutes, steps=args.steps,
                         device=args.device, seed=args.seed, freeze=args.freeze, lr=args.lr, teacher=args.teacher,
                         crop_voxels=args.crop_voxels or None, max_scans=args.max_scans, threads=args.threads,
                         resume=args.resume, progress=not args.no_progress, checks=checks)
    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        report = adapt(config)
    except InputError as error:
        print(f"dbenet adapt: error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (KeyboardInterrupt, Terminated) as stop:
        return _stopped(config, stop)
    finally:
        signal.signal(signal.SIGTERM, previous)
    print(json.dumps({key: report[key] for key in ("verdict", "dropped", "recommended_model", "before", "after")}))
    if report["dropped"]:
        print(f"dbenet adapt: the kept-out scores dropped ({', '.join(report['dropped'])}); keep using "
              f"{report['recommended_model']}", file=sys.stderr)
        return EXIT_REJECTED
    return 0


class Terminated(BaseException):
    """Raised by the SIGTERM handler of :func:`main` (a BaseException, like KeyboardInterrupt)."""


def _terminate(signum, frame) -> None:
    raise Terminated


def _stopped(config: AdaptConfig, stop: BaseException) -> int:
    """One line on stderr: which signal stopped the run and what its work folder keeps."""
    work = _work_dir(Path(config.out))
    name, code = ("SIGTERM", EXIT_TERMINATED) if isinstance(stop, Terminated) else ("SIGINT", EXIT_INTERRUPTED)
    kept = sorted(p.name for p in work.iterdir()) if work.is_dir() else []
    saved = (f"kept {work} ({', '.join(kept) or 'empty'}): rerun with --resume to continue from its checkpoint "
             "and pseudo poses") if kept else "nothing was saved"
    print(f"dbenet adapt: stopped by {name}; {config.out} was not written; {saved}", file=sys.stderr)
    return code
