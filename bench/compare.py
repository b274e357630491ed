"""dbenet side by side with its peers on 2 CPU cores: time and accuracy on the shared real pairs
and on a synthetic drive, and the outdoor pipeline's latency / peak memory against input size.

Methods, all timed in this one process (torch, small_gicp and KISS-ICP limited to ``--threads``;
Open3D and scipy's k-d tree use every core, two on the reference machine):

- ``dbenet``: the shipped models (``DescriptorConfig(name="dbenet", model="indoor" / "outdoor")``)
  through :func:`dbenet_core.registration.register` (pairs) and :class:`Odometry` (drive), with
  the stages of ``result.timings`` and the network's parts (SFCN encoder, KPFCN, attention,
  decoder; timed by forward hooks on the model's top-level modules).
- ``fpfh``: Open3D FPFH through the same ``register`` / ``Odometry`` and RANSAC settings.
- ``small_gicp``: GICP from the identity and from a guess 30 degrees off the truth (about z, and
  about a random axis indoors; rotated about the source centroid), scan-to-scan on the drive.
- ``kiss_icp``: KISS-ICP odometry over the drive (scan-to-map, deskew off: the synthetic scans
  have no motion distortion).
- ``identity``: no registration at all, the floor that a success criterion must beat.

Ratios are computed pair by pair (frame by frame on the drive), ``time_peer / time_dbenet``, then
the median: below 1 the peer is faster. When the dbenet weights are missing, dbenet is reported
as not available and FPFH is the reference (per section: real pairs, drive).

    .venv/bin/python bench/compare.py --scans 100 --threads 2

The peers are benchmark-only dependencies (``pip install small-gicp kiss-icp``).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import os
import platform
import resource
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from dbenet_core.checkpoints import CheckpointError
from dbenet_core.config import RegistrationConfig, preset
from dbenet_core.features import DescriptorError, descriptor_model
from dbenet_core.geometry import invert_transform, make_transform, transform_errors
from dbenet_core.io import read_points, read_transform
from dbenet_core.metrics import (
    KITTI_MAX_RRE_DEG,
    KITTI_MAX_RTE,
    PAIR_MAX_ROTATION_DEG,
    PAIR_MAX_TRANSLATION,
    absolute_trajectory_error,
    kitti_success,
    relative_pose_error,
)
from dbenet_core.odometry import Odometry
from dbenet_core.registration import compute_features, register, register_features
from dbenet_core.synthetic import generate_drive

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
KITTI = "kitti/seq00_000000_000001/"
OFFSET_DEG = 30.0
SCALING_FRACTIONS = (0.25, 0.5, 1.0, 2.0)
SCALING_JITTER = 0.01
NETWORK_GROUPS = ("encoder", "kpfcn", "attention", "decoder")
PEERS = {"small_gicp": "small-gicp", "kiss_icp": "kiss-icp"}
GICP_DISTANCE = {"indoor": 0.25, "outdoor": 1.0}


@dataclass(frozen=True)
class Pair:
    """A real pair: source / target / ground-truth ``T_target_source`` files under the data folder."""

    name: str
    source: str
    target: str
    truth: str
    preset: str


PAIRS = (
    Pair("3DMatch demo", "3dmatch/geotransformer_demo/src.npy", "3dmatch/geotransformer_demo/ref.npy",
         "3dmatch/geotransformer_demo/gt.npy", "indoor"),
    Pair("redkitchen 5->0", "3dmatch/redkitchen_0_5/cloud_bin_5.npy", "3dmatch/redkitchen_0_5/cloud_bin_0.npy",
         "3dmatch/redkitchen_0_5/gt_T_5_to_0.txt", "indoor"),
    Pair("KITTI 1->0", KITTI + "000001.bin", KITTI + "000000.bin", KITTI + "T_velo1_to_velo0_icp.txt", "outdoor"),
)


@dataclass
class Outcome:
    """One timed estimate of ``T_target_source``: wall seconds, the stages' seconds, errors
    (degrees, metres) against the ground truth and whether they meet the case's success criterion."""

    method: str
    case: str
    seconds: float
    rotation_error_deg: float
    translation_error: float
    success: bool
    accepted: bool | None = None
    stages: dict[str, float] = field(default_factory=dict)
    seed_successes: int | None = None
    seed_accepted: int | None = None
    seeds: int | None = None


def require_peer(module: str) -> Any:
    """Import a benchmark-only peer, or exit with the command that installs it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise SystemExit(f"bench/compare.py needs the peer {module!r}: pip install {PEERS[module]} "
                         "(benchmark-only dependency)") from None


def peer_versions() -> dict[str, str]:
    """Versions of the packages whose speed is compared."""
    from importlib.metadata import version

    names = ("numpy", "torch", "open3d", "small_gicp", "kiss-icp")
    return {name: version(name) for name in names}


def is_success(protocol: str, transformation: np.ndarray, truth: np.ndarray) -> tuple[float, float, bool]:
    """``(rotation error deg, translation error m, success)``: indoor RE < PAIR_MAX_ROTATION_DEG
    and TE < PAIR_MAX_TRANSLATION (15 deg, 0.3 m); outdoor (KITTI, drive) RTE < 2 m and RRE < 5 deg."""
    rotation_error, translation_error = transform_errors(transformation, truth)
    if protocol == "indoor":
        success = rotation_error < PAIR_MAX_ROTATION_DEG and translation_error < PAIR_MAX_TRANSLATION
        return rotation_error, translation_error, success
    return rotation_error, translation_error, kitti_success(translation_error, rotation_error)


def outcome(method: str, case: str, protocol: str, transformation: np.ndarray, truth: np.ndarray, seconds: float,
            **extra: Any) -> Outcome:
    """An :class:`Outcome` scored against ``truth`` by the ``protocol``'s success criterion."""
    rotation_error, translation_error, success = is_success(protocol, transformation, truth)
    return Outcome(method, case, seconds, rotation_error, translation_error, success, **extra)


def rotation_about(centre: np.ndarray, axis: np.ndarray, degrees: float) -> np.ndarray:
    """4x4 rotation by ``degrees`` about ``axis`` through the point ``centre`` (metres)."""
    rotation = Rotation.from_rotvec(np.radians(degrees) * axis / np.linalg.norm(axis)).as_matrix()
    return make_transform(rotation, centre - rotation @ centre)


def offset_guesses(protocol: str, source: np.ndarray, truth: np.ndarray, seed: int) -> dict[str, np.ndarray]:
    """Initial guesses for local methods: identity and the truth rotated 30 degrees about the source
    centroid, about z (both protocols) and about a seeded random axis (indoor)."""
    centre = source.mean(axis=0).astype(np.float64)
    guesses = {"identity": np.eye(4), "30 deg z": truth @ rotation_about(centre, np.array([0.0, 0.0, 1.0]), OFFSET_DEG)}
    if protocol == "indoor":
        axis = np.random.default_rng(seed).normal(size=3)
        guesses["30 deg random axis"] = truth @ rotation_about(centre, axis, OFFSET_DEG)
    return guesses


class NetworkClock:
    """Seconds spent in each parameter group of a network (SFCN encoder, KPFCN, attention,
    decoder), summed over forwards since :meth:`reset`, from hooks on its top-level modules."""

    def __init__(self, model: torch.nn.Module) -> None:
        self.seconds: dict[str, float] = {}
        self._started: dict[int, float] = {}
        groups = [group for group in NETWORK_GROUPS if group in model.GROUP_PREFIXES]
        for group in groups:
            for module in model.group_modules(group):
                module.register_forward_pre_hook(self._start)
                module.register_forward_hook(self._stopper(group))
        self.reset()

    def reset(self) -> None:
        """Start a new measurement."""
        self.seconds = dict.fromkeys(NETWORK_GROUPS, 0.0)

    def _start(self, module: torch.nn.Module, inputs: Any) -> None:
        self._started[id(module)] = time.perf_counter()

    def _stopper(self, group: str) -> Callable[..., None]:
        def stop(module: torch.nn.Module, inputs: Any, output: Any) -> None:
            self.seconds[group] += time.perf_counter() - self._started.pop(id(module))

        return stop


@dataclass
class Descriptors:
    """The configurations of the descriptor-based methods per preset (dbenet only for the presets
    whose weights load), the network clocks of those models, and why the others are not available."""

    configs: dict[str, dict[str, RegistrationConfig]]
    clocks: dict[str, NetworkClock]
    dbenet_missing: str | None

    def reference(self, presets: tuple[str, ...]) -> str:
        """The method ratios are taken against on cases of ``presets``: dbenet when the weights of
        one of them load, else FPFH."""
        return "dbenet" if any(name in self.configs["dbenet"] for name in presets) else "fpfh"


def descriptor_config(preset_name: str, name: str, model: str | None = None) -> RegistrationConfig:
    """The preset with the descriptor ``name`` (and the dbenet ``model`` name or checkpoint path)."""
    config = preset(preset_name)
    options = dataclasses.replace(config.descriptor, name=name, model=model or config.descriptor.model)
    return config.replace(descriptor=options)


def load_descriptors(models: dict[str, str]) -> Descriptors:
    """FPFH and, when its weights load, dbenet configurations for the ``indoor`` / ``outdoor``
    presets; ``models`` maps a preset to a shipped model name or a checkpoint path."""
    configs: dict[str, dict[str, RegistrationConfig]] = {"fpfh": {}, "dbenet": {}}
    clocks, missing = {}, []
    for preset_name, model in models.items():
        configs["fpfh"][preset_name] = descriptor_config(preset_name, "fpfh")
        config = descriptor_config(preset_name, "dbenet", model)
        try:
            network = descriptor_model(config)
        except (CheckpointError, DescriptorError) as error:
            missing.append(f"{preset_name}: {error}")
            continue
        configs["dbenet"][preset_name] = config
        clocks[preset_name] = NetworkClock(network)
    return Descriptors(configs, clocks, "; ".join(missing) or None)


def network_stages(clock: NetworkClock | None, timings: dict[str, float], features: float) -> dict[str, float]:
    """``timings`` plus the ``features`` seconds of the clouds described in this call and, when
    ``clock`` is given, the network's parts and ``voxelise + pyramid + glue`` (the rest of them)."""
    stages = {**timings, "features": features}
    if clock is not None:
        stages.update(clock.seconds)
        stages["voxelise + pyramid + glue"] = features - sum(clock.seconds.values())
    return stages


@dataclass
class GicpCloud:
    """A cloud prepared by small_gicp (downsampled, covariances, k-d tree) and the seconds it took."""

    cloud: Any
    tree: Any
    seconds: float


def gicp_prepare(points: np.ndarray, voxel: float, threads: int) -> GicpCloud:
    """small_gicp's preprocessing of ``[N, 3]`` points (metres) at ``voxel`` m."""
    small_gicp = require_peer("small_gicp")
    points = np.asarray(points, dtype=np.float64)
    started = time.perf_counter()
    cloud, tree = small_gicp.preprocess_points(points, downsampling_resolution=voxel, num_threads=threads)
    return GicpCloud(cloud, tree, time.perf_counter() - started)


def gicp_align(source: GicpCloud, target: GicpCloud, guess: np.ndarray, distance: float,
               threads: int) -> tuple[np.ndarray, float]:
    """GICP ``T_target_source`` of prepared clouds from ``guess`` with correspondences within
    ``distance`` m; returns the transform and the seconds of the alignment alone."""
    small_gicp = require_peer("small_gicp")
    started = time.perf_counter()
    result = small_gicp.align(target.cloud, source.cloud, target.tree, init_T_target_source=guess,
                              registration_type="GICP", max_correspondence_distance=distance, num_threads=threads)
    return np.asarray(result.T_target_source), time.perf_counter() - started


def timed_register(source: np.ndarray, target: np.ndarray, config: RegistrationConfig, clock: NetworkClock | None,
                   repeats: int) -> tuple[Any, dict[str, float]]:
    """``register`` ``repeats`` times after an untimed warm-up (the features of every 10th source
    point): the first result and the median of each stage's seconds (``total`` included; the
    network's parts when ``clock`` is given)."""
    compute_features(source[::10], config, "warm-up")
    results, runs = [], []
    for _ in range(repeats):
        if clock is not None:
            clock.reset()
        result = register(source, target, config)
        features = result.timings["features_source"] + result.timings["features_target"]
        results.append(result)
        runs.append(network_stages(clock, result.timings, features))
    return results[0], {key: float(np.median([run[key] for run in runs])) for key in runs[0]}


def seed_outcomes(source: np.ndarray, target: np.ndarray, config: RegistrationConfig, protocol: str,
                  truth: np.ndarray, seeds: int) -> tuple[int, int]:
    """Successes and acceptances of ``register`` over keypoint-sampling / RANSAC seeds 0 .. seeds-1
    (features computed once): one seed's outcome on a pair whose inlier ratio is below 1 % is a coin toss."""
    source_features, target_features = compute_features(source, config, "source"), compute_features(target, config, "target")
    successes = accepted = 0
    for seed in range(seeds):
        seeded = config.replace(match=dataclasses.replace(config.match, seed=seed),
                                ransac=dataclasses.replace(config.ransac, seed=seed))
        result = register_features(source_features, target_features, seeded)
        successes += is_success(protocol, result.transformation, truth)[2]
        accepted += result.accepted
    return successes, accepted


def run_pairs(descriptors: Descriptors, repeats: int, threads: int, seed: int, ransac_seeds: int) -> list[Outcome]:
    """Every method on every real pair; times are medians over ``repeats``; the descriptor methods'
    success is also counted over ``ransac_seeds`` seeds."""
    outcomes = []
    for pair in tqdm(PAIRS, desc="real pairs", unit="pair"):
        source, target = read_points(DATA / pair.source), read_points(DATA / pair.target)
        truth = read_transform(DATA / pair.truth)
        protocol = pair.preset
        for method, configs in descriptors.configs.items():
            if pair.preset not in configs:
                continue
            clock = descriptors.clocks.get(pair.preset) if method == "dbenet" else None
            result, stages = timed_register(source, target, configs[pair.preset], clock, repeats)
            successes, accepted = seed_outcomes(source, target, configs[pair.preset], protocol, truth, ransac_seeds)
            outcomes.append(outcome(method, pair.name, protocol, result.transformation, truth, stages["total"],
                                    accepted=result.accepted, stages=stages, seed_successes=successes,
                                    seed_accepted=accepted, seeds=ransac_seeds))
        voxel = preset(pair.preset).voxel_size
        prepared = [[gicp_prepare(cloud, voxel, threads) for cloud in (source, target)] for _ in range(repeats)]
        preparation = float(np.median([s.seconds + t.seconds for s, t in prepared]))
        for guess_name, guess in offset_guesses(protocol, source, truth, seed).items():
            runs = [gicp_align(s, t, guess, GICP_DISTANCE[pair.preset], threads) for s, t in prepared]
            alignment = float(np.median([seconds for _, seconds in runs]))
            outcomes.append(outcome(f"small_gicp ({guess_name})", pair.name, protocol, runs[0][0], truth,
                                    preparation + alignment, stages={"preprocess": preparation, "align": alignment}))
        outcomes.append(outcome("identity", pair.name, protocol, np.eye(4), truth, 0.0))
    return outcomes


@dataclass
class Trajectory:
    """A method's drive: per-frame outcomes (frames 1..N-1, relative motion against its reference
    scan) and the estimated poses ``T_first_sensor`` [N, 4, 4] (None when it builds none)."""

    method: str
    frames: list[Outcome]
    poses: np.ndarray | None


def drive_truth(poses: np.ndarray) -> np.ndarray:
    """Ground-truth poses relative to the first scan, ``T_first_sensor`` [N, 4, 4]."""
    first = invert_transform(poses[0])
    return np.array([first @ pose for pose in poses])


def relative(poses: np.ndarray, reference: int, frame: int) -> np.ndarray:
    """``T_reference_frame`` from poses ``T_world_sensor``."""
    return invert_transform(poses[reference]) @ poses[frame]


def drive_odometry(method: str, config: RegistrationConfig, clock: NetworkClock | None, scans: list[np.ndarray],
                   truth: np.ndarray) -> Trajectory:
    """:class:`Odometry` over the scans; each frame is scored against its actual reference scan
    (the last accepted one)."""
    odometry = Odometry(config)
    frames, poses, reference = [], [], 0
    for index, scan in enumerate(tqdm(scans, desc=f"drive {method}", unit="scan")):
        if clock is not None:
            clock.reset()
        started = time.perf_counter()
        step = odometry.register_frame(scan)
        seconds = time.perf_counter() - started
        poses.append(step.pose)
        if step.result is not None:
            timings = {key: value for key, value in step.result.timings.items() if not key.startswith("features_")}
            stages = {**network_stages(clock, timings, seconds - timings["total"]), "frame": seconds}
            frames.append(outcome(method, str(index), "outdoor", step.result.transformation,
                                  relative(truth, reference, index), seconds, accepted=step.accepted, stages=stages))
        if step.accepted or step.reinitialized:
            reference = index
    return Trajectory(method, frames, np.array(poses))


def drive_gicp(scans: list[np.ndarray], truth: np.ndarray, threads: int) -> list[Trajectory]:
    """small_gicp scan-to-scan (each scan prepared once, its predecessor's preparation reused)
    from the identity (chained into a trajectory) and from the true motion 30 degrees off about z."""
    voxel, distance = preset("outdoor").voxel_size, GICP_DISTANCE["outdoor"]
    previous = gicp_prepare(scans[0], voxel, threads)
    pose, poses = np.eye(4), [np.eye(4)]
    frames: dict[str, list[Outcome]] = {}
    for index in tqdm(range(1, len(scans)), desc="drive small_gicp", unit="scan"):
        current = gicp_prepare(scans[index], voxel, threads)
        motion = relative(truth, index - 1, index)
        for guess_name, guess in offset_guesses("outdoor", scans[index], motion, index).items():
            transformation, seconds = gicp_align(current, previous, guess, distance, threads)
            frames.setdefault(guess_name, []).append(outcome(
                f"small_gicp ({guess_name})", str(index), "outdoor", transformation, motion, current.seconds + seconds,
                stages={"preprocess": current.seconds, "align": seconds}))
            if guess_name == "identity":
                pose = pose @ transformation
                poses.append(pose)
        previous = current
    return [Trajectory(f"small_gicp ({name})", items, np.array(poses) if name == "identity" else None)
            for name, items in frames.items()]


def drive_kiss_icp(scans: list[np.ndarray], truth: np.ndarray, threads: int) -> Trajectory:
    """KISS-ICP's ``register_frame`` over the scans (its defaults, max range 80 m like the outdoor
    preset, deskew off); frame i is scored by its relative motion to frame i - 1."""
    require_peer("kiss_icp")
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    config = KISSConfig()
    config.data.max_range, config.data.deskew = preset("outdoor").voxel.max_range, False
    config.mapping.voxel_size = config.data.max_range / 100.0
    config.registration.max_num_threads = threads
    odometry = KissICP(config)
    frames, poses = [], []
    for index, scan in enumerate(tqdm(scans, desc="drive kiss_icp", unit="scan")):
        started = time.perf_counter()
        odometry.register_frame(np.asarray(scan, dtype=np.float64), np.empty(0))
        seconds = time.perf_counter() - started
        poses.append(odometry.last_pose.copy())
        if index > 0:
            estimate = invert_transform(poses[index - 1]) @ poses[index]
            motion = relative(truth, index - 1, index)
            frames.append(outcome("kiss_icp", str(index), "outdoor", estimate, motion, seconds))
    return Trajectory("kiss_icp", frames, np.array(poses))


def drive_identity(scans: list[np.ndarray], truth: np.ndarray) -> Trajectory:
    """No registration: every motion estimated as the identity."""
    frames = [outcome("identity", str(index), "outdoor", np.eye(4), relative(truth, index - 1, index), 0.0)
              for index in range(1, len(scans))]
    return Trajectory("identity", frames, np.repeat(np.eye(4)[None], len(scans), axis=0))


def run_drive(descriptors: Descriptors, drive: Any, threads: int) -> tuple[list[Trajectory], np.ndarray]:
    """Every method over a synthetic ``drive``; returns the trajectories and the ground-truth
    poses ``T_first_sensor``."""
    scans = [scan[:, :3] for scan in drive.scans]
    truth = drive_truth(drive.poses)
    trajectories = [drive_odometry(method, configs["outdoor"], descriptors.clocks.get("outdoor") if method == "dbenet"
                                   else None, scans, truth)
                    for method, configs in descriptors.configs.items() if "outdoor" in configs]
    trajectories += drive_gicp(scans, truth, threads)
    trajectories.append(drive_kiss_icp(scans, truth, threads))
    trajectories.append(drive_identity(scans, truth))
    return trajectories, truth


def run_replay(descriptors: Descriptors, drive: Any) -> dict[str, dict[str, Any]]:
    """The node's code path offline: the drive written as a rosbag2 (KITTI layout -> kitti2bag) and
    run through ``dbenet_ros.replay.replay`` (bag reading, PointCloud2 decoding, ``Odometry``, output
    messages written to a bag) per descriptor method with the outdoor preset; returns its per-frame
    latency (ms), counts and trajectory errors."""
    import tempfile

    from dbenet_ros.demo import write_drive_bag
    from dbenet_ros.replay import replay

    results = {}
    with tempfile.TemporaryDirectory(prefix="dbenet_compare_") as folder:
        bag, _, truth = write_drive_bag(drive, Path(folder))
        for method, configs in descriptors.configs.items():
            if "outdoor" in configs:
                metrics = replay(bag, Path(folder) / f"replay_{method}", configs["outdoor"], ground_truth_poses=truth).metrics
                results[method] = {key: metrics.get(key) for key in ("latency", "counts", "ate_m", "rpe_translation_m")}
    return results


def trajectory_summary(trajectory: Trajectory, truth: np.ndarray) -> dict[str, Any]:
    """Frame times, pair success and (when poses exist) ATE / RPE (delta 1 frame) of a drive."""
    summary = time_summary(trajectory.frames)
    if trajectory.poses is not None:
        translation, rotation = relative_pose_error(trajectory.poses, truth)
        summary.update(ate_rmse=absolute_trajectory_error(trajectory.poses, truth).rmse,
                       rpe_translation_rmse=translation.rmse, rpe_rotation_rmse_deg=rotation.rmse)
    return summary


def time_summary(outcomes: list[Outcome]) -> dict[str, Any]:
    """Count, success rate, acceptance rate (descriptor methods) and median / 95th-percentile seconds."""
    seconds = np.array([item.seconds for item in outcomes])
    accepted = [item.accepted for item in outcomes if item.accepted is not None]
    return {
        "count": len(outcomes),
        "success_rate": float(np.mean([item.success for item in outcomes])),
        "accepted_rate": float(np.mean(accepted)) if accepted else None,
        "median_s": float(np.median(seconds)),
        "p95_s": float(np.percentile(seconds, 95)),
    }


def median_ratios(outcomes: list[Outcome], reference: str) -> dict[str, float]:
    """Per method, the median over cases of ``seconds / seconds of the reference`` on the same case."""
    reference_seconds = {item.case: item.seconds for item in outcomes if item.method == reference}
    ratios: dict[str, list[float]] = {}
    for item in outcomes:
        if item.case in reference_seconds and item.method != "identity":
            ratios.setdefault(item.method, []).append(item.seconds / reference_seconds[item.case])
    return {method: float(np.median(values)) for method, values in ratios.items()}


def scaled_cloud(points: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    """``fraction`` of the points: a seeded random subset below 1; above 1 the cloud stacked with
    copies jittered by ``SCALING_JITTER`` m (Gaussian, per axis)."""
    rng = np.random.default_rng(seed)
    copies = int(np.ceil(fraction))
    stacked = np.concatenate([points] + [points + rng.normal(0.0, SCALING_JITTER, points.shape).astype(points.dtype)
                                         for _ in range(copies - 1)])
    count = int(round(fraction * len(points)))
    return stacked[np.sort(rng.choice(len(stacked), count, replace=False))] if count < len(stacked) else stacked


def peak_rss_mib() -> float:
    """Peak resident memory of this process image, MiB: ``VmHWM`` of /proc/self/status where the
    kernel has it, else ``ru_maxrss`` (KiB on Linux), which a child started by subprocess inherits
    from its parent's peak and so cannot tell small cases apart."""
    status = Path("/proc/self/status")
    if status.is_file():
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def scaling_case(method: str, fraction: float, model: str, threads: int, seed: int) -> dict[str, Any]:
    """One KITTI 1->0 registration with ``fraction`` of both scans' points by ``method`` (dbenet,
    fpfh, or small_gicp from the identity): the pair latency (s), the odometry-frame latency (the
    source scan's features or preprocessing plus the estimation, the target's being reused), the
    source's keypoints (points after voxelisation) and the peak memory before and after (MiB)."""
    source = scaled_cloud(read_points(DATA / KITTI / "000001.bin"), fraction, seed)
    target = scaled_cloud(read_points(DATA / KITTI / "000000.bin"), fraction, seed + 1)
    if method == "small_gicp":
        require_peer("small_gicp")
        before = peak_rss_mib()
        voxel = preset("outdoor").voxel_size
        prepared_source, prepared_target = (gicp_prepare(cloud, voxel, threads) for cloud in (source, target))
        _, seconds = gicp_align(prepared_source, prepared_target, np.eye(4), GICP_DISTANCE["outdoor"], threads)
        frame, target_seconds = prepared_source.seconds + seconds, prepared_target.seconds
        keypoints = prepared_source.cloud.size()
    else:
        config = descriptor_config("outdoor", method, model)
        if method == "dbenet":
            descriptor_model(config)
        before = peak_rss_mib()
        source_features = compute_features(source, config, "source")
        target_features = compute_features(target, config, "target")
        result = register_features(source_features, target_features, config)
        frame = sum(source_features.timings.values()) + result.timings["total"]
        target_seconds, keypoints = sum(target_features.timings.values()), len(source_features.keypoints)
    return {"method": method, "fraction": fraction, "input_points": len(source), "keypoints": int(keypoints),
            "latency_s": frame + target_seconds, "frame_latency_s": frame, "rss_before_mib": before,
            "peak_rss_mib": peak_rss_mib()}


def run_scaling(methods: list[str], model: str, threads: int, seed: int) -> list[dict[str, Any]]:
    """Each (method, fraction) case in its own subprocess, so that its peak memory is its own."""
    rows = []
    cases = [(method, fraction) for method in methods for fraction in SCALING_FRACTIONS]
    for method, fraction in tqdm(cases, desc="scaling", unit="case"):
        command = [sys.executable, str(Path(__file__).resolve()), "--scaling-case", method, str(fraction),
                   "--outdoor-model", model, "--threads", str(threads), "--seed", str(seed)]
        completed = subprocess.run(command, capture_output=True, text=True, check=False,
                                   env={**os.environ, "PYTHONPATH": str(ROOT)})
        if completed.returncode != 0:
            raise RuntimeError(f"scaling case {method} x{fraction} failed:\n{completed.stderr[-2000:]}")
        rows.append(json.loads(completed.stdout.strip().splitlines()[-1]))
    return rows


def plot_scaling(rows: list[dict[str, Any]], path: Path) -> None:
    """Latency and peak memory against input points, one line per method, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot

    figure, (latency, memory) = pyplot.subplots(1, 2, figsize=(10, 4))
    for method in dict.fromkeys(row["method"] for row in rows):
        own = [row for row in rows if row["method"] == method]
        points = [row["input_points"] for row in own]
        latency.semilogy(points, [row["frame_latency_s"] for row in own], marker="o", label=method)
        memory.plot(points, [row["peak_rss_mib"] - row["rss_before_mib"] for row in own], marker="o", label=method)
    latency.set(xlabel="input points per scan", ylabel="odometry-frame latency (s)", title="KITTI 1->0, outdoor preset")
    memory.set(xlabel="input points per scan", ylabel="peak RSS added by the registration (MiB)",
               title="peak memory (one process per case)")
    for axes in (latency, memory):
        axes.grid(True, alpha=0.3)
        axes.legend()
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    pyplot.close(figure)


def table(header: list[str], rows: list[list[Any]]) -> str:
    """A Markdown table; floats with three decimals, None as a dash."""
    def cell(value: Any) -> str:
        if value is None:
            return "-"
        return f"{value:.3f}" if isinstance(value, float) else str(value)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(value) for value in row) + " |" for row in rows]
    return "\n".join(lines)


def percent(rate: float | None) -> str:
    return "-" if rate is None else f"{100.0 * rate:.0f} %"


def slower_sentences(ratios: dict[str, float], reference: str, where: str) -> list[str]:
    """Plain statements of every method faster than the reference (ratio < 1)."""
    faster = sorted((ratio, method) for method, ratio in ratios.items() if method != reference and ratio < 1.0)
    return [f"- {where}: {reference} is **{1.0 / ratio:.1f}x slower** than {method} "
            f"(median per-case ratio {ratio:.3f})." for ratio, method in faster]


def pair_section(outcomes: list[dict[str, Any]], ratios: dict[str, float], reference: str) -> str:
    """Tables of the real pairs (outcomes as :class:`Outcome` dicts): every outcome, the median
    ratios, then the stages of the descriptor methods."""
    reference_seconds = {item["case"]: item["seconds"] for item in outcomes if item["method"] == reference}
    rows = [[item["case"], item["method"], item["seconds"], ratios_of(item, reference_seconds),
             item["rotation_error_deg"], item["translation_error"], yes_no(item["success"]), yes_no(item["accepted"]),
             seed_counts(item)] for item in outcomes]
    described = [item for item in outcomes if item["method"] in ("dbenet", "fpfh")]
    stage_names = list(dict.fromkeys(key for item in described for key in item["stages"]))
    stages = [[item["case"], item["method"]] + [item["stages"].get(name) for name in stage_names] for item in described]
    return "\n\n".join([
        table(["pair", "method", "time s", f"x {reference}", "RE deg", "TE m", "success", "accepted",
               "success / accepted over seeds"], rows),
        f"Median per-pair time ratio to {reference} (below 1: faster than {reference}) and successes:",
        table(["method", f"median time / {reference}", "successes"], [
            [method, ratios.get(method), f"{sum(item['success'] for item in own)} / {len(own)}"]
            for method, own in by_method(outcomes).items()]),
        "Stages (seconds, medians; `features` = both clouds; the network's parts are summed over both clouds):",
        table(["pair", "method"] + stage_names, stages),
    ])


def by_method(outcomes: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Outcome dicts grouped by method, in order of first appearance."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for item in outcomes:
        groups.setdefault(item["method"], []).append(item)
    return groups


def ratios_of(item: dict[str, Any], reference_seconds: dict[str, float]) -> float | None:
    """An outcome's time over the reference's on the same case (None for the identity and where
    the reference did not run)."""
    if item["method"] == "identity" or item["case"] not in reference_seconds:
        return None
    return item["seconds"] / reference_seconds[item["case"]]


def seed_counts(item: dict[str, Any]) -> str | None:
    """``successes / accepted of seeds`` of a descriptor method's outcome (None for the others)."""
    if item.get("seeds") is None:
        return None
    return f"{item['seed_successes']} / {item['seed_accepted']} of {item['seeds']}"


def yes_no(flag: bool | None) -> str | None:
    return None if flag is None else ("yes" if flag else "no")


def drive_section(summaries: dict[str, dict[str, Any]], ratios: dict[str, float], reference: str,
                  stages: dict[str, float]) -> str:
    """Table of the drive: frame times, ratios, success, acceptance, ATE / RPE; then the reference's stages."""
    rows = [[method, item["count"], item["median_s"], item["p95_s"], ratios.get(method), percent(item["success_rate"]),
             percent(item["accepted_rate"]), item.get("ate_rmse"), item.get("rpe_translation_rmse"),
             item.get("rpe_rotation_rmse_deg")] for method, item in summaries.items()]
    header = ["method", "frames", "median frame s", "p95 frame s", f"median x {reference}", "pair success", "accepted",
              "ATE RMSE m", "RPE m/frame", "RPE deg/frame"]
    stage_rows = [[name, value] for name, value in stages.items()]
    return "\n\n".join([table(header, rows), f"Median stages of a {reference} odometry frame (seconds; `features`: "
                        "the new scan's; `total`: `register()` on the features; `frame`: the whole call):",
                        table(["stage", "median s"], stage_rows)])


def scaling_section(rows: list[dict[str, Any]]) -> str:
    """Table of the scaling cases."""
    body = [[row["method"], f"{100 * row['fraction']:.0f} %", row["input_points"], row["keypoints"],
             row["frame_latency_s"], row["latency_s"], row["rss_before_mib"], row["peak_rss_mib"],
             row["peak_rss_mib"] - row["rss_before_mib"]] for row in rows]
    return table(["method", "of the scan", "input points", "source keypoints", "frame latency s", "pair latency s",
                  "RSS before MiB", "peak RSS MiB", "added MiB"], body)


def markdown(report: dict[str, Any], baseline: dict[str, Any] | None = None) -> str:
    """The whole report as Markdown (with a before / after section when ``baseline`` is given)."""
    pair_reference, drive_reference, machine = report["pair_reference"], report["drive_reference"], report["machine"]
    versions = ", ".join(f"{name} {version}" for name, version in report["versions"].items())
    dbenet_line = f"dbenet models: {report['models']}."
    if report["dbenet_missing"] is not None:
        dbenet_line += (f" **Not available**: {report['dbenet_missing']}. Ratios on those cases are taken against "
                        "FPFH when no dbenet model ran in the section, else left out.")
    slower = (slower_sentences(report["pair_ratios"], pair_reference, "real pairs")
              + slower_sentences(report["drive_ratios"], drive_reference, "drive frames"))
    return "\n\n".join([
        "# dbenet against its peers: time and accuracy on 2 CPU cores",
        f"Command: `{report['command']}`",
        f"Machine: {machine['cpu']}, {machine['cores']} CPU cores shared with other work, no GPU, "
        f"{machine['threads']} threads for every method; Python {machine['python']}; {versions}. "
        f"Started {report['started']}, took {report['wall_s']:.0f} s.",
        dbenet_line,
        f"Success: indoor RE < {PAIR_MAX_ROTATION_DEG:g} deg and TE < {PAIR_MAX_TRANSLATION:g} m; KITTI and drive "
        f"pairs RTE < {KITTI_MAX_RTE:g} m and RRE < {KITTI_MAX_RRE_DEG:g} deg (the KITTI criterion). Consecutive scans move about 1 m, so the `identity` row (no registration) already meets the "
        "outdoor criterion: read the errors, ATE and RPE, not only the success rate. Ratios are per pair (per frame "
        f"on the drive) `time / time of the reference` (real pairs: {pair_reference}, drive: {drive_reference}), "
        "then the median; below 1 the method is faster than the reference.",
        "## Where the reference is slower",
        "\n".join(slower) or "- The reference is not slower than any peer here.",
        *(["## Before and after", baseline_section(report, baseline)] if baseline is not None else []),
        "## Real pairs",
        "Pair mode: every method starts from the raw points of both clouds (dbenet / FPFH: `register()` with the "
        "preset's RANSAC; small_gicp: `preprocess_points` of both at the preset voxel + `align`, GICP, correspondences "
        f"within {GICP_DISTANCE['indoor']} m indoor / {GICP_DISTANCE['outdoor']} m outdoor). Runs per pair: "
        f"{report['repeats']} (median); `success / accepted over seeds` repeats the registration with keypoint-sampling "
        f"and RANSAC seeds 0 .. {report['ransac_seeds'] - 1} on the same features. The KITTI reference is the ICP-refined `T_velo1_to_velo0_icp.txt`; the "
        "ground-truth rotations are projected onto SO(3).",
        pair_section(report["pair_outcomes"], report["pair_ratios"], pair_reference),
        f"## Synthetic drive ({report['scans']} scans, seed {report['seed']})",
        "Odometry mode, per frame: dbenet / FPFH `Odometry.register_frame` (one new scan described, the previous "
        "accepted scan's features reused, constant-velocity prior); small_gicp scan-to-scan with the previous scan's "
        "preprocessing reused (identity guess, chained into a trajectory; the 30 deg guess is scored per pair only); "
        "KISS-ICP `register_frame` (scan-to-map, deskew off). ATE after SE(3) alignment; RPE over 1 frame.",
        drive_section(report["drive_summaries"], report["drive_ratios"], drive_reference,
                      report["drive_reference_stages"]),
        "### The node's code path: `replay` over the drive as a rosbag2",
        "The same drive written in the KITTI layout, converted by `kitti2bag` and replayed offline with "
        "`dbenet_ros.replay.replay` (outdoor preset, this run's torch threads; the node's YAML uses 1): bag reading, "
        "PointCloud2 decoding, `Odometry`, and every output message written to a bag. Latency: per frame, from the "
        "decoded cloud to the written outputs.",
        replay_section(report["replay"]),
        "## Scaling of the outdoor pipeline (KITTI 1->0)",
        "Both scans subsampled (seeded) to 25 / 50 % or stacked with a copy jittered by "
        f"{100 * SCALING_JITTER:.0f} cm (200 %). Each case runs in its own subprocess; peak RSS is that process's "
        "peak resident set (`VmHWM`; `ru_maxrss` of a subprocess inherits the parent's peak), imports and model "
        "included; `RSS before` is the peak just before the registration. Frame "
        "latency: the new scan's features + matching + RANSAC (+ refinement), the target's features reused. "
        "One run per case (no warm-up).",
        f"![scaling]({report['plot']})",
        scaling_section(report["scaling"]),
    ]) + "\n"


def replay_section(replays: dict[str, dict[str, Any]]) -> str:
    """Table of the offline replays of the drive bag: per-frame latency and trajectory errors."""
    rows = [[method, item["counts"]["frames"], item["counts"]["accepted"], item["counts"]["rejected"],
             item["latency"]["p50_ms"], item["latency"]["p95_ms"], item["latency"]["max_ms"],
             (item.get("ate_m") or {}).get("rmse"), (item.get("rpe_translation_m") or {}).get("rmse")]
            for method, item in replays.items()]
    return table(["method", "frames", "accepted", "rejected", "latency p50 ms", "latency p95 ms", "latency max ms",
                  "ATE RMSE m", "RPE m/frame"], rows)


def speedup(before: float | None, after: float | None) -> str | None:
    """``before / after`` as ``N.Nx`` (None when either is missing or after is zero)."""
    if before is None or after is None or after <= 0.0:
        return None
    return f"{before / after:.1f}x"


def change(before: Any, after: Any, digits: int = 3) -> str:
    """``before -> after`` with numbers at ``digits`` decimals and ``-`` for a missing value."""
    def text(value: Any) -> str:
        if value is None:
            return "-"
        return f"{value:.{digits}f}" if isinstance(value, float) else str(value)

    return f"{text(before)} -> {text(after)}"


def baseline_section(report: dict[str, Any], baseline: dict[str, Any]) -> str:
    """Before / after tables of the descriptor methods against an earlier run's report: real-pair
    stages and success, drive frame times and ATE, the reference's frame stages and the scaling
    cases; whatever the baseline lacks shows as ``-``."""
    def keyed(outcomes: list[dict[str, Any]]) -> dict[tuple[str, str], dict[str, Any]]:
        return {(item["case"], item["method"]): item for item in outcomes if item["method"] in ("dbenet", "fpfh")}

    old = keyed(baseline.get("pair_outcomes", []))
    stage_names = ("features", "matching", "ransac", "refine", "total")
    pair_rows = []
    for key, item in keyed(report["pair_outcomes"]).items():
        before = old.get(key, {})
        errors = [f"{entry['rotation_error_deg']:.2f} / {entry['translation_error']:.3f}" if entry else None
                  for entry in (before, item)]
        pair_rows.append([key[0], key[1]]
                         + [change(before.get("stages", {}).get(name), item["stages"].get(name)) for name in stage_names]
                         + [speedup(before.get("seconds"), item["seconds"]),
                            change(yes_no(before.get("success")), yes_no(item["success"])), change(*errors)])
    old_drive = baseline.get("drive_summaries", {})
    drive_rows = [[method, change(old_drive.get(method, {}).get("median_s"), item["median_s"]),
                   speedup(old_drive.get(method, {}).get("median_s"), item["median_s"]),
                   change(old_drive.get(method, {}).get("p95_s"), item["p95_s"]),
                   change(old_drive.get(method, {}).get("ate_rmse"), item.get("ate_rmse")),
                   change(percent(old_drive.get(method, {}).get("accepted_rate")), percent(item["accepted_rate"]))]
                  for method, item in report["drive_summaries"].items() if method in ("dbenet", "fpfh")]
    old_stages = baseline.get("drive_reference_stages", {})
    stage_rows = [[name, old_stages.get(name), value, speedup(old_stages.get(name), value)]
                  for name, value in report["drive_reference_stages"].items()]
    old_scaling = {(row["method"], row["fraction"]): row for row in baseline.get("scaling", [])}
    scaling_rows = []
    for row in report["scaling"]:
        before = old_scaling.get((row["method"], row["fraction"]), {})
        scaling_rows.append([row["method"], f"{100 * row['fraction']:.0f} %",
                             change(before.get("frame_latency_s"), row["frame_latency_s"]),
                             speedup(before.get("frame_latency_s"), row["frame_latency_s"]),
                             change(before.get("peak_rss_mib"), row["peak_rss_mib"], digits=0)])
    return "\n\n".join([
        f"Baseline: the run of {baseline.get('started', '?')} (`{baseline.get('command', '?')}`), same machine; "
        "`before -> after` in seconds unless marked. Speed-ups are of whole-call times; the machine's load differs "
        "between the runs.",
        "Real pairs (stages in seconds, `features` = both clouds):",
        table(["pair", "method"] + [f"{name} s" for name in stage_names] + ["speed-up", "success", "RE deg / TE m"],
              pair_rows),
        "Drive (odometry frames):",
        table(["method", "median frame s", "speed-up", "p95 frame s", "ATE RMSE m", "accepted"], drive_rows),
        f"Median stages of a {report['drive_reference']} odometry frame:",
        table(["stage", "before s", "after s", "speed-up"], stage_rows),
        "Scaling cases (KITTI 1->0, frame latency s; peak RSS MiB):",
        table(["method", "of the scan", "frame latency s", "speed-up", "peak RSS MiB"], scaling_rows),
    ])


def machine(threads: int) -> dict[str, Any]:
    """What the benchmark ran on."""
    return {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(), "threads": threads,
            "python": platform.python_version(), "gpu": "none"}


def run(args: argparse.Namespace) -> dict[str, Any]:
    """The whole comparison; returns the JSON-safe report."""
    started, wall = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), time.perf_counter()
    for peer in PEERS:
        require_peer(peer)
    models = {"indoor": args.indoor_model, "outdoor": args.outdoor_model}
    descriptors = load_descriptors(models)
    pair_reference, drive_reference = descriptors.reference(("indoor", "outdoor")), descriptors.reference(("outdoor",))
    pair_outcomes = run_pairs(descriptors, args.repeats, args.threads, args.seed, args.ransac_seeds)
    drive = generate_drive(num_scans=args.scans, seed=args.seed, progress=True)
    trajectories, truth = run_drive(descriptors, drive, args.threads)
    replays = run_replay(descriptors, drive)
    frames = [frame for trajectory in trajectories for frame in trajectory.frames]
    reference_frames = next(t.frames for t in trajectories if t.method == drive_reference)
    drive_stages = {key: float(np.median([frame.stages[key] for frame in reference_frames]))
                    for key in reference_frames[0].stages}
    scaling_methods = [method for method, configs in descriptors.configs.items() if "outdoor" in configs]
    scaling_methods.append("small_gicp")
    scaling = run_scaling(scaling_methods, args.outdoor_model, args.threads, args.seed)
    return {
        "command": args.command, "started": started, "machine": machine(args.threads), "versions": peer_versions(),
        "pair_reference": pair_reference, "drive_reference": drive_reference,
        "dbenet_missing": descriptors.dbenet_missing, "repeats": args.repeats,
        "scans": args.scans, "seed": args.seed,
        "pair_outcomes": [dataclasses.asdict(item) for item in pair_outcomes],
        "pair_ratios": median_ratios(pair_outcomes, pair_reference),
        "drive_summaries": {t.method: trajectory_summary(t, truth) for t in trajectories},
        "drive_ratios": median_ratios(frames, drive_reference), "drive_reference_stages": drive_stages,
        "drive_frames": [dataclasses.asdict(frame) for frame in frames], "replay": replays,
        "ransac_seeds": args.ransac_seeds,
        "scaling": scaling, "plot": os.path.relpath(args.plot, args.markdown.parent), "models": models,
        "wall_s": time.perf_counter() - wall,
    }


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=100, help="scans of the synthetic drive (at least 2)")
    parser.add_argument("--repeats", type=int, default=3, help="runs per real pair (medians)")
    parser.add_argument("--threads", type=int, default=2, help="threads of every method")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ransac-seeds", type=int, default=5,
                        help="keypoint-sampling / RANSAC seeds whose successes are counted on the real pairs")
    parser.add_argument("--baseline", type=Path, default=ROOT / "docs" / "benchmarks" / "compare_baseline.json",
                        help="an earlier run's JSON report, shown before / after this one (skipped when missing)")
    parser.add_argument("--indoor-model", default="indoor", help="shipped model name or checkpoint path")
    parser.add_argument("--outdoor-model", default="outdoor", help="shipped model name or checkpoint path")
    parser.add_argument("--markdown", type=Path, default=ROOT / "docs" / "benchmarks" / "compare.md")
    parser.add_argument("--plot", type=Path, default=ROOT / "docs" / "images" / "compare_scaling.png")
    parser.add_argument("--scaling-case", nargs=2, metavar=("METHOD", "FRACTION"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.scans < 2 or args.repeats < 1 or args.threads < 1 or args.ransac_seeds < 1:
        parser.error("need --scans >= 2, --repeats >= 1, --threads >= 1 and --ransac-seeds >= 1")
    args.command = ".venv/bin/python bench/compare.py " + " ".join(sys.argv[1:] if argv is None else argv)
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.scaling_case:
        method, fraction = args.scaling_case
        print(json.dumps(scaling_case(method, float(fraction), args.outdoor_model, args.threads, args.seed)))
        return
    if not DATA.is_dir():
        raise SystemExit(f"the shared real data is not at {DATA} (see ../shared/data/README.md)")
    report = run(args)
    plot_scaling(report["scaling"], args.plot)
    args.markdown.parent.mkdir(parents=True, exist_ok=True)
    args.markdown.with_suffix(".json").write_text(json.dumps(report, indent=1) + "\n")
    baseline = json.loads(args.baseline.read_text()) if args.baseline.is_file() else None
    text = markdown(report, baseline)
    args.markdown.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
