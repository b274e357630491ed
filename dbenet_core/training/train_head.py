"""``dbenet train-head``: train a model's learned FPFH head (:mod:`dbenet_core.model.fpfh_head`).

    dbenet train-head --root ROOMS --model indoor --out runs/head --steps 4000 --fpfh-weight 0.95
    dbenet train-head --dataset kitti --root DRIVES --model outdoor --min-distance 2.5 --out runs/head_outdoor

Each fragment of an FCGF 3DMatch training layout (or scan of a KITTI odometry layout, paired with
the first later scan ``--min-distance`` metres away) is described once, as registration describes it:
keypoints at its voxel centroids, normals facing :func:`~dbenet_core.pointcloud.estimate_viewpoint`
(or the frame origin with ``--viewpoint origin``, the default for KITTI scans), FPFH at the head's radii; the rows are cached in
``--cache``. Positives are keypoints within 1.5 voxels of each other under the ground truth. The
loss is InfoNCE (temperature ``temperature``) over ``correspondences`` positives per pair, in both
directions, with the other positives as negatives except those within ``false_negative_voxels``
voxels of the anchor's partner. The last ``val_fraction`` of the pairs (the last rooms of the
sorted lists) is held out: its nearest-neighbour inlier ratio (a match within 4 voxels) is logged
next to that of the untrained control (the same FPFH rows, each radius unit-normalised and
concatenated), in ``head_metrics.csv`` and ``head_curves.png``.

The output is the input model with the head attached and its FPFH weight set:
``OUT/model.safetensors`` + JSON, loadable by name-free path anywhere a model is taken.
Deterministic for a seed; it trains in minutes on one core, so it does not resume.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from scipy.spatial import cKDTree
from tqdm import tqdm

from dbenet_core.checkpoints import load_model, read_provenance, save_checkpoint
from dbenet_core.config import VIEWPOINT_MODES, ViewpointMode, check_viewpoint_mode
from dbenet_core.datasets.training_pairs import (PairRecord, TrainingDataError, kitti_records, load_npz_points,
                                                load_scan_points, threedmatch_records)
from dbenet_core.fpfh import fragment_histograms
from dbenet_core.geometry import transform_points
from dbenet_core.matching import nearest_neighbour_pairs
from dbenet_core.model.config import check_fpfh_head
from dbenet_core.model.fpfh_head import FpfhHead, describe_histograms

POSITIVE_RADIUS_VOXELS = 1.5
INLIER_RADIUS_VOXELS = 4.0


@dataclass
class HeadTrainingConfig:
    """Head architecture and optimisation; radii and ``false_negative_voxels`` in voxels."""

    radius_factors: list[float] = field(default_factory=lambda: [5.0, 10.0, 20.0])
    max_nn: list[int] = field(default_factory=lambda: [100, 100, 100])
    hidden: int = 256
    channels: int = 32
    steps: int = 4000
    pairs_per_step: int = 4
    correspondences: int = 512
    temperature: float = 0.07
    lr: float = 1e-3
    false_negative_voxels: float = 4.0
    val_fraction: float = 0.1
    val_every: int = 500
    viewpoint: ViewpointMode = "estimate"
    seed: int = 0

    def __post_init__(self) -> None:
        check_viewpoint_mode("viewpoint", self.viewpoint)
        self.radius_factors, self.max_nn = check_fpfh_head(self.radius_factors, self.max_nn, self.hidden, self.channels)
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in (0, 1), got {self.val_fraction}")
        for name in ("steps", "pairs_per_step", "correspondences", "val_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")


@dataclass
class HeadPair:
    """Keypoints and FPFH rows (float16, as cached; the arrays of a fragment are shared by all its
    pairs) of two fragments, and the indices of their positive keypoint pairs."""

    name: str
    points1: np.ndarray
    histograms0: np.ndarray
    histograms1: np.ndarray
    positives: np.ndarray  # [P, 2] (index in fragment 0, index in fragment 1)


def _cached_histograms(path: Path, load: Callable[[Path], np.ndarray], cache: Path, voxel_size: float,
                       config: HeadTrainingConfig) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints and float16 FPFH rows of the fragment at ``path``, from the cache or computed and
    cached (float16 either way, so a run computes what a cached re-run reads)."""
    key = json.dumps([str(path.resolve()), voxel_size, config.radius_factors, config.max_nn, config.viewpoint, config.seed])
    cached = cache / f"{path.stem}-{hashlib.sha256(key.encode()).hexdigest()[:12]}.npz"
    if cached.is_file():
        with np.load(cached) as data:
            return data["points"], data["histograms"]
    points, histograms = fragment_histograms(load(path), voxel_size, config.radius_factors, config.max_nn,
                                             config.viewpoint, config.seed)
    histograms = histograms.astype(np.float16)
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(cached, points=points, histograms=histograms)
    return points, histograms


def build_pairs(records: list[PairRecord], load: Callable[[Path], np.ndarray], cache: Path, voxel_size: float,
                config: HeadTrainingConfig, progress: bool = True) -> list[HeadPair]:
    """The :class:`HeadPair` of each record with at least 64 positives (others are skipped); ``load``
    reads a record's clouds (``load_npz_points``, ``load_scan_points``), as :class:`PairDataset` does.
    Each fragment is described (or read from ``cache``) once and its arrays shared by its pairs."""
    fragments: dict[Path, tuple[np.ndarray, np.ndarray]] = {}

    def described(path: Path) -> tuple[np.ndarray, np.ndarray]:
        if path not in fragments:
            fragments[path] = _cached_histograms(path, load, cache, voxel_size, config)
        return fragments[path]

    pairs = []
    for record in tqdm(records, desc="describing fragments", unit="pair", disable=not progress):
        points0, histograms0 = described(record.source0)
        points1, histograms1 = described(record.source1)
        distance, nearest = cKDTree(points1).query(transform_points(points0, record.T_1_0), k=1,
                                                   distance_upper_bound=POSITIVE_RADIUS_VOXELS * voxel_size)
        found = np.flatnonzero(np.isfinite(distance))
        if len(found) >= 64:
            pairs.append(HeadPair(record.name, points1, histograms0, histograms1, np.stack([found, nearest[found]], axis=1)))
    return pairs


def info_nce(head: FpfhHead, pair: HeadPair, voxel_size: float, config: HeadTrainingConfig,
             rng: np.random.Generator) -> torch.Tensor:
    """Symmetric InfoNCE over ``config.correspondences`` random positives of ``pair``."""
    chosen = pair.positives[rng.choice(len(pair.positives), min(config.correspondences, len(pair.positives)), replace=False)]
    anchors = head(torch.as_tensor(pair.histograms0[chosen[:, 0]], dtype=torch.float32))
    partners = head(torch.as_tensor(pair.histograms1[chosen[:, 1]], dtype=torch.float32))
    logits = anchors @ partners.T / config.temperature
    partner_points = torch.as_tensor(pair.points1[chosen[:, 1]])
    near = torch.cdist(partner_points, partner_points) < config.false_negative_voxels * voxel_size
    near.fill_diagonal_(False)
    logits = logits.masked_fill(near, -1e4)
    targets = torch.arange(len(chosen))
    return 0.5 * (torch.nn.functional.cross_entropy(logits, targets) + torch.nn.functional.cross_entropy(logits.T, targets))


def nearest_inlier_ratio(descriptors0: np.ndarray, descriptors1: np.ndarray, pair: HeadPair, voxel_size: float,
                         points0_in_1: np.ndarray) -> float:
    """Share of fragment-0 keypoints with a positive whose feature-space nearest neighbour in
    fragment 1 lies within 4 voxels of it under the ground truth."""
    rows = np.unique(pair.positives[:, 0])
    nearest, _ = nearest_neighbour_pairs(descriptors0[rows], descriptors1)
    return float(np.mean(np.linalg.norm(points0_in_1[rows] - pair.points1[nearest], axis=1) < INLIER_RADIUS_VOXELS * voxel_size))


def control_descriptors(histograms: np.ndarray) -> np.ndarray:
    """The untrained control: each radius's FPFH block unit-normalised, concatenated, unit rows."""
    blocks = histograms.astype(np.float32).reshape(len(histograms), -1, 33)
    blocks = blocks / np.maximum(np.linalg.norm(blocks, axis=2, keepdims=True), 1e-12)
    return (blocks.reshape(len(histograms), -1) / np.sqrt(blocks.shape[1])).astype(np.float32)


def train_head(pairs: list[HeadPair], voxel_size: float, config: HeadTrainingConfig, progress: bool = True
               ) -> tuple[FpfhHead, list[dict[str, float]]]:
    """Train a head on ``pairs`` (the last ``val_fraction`` held out); returns it (eval mode) and
    the metric rows (step, loss, val_loss, val_inlier_ratio, control_inlier_ratio)."""
    held_out = max(1, int(round(config.val_fraction * len(pairs))))
    if len(pairs) - held_out < 1:
        raise TrainingDataError(f"{len(pairs)} usable pairs: too few to train and validate a head")
    train_pairs, val_pairs = pairs[:-held_out], pairs[-held_out:]
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    head = FpfhHead(len(config.radius_factors), config.hidden, config.channels)
    optimiser = torch.optim.Adam(head.parameters(), lr=config.lr)
    val_points0 = [_points0_in_1(pair) for pair in val_pairs]
    control = float(np.mean([nearest_inlier_ratio(control_descriptors(p.histograms0), control_descriptors(p.histograms1),
                                                  p, voxel_size, q) for p, q in zip(val_pairs, val_points0)]))
    rows: list[dict[str, float]] = []
    for step in tqdm(range(1, config.steps + 1), desc="training head", unit="step", disable=not progress):
        head.train()
        chosen = rng.choice(len(train_pairs), config.pairs_per_step)
        loss = sum(info_nce(head, train_pairs[i], voxel_size, config, rng) for i in chosen) / config.pairs_per_step
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        if step % config.val_every == 0 or step == config.steps:
            rows.append({"step": step, "loss": loss.item(), **_validate(head, val_pairs, val_points0, voxel_size, config),
                         "control_inlier_ratio": control})
    return head.eval(), rows


def _points0_in_1(pair: HeadPair) -> np.ndarray:
    """Fragment-0 keypoints placed at their positive partners (for the inlier test): exact up to
    the 1.5-voxel positive radius, and only rows with a positive are ever read."""
    placed = np.full((len(pair.histograms0), 3), np.inf, dtype=np.float32)
    placed[pair.positives[:, 0]] = pair.points1[pair.positives[:, 1]]
    return placed


@torch.no_grad()
def _validate(head: FpfhHead, pairs: list[HeadPair], points0_in_1: list[np.ndarray], voxel_size: float,
              config: HeadTrainingConfig) -> dict[str, float]:
    head.eval()
    rng = np.random.default_rng(config.seed + 1)
    losses = [float(info_nce(head, pair, voxel_size, config, rng)) for pair in pairs]
    ratios = [nearest_inlier_ratio(describe_histograms(head, p.histograms0), describe_histograms(head, p.histograms1),
                                   p, voxel_size, q) for p, q in zip(pairs, points0_in_1)]
    return {"val_loss": float(np.mean(losses)), "val_inlier_ratio": float(np.mean(ratios))}


def attach_head(model, head: FpfhHead, config: HeadTrainingConfig, fpfh_weight: float | None):
    """``model`` with ``head`` as its FPFH head (configuration updated) and, when given, its FPFH weight."""
    model.config = dataclasses.replace(
        model.config, fpfh_head_radius_factors=list(config.radius_factors), fpfh_head_max_nn=list(config.max_nn),
        fpfh_head_hidden=config.hidden, fpfh_head_channels=config.channels,
        fpfh_weight=model.config.fpfh_weight if fpfh_weight is None else fpfh_weight)
    model.fpfh_head = head.to(next(model.parameters()).dtype)
    return model


def plot_curves(rows: list[dict[str, float]], path: Path) -> None:
    """Validation loss and inlier ratio (with the control's) against steps, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [row["step"] for row in rows]
    figure, (loss_axis, ratio_axis) = plt.subplots(1, 2, figsize=(10, 4))
    loss_axis.plot(steps, [row["loss"] for row in rows], label="train (last step)")
    loss_axis.plot(steps, [row["val_loss"] for row in rows], label="held-out")
    loss_axis.set(xlabel="step", ylabel="InfoNCE", title="loss")
    ratio_axis.plot(steps, [row["val_inlier_ratio"] for row in rows], label="head")
    ratio_axis.plot(steps, [row["control_inlier_ratio"] for row in rows], "--", label="control: multi-radius FPFH")
    ratio_axis.set(xlabel="step", ylabel="nearest-neighbour inlier ratio", title="held-out pairs")
    for axis in (loss_axis, ratio_axis):
        axis.legend()
        axis.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``train-head`` options to ``parser``."""
    defaults = HeadTrainingConfig()
    parser.add_argument("--dataset", choices=["threedmatch", "kitti"], default="threedmatch",
                        help="layout of --root: FCGF 3DMatch training fragments or KITTI odometry")
    parser.add_argument("--root", type=Path, required=True, help="training data root (real or synthetic)")
    parser.add_argument("--min-distance", type=float, default=10.0, help="KITTI: metres between paired scans")
    parser.add_argument("--model", default="indoor", help="model to attach the head to: shipped name or checkpoint")
    parser.add_argument("--out", type=Path, required=True, help="output folder (model.safetensors + JSON, metrics, curves)")
    parser.add_argument("--cache", type=Path, help="FPFH cache folder (default OUT/fpfh_cache)")
    parser.add_argument("--steps", type=int, default=defaults.steps)
    parser.add_argument("--hidden", type=int, default=defaults.hidden, help="units of the head's two hidden layers")
    parser.add_argument("--channels", type=int, default=defaults.channels, help="descriptor length of the head")
    parser.add_argument("--fpfh-weight", type=float, help="the output model's FPFH weight (default: the input model's)")
    parser.add_argument("--viewpoint", choices=VIEWPOINT_MODES,
                        help="where the normals face, as the preset that will use the model does "
                             "(default: estimate for threedmatch, origin for kitti)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--no-progress", action="store_true")


def main(args: argparse.Namespace) -> int:
    """Run ``dbenet train-head``; exit 0, or 2 with a message on bad input."""
    from dbenet_core.errors import InputError

    torch.set_num_threads(args.threads)
    try:
        viewpoint = args.viewpoint or ("origin" if args.dataset == "kitti" else "estimate")
        config = HeadTrainingConfig(steps=args.steps, hidden=args.hidden, channels=args.channels, viewpoint=viewpoint,
                                    seed=args.seed)
        model = load_model(args.model)
        if args.fpfh_weight is not None and not 0.0 < args.fpfh_weight < 1.0:
            raise ValueError(f"--fpfh-weight must be in (0, 1), got {args.fpfh_weight}")
        voxel_size = model.config.voxel_size
        if args.dataset == "kitti":
            records, load = kitti_records(args.root, min_distance=args.min_distance), load_scan_points
        else:
            records, load = threedmatch_records(args.root), load_npz_points
        pairs = build_pairs(records, load, args.cache or args.out / "fpfh_cache", voxel_size, config, not args.no_progress)
        head, rows = train_head(pairs, voxel_size, config, not args.no_progress)
    except (InputError, ValueError) as error:
        print(f"dbenet train-head: {error}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    model = attach_head(model, head, config, args.fpfh_weight)
    provenance = {**read_provenance(args.model),
                  "fpfh_head": {"training": dataclasses.asdict(config), "pairs": len(pairs), "root": args.root.name,
                                "network_from": Path(str(args.model)).name, "final": rows[-1]}}
    save_checkpoint(model, args.out / "model", provenance=provenance)
    with (args.out / "head_metrics.csv").open("w") as stream:
        stream.write(",".join(rows[0]) + "\n")
        stream.writelines(",".join(f"{value:g}" for value in row.values()) + "\n" for row in rows)
    plot_curves(rows, args.out / "head_curves.png")
    last = rows[-1]
    print(f"held-out inlier ratio {last['val_inlier_ratio']:.3f} (control {last['control_inlier_ratio']:.3f}); "
          f"wrote {args.out / 'model.safetensors'}")
    return 0
