"""Peer adapters of bench/compare.py: small_gicp (GICP pairs and scan-to-scan drive) and KISS-ICP
(odometry), plus the identity floor; each returns outcomes / trajectories in compare's terms."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from tqdm import tqdm

from dbenet_core.geometry import invert_transform
from compare_common import DriveRun, GICP_DISTANCE, Outcome, offset_guesses, outcome, relative, require_peer
from dbenet_core.presets import preset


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


def drive_gicp(scans: list[np.ndarray], truth: np.ndarray, threads: int) -> list[DriveRun]:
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
    return [DriveRun(f"small_gicp ({name})", items, np.array(poses) if name == "identity" else None)
            for name, items in frames.items()]


def drive_kiss_icp(scans: list[np.ndarray], truth: np.ndarray, threads: int) -> DriveRun:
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
    return DriveRun("kiss_icp", frames, np.array(poses))


def drive_identity(scans: list[np.ndarray], truth: np.ndarray) -> DriveRun:
    """No registration: every motion estimated as the identity."""
    frames = [outcome("identity", str(index), "outdoor", np.eye(4), relative(truth, index - 1, index), 0.0)
              for index in range(1, len(scans))]
    return DriveRun("identity", frames, np.repeat(np.eye(4)[None], len(scans), axis=0))
