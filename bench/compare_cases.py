"""The cases of bench/compare.py: the real pairs, the synthetic drive (dbenet / FPFH learned odometry
and the peers), the replay of the drive's bag, and the latency / memory scaling with input size."""

from __future__ import annotations

import dataclasses
import json
import os
import resource
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from tqdm import tqdm

from dbenet_core.checkpoints import CheckpointError
from dbenet_core.config import OdometryConfig, RegistrationConfig
from dbenet_core.descriptors import DescriptorError, descriptor_model
from dbenet_core.evaluation.metrics import absolute_trajectory_error, relative_pose_error
from dbenet_core.features import compute_features
from dbenet_core.io import read_points, read_transform
from dbenet_core.odometry import Odometry
from dbenet_core.presets import preset
from dbenet_core.registration import register, register_features
from compare_common import (
    DATA,
    DriveRun,
    GICP_DISTANCE,
    KITTI,
    Outcome,
    PAIRS,
    ROOT,
    drive_truth,
    is_success,
    offset_guesses,
    outcome,
    relative,
    require_peer,
)
from compare_peers import drive_gicp, drive_identity, drive_kiss_icp, gicp_align, gicp_prepare


SCALING_FRACTIONS = (0.25, 0.5, 1.0, 2.0)
SCALING_JITTER = 0.01
NETWORK_GROUPS = ("encoder", "kpfcn", "attention", "decoder")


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


def drive_odometry(method: str, config: RegistrationConfig, clock: NetworkClock | None, scans: list[np.ndarray],
                   truth: np.ndarray) -> DriveRun:
    """:class:`Odometry` over the scans; each frame is scored against its actual reference scan
    (the last accepted one)."""
    odometry = Odometry(config, OdometryConfig(tracking="learned"))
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
    return DriveRun(method, frames, np.array(poses))


def run_drive(descriptors: Descriptors, drive: Any, threads: int) -> tuple[list[DriveRun], np.ndarray]:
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


def trajectory_summary(trajectory: DriveRun, truth: np.ndarray) -> dict[str, Any]:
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
        command = [sys.executable, str(Path(__file__).with_name("compare.py").resolve()), "--scaling-case", method, str(fraction),
                   "--outdoor-model", model, "--threads", str(threads), "--seed", str(seed)]
        completed = subprocess.run(command, capture_output=True, text=True, check=False,
                                   env={**os.environ, "PYTHONPATH": str(ROOT)})
        if completed.returncode != 0:
            raise RuntimeError(f"scaling case {method} x{fraction} failed:\n{completed.stderr[-2000:]}")
        rows.append(json.loads(completed.stdout.strip().splitlines()[-1]))
    return rows
