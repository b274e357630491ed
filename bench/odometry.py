"""Odometry benchmark (issue 18): dbenet hybrid, dbenet learned, KISS-ICP and small_gicp on the
synthetic drive and the Hilti OS0 keyframes, plus three fault cases on the synthetic drive.

    nice .venv/bin/python bench/odometry.py [--scans 100] [--fault-scans 50] [--threads 1]

dbenet runs through :class:`dbenet_ros.sequential.SequentialStep`, the per-scan step of the node
and ``replay`` (checks in line, as offline; messages built as replay builds them, for its bag): each scan is encoded as a PointCloud2 beforehand and
the timed latency covers its decoding, the odometry and every output message. KISS-ICP:
``register_frame`` with its defaults (max range as the data, deskew off). small_gicp: GICP
scan-to-scan from the constant-velocity guess scaled to the stamps (each scan prepared once).
Errors: ATE after SE(3) alignment and RPE over 1 scan, against the truth at the scans used.

Fault cases (on the first ``--fault-scans`` scans of the drive, the fault from scan ``F`` = half):
- kidnap: from scan F on the sensor is 20 m and 90 degrees away (the scans' points moved);
- gap: 20 scans (2 s) from F missing while the vehicle moves;
- feature-poor: scans F .. F+9 keep only the ground (an open field, where ICP slides).
Per method: the first scan after the fault at which the motion from the last good scan (F - 1) is
right to 0.3 m / 1 deg (issue 18's target), counted in scans after the fault; and the error at the end.
Writes docs/benchmarks/odometry.md and .json (``--out``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from rosbags.typesys import Stores, get_typestore
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dbenet_core.config import DescriptorConfig, OdometryConfig, preset  # noqa: E402
from dbenet_core.datasets.kitti import read_poses, read_times, read_velodyne_bin  # noqa: E402
from dbenet_core.features import set_torch_threads  # noqa: E402
from dbenet_core.geometry import invert_transform, make_transform, motion_magnitude, scale_motion, transform_points  # noqa: E402
from dbenet_core.metrics import absolute_trajectory_error, relative_pose_error  # noqa: E402
from dbenet_core.synthetic import generate_drive  # noqa: E402
from dbenet_core.yardstick import HILTI_PRIOR_SECONDS  # noqa: E402
from dbenet_core.odometry import Odometry  # noqa: E402
from dbenet_ros.outputs import OutputBuilder, OutputOptions  # noqa: E402
from dbenet_ros.sequential import SequentialStep  # noqa: E402
from msg_tools.pointcloud2 import decode_pointcloud2, encode_pointcloud2  # noqa: E402

HILTI = ROOT.parent / "shared" / "data" / "train" / "hilti_os0"
KIDNAP = make_transform(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), [20.0, 0.0, 0.0])
GAP_SCANS, POOR_SCANS, GROUND_Z = 20, 10, -1.3
RECOVERED_M, RECOVERED_DEG = 0.3, 1.0


@dataclass
class Sequence:
    """Scans [N, 3] (sensor frames), their stamps (s) and true poses T_world_sensor; the sensor's
    settings for the peers (max range, voxel m) and the odometry configuration for dbenet."""

    name: str
    scans: list[np.ndarray]
    stamps: np.ndarray
    truth: np.ndarray
    max_range: float
    gicp_voxel: float
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    fault_start: int | None = None


@dataclass
class Run:
    """One method over one sequence: the pose after each scan (T_first_sensor) and its latency (s)."""

    poses: list[np.ndarray]
    latencies: list[float]


def drive_sequence(num_scans: int) -> Sequence:
    drive = generate_drive(num_scans, seed=0)
    return Sequence(f"synthetic drive ({num_scans} scans)", [scan[:, :3] for scan in drive.scans], drive.times,
                    drive.poses, 80.0, 0.5)


def hilti_sequence() -> Sequence:
    files = sorted((HILTI / "velodyne").glob("*.bin"))
    scans = [read_velodyne_bin(path)[:, :3] for path in files]
    # 1.5 s between keyframes: the prior must extrapolate that far (as in the yardstick's walk), keyframes every 2 m.
    odometry = OdometryConfig(tracking_voxel=0.5, max_prior_seconds=HILTI_PRIOR_SECONDS, keyframe_distance=2.0,
                              keyframe_seconds=5.0)
    return Sequence(f"Hilti OS0 keyframes ({len(scans)} scans, 1.5 s apart)", scans, read_times(HILTI / "times.txt"),
                    read_poses(HILTI / "poses.txt"), 40.0, 0.25, odometry)


def faults(sequence: Sequence, count: int) -> list[Sequence]:
    """The kidnap, gap and feature-poor variants of the first ``count`` scans."""
    start = count // 2
    scans, stamps, truth = sequence.scans[:count], sequence.stamps[:count], sequence.truth[:count]
    kidnapped = [scan if i < start else transform_points(scan, invert_transform(KIDNAP)) for i, scan in enumerate(scans)]
    kidnap_truth = np.array([pose if i < start else pose @ KIDNAP for i, pose in enumerate(truth)])
    kept = [i for i in range(count) if not start <= i < start + GAP_SCANS]
    poor = [scan if not start <= i < start + POOR_SCANS else scan[scan[:, 2] < GROUND_Z] for i, scan in enumerate(scans)]
    return [
        Sequence("kidnap 20 m / 90 deg", kidnapped, stamps, kidnap_truth, 80.0, 0.5, fault_start=start),
        Sequence(f"gap of {GAP_SCANS} scans (2 s)", [scans[i] for i in kept], stamps[kept], truth[kept], 80.0, 0.5,
                 fault_start=start),
        Sequence(f"feature-poor: {POOR_SCANS} ground-only scans", poor, stamps, truth, 80.0, 0.5,
                 fault_start=start + POOR_SCANS),
    ]


def run_dbenet(tracking: str, threads: int, asynchronous: bool = False) -> Callable[[Sequence], Run]:
    """dbenet through the per-scan step; ``asynchronous``: the keyframe checks on a worker thread,
    as the node runs them (tracking latency), else in line as replay runs them."""

    def run(sequence: Sequence) -> Run:
        config = preset("outdoor").replace(descriptor=DescriptorConfig(model="outdoor", threads=threads))
        odometry = OdometryConfig(**{**sequence.odometry.__dict__, "tracking": tracking, "threads": threads})
        typestore = get_typestore(Stores.ROS2_JAZZY)  # as replay writes its bag
        step = SequentialStep(Odometry(config, odometry, asynchronous=asynchronous),
                              OutputBuilder(OutputOptions(markers=True), typestore))
        messages = [encode_pointcloud2(scan, stamp_ns=int(round(stamp * 1e9)), frame_id="velo_link", flavour=typestore)
                    for scan, stamp in zip(sequence.scans, sequence.stamps)]
        poses, latencies = [], []
        for msg, stamp in tqdm(list(zip(messages, sequence.stamps)), desc=f"dbenet {tracking}", unit="scan"):
            if asynchronous:
                time.sleep(0.1)  # the sensor's 10 Hz: time for the worker between scans
            started = time.perf_counter()
            cloud = decode_pointcloud2(msg)
            report = step.process(cloud.xyz, int(round(stamp * 1e9)), "velo_link", cloud.time)
            latencies.append(time.perf_counter() - started)
            poses.append(report.step.pose.copy())
        step.close()
        return Run(poses, latencies)

    return run


def run_kiss_icp(threads: int) -> Callable[[Sequence], Run]:
    def run(sequence: Sequence) -> Run:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP

        config = KISSConfig()
        config.data.max_range, config.data.deskew = sequence.max_range, False
        config.mapping.voxel_size = sequence.max_range / 100.0
        config.registration.max_num_threads = threads
        odometry = KissICP(config)
        poses, latencies = [], []
        for scan in tqdm(sequence.scans, desc="kiss_icp", unit="scan"):
            started = time.perf_counter()
            odometry.register_frame(np.asarray(scan, dtype=np.float64), np.empty(0))
            latencies.append(time.perf_counter() - started)
            poses.append(odometry.last_pose.copy())
        return Run(poses, latencies)

    return run


def run_small_gicp(threads: int) -> Callable[[Sequence], Run]:
    def run(sequence: Sequence) -> Run:
        import small_gicp

        pose, motion, motion_seconds, previous = np.eye(4), np.eye(4), None, None
        poses, latencies = [], []
        for index, scan in enumerate(tqdm(sequence.scans, desc="small_gicp", unit="scan")):
            started = time.perf_counter()
            current = small_gicp.preprocess_points(np.asarray(scan, dtype=np.float64), sequence.gicp_voxel,
                                                   num_threads=threads)
            if previous is not None:
                elapsed = float(sequence.stamps[index] - sequence.stamps[index - 1])
                guess = motion if motion_seconds is None else scale_motion(motion, elapsed / motion_seconds)
                result = small_gicp.align(previous[0], current[0], previous[1], init_T_target_source=guess,
                                          registration_type="GICP", max_correspondence_distance=3.0 * sequence.gicp_voxel,
                                          num_threads=threads)
                motion, motion_seconds = np.asarray(result.T_target_source), elapsed
                pose = pose @ motion
            latencies.append(time.perf_counter() - started)
            poses.append(pose.copy())
            previous = current
        return Run(poses, latencies)

    return run


def errors(run: Run, truth: np.ndarray) -> dict[str, float]:
    """Latency p50 / p95 (ms; the first scan left out), ATE (SE(3)-aligned) and RPE (1 scan) RMSE."""
    first = invert_transform(truth[0])
    relative_truth = np.array([first @ pose for pose in truth])
    estimate = np.array(run.poses)
    rpe_translation, rpe_rotation = relative_pose_error(estimate, relative_truth)
    latencies = np.array(run.latencies[1:]) * 1e3
    return {"p50_ms": float(np.median(latencies)), "p95_ms": float(np.percentile(latencies, 95)),
            "ate_m": absolute_trajectory_error(estimate, relative_truth).rmse,
            "rpe_m": rpe_translation.rmse, "rpe_deg": rpe_rotation.rmse}


def recovery(run: Run, sequence: Sequence) -> dict[str, object]:
    """Scans after the fault until the motion from the last good scan is right (None: never), and
    the error of that motion at the last scan."""
    good = sequence.fault_start - 1

    def error(index: int) -> tuple[float, float]:
        estimate = invert_transform(run.poses[good]) @ run.poses[index]
        truth = invert_transform(sequence.truth[good]) @ sequence.truth[index]
        rotation_deg, translation = motion_magnitude(invert_transform(truth) @ estimate)
        return translation, rotation_deg

    right = [index for index in range(sequence.fault_start, len(run.poses))
             if error(index)[0] < RECOVERED_M and error(index)[1] < RECOVERED_DEG]
    final = error(len(run.poses) - 1)
    return {"recovered_after_scans": None if not right else right[0] - sequence.fault_start + 1,
            "final_error_m": final[0], "final_error_deg": final[1]}


def markdown(results: dict, fault_results: dict, threads: int) -> str:
    lines = [f"# Odometry benchmark (bench/odometry.py, {threads} thread(s) per method)", ""]
    for name, methods in results.items():
        kiss = methods.get("kiss_icp")
        lines += [f"## {name}", "", "| method | p50 ms | p95 ms | p50 / KISS-ICP | ATE RMSE m | RPE m | RPE deg |",
                  "|---|---|---|---|---|---|---|"]
        for method, figures in methods.items():
            ratio = figures["p50_ms"] / kiss["p50_ms"] if kiss else float("nan")
            lines.append(f"| {method} | {figures['p50_ms']:.0f} | {figures['p95_ms']:.0f} | {ratio:.1f}x | "
                         f"{figures['ate_m']:.3f} | {figures['rpe_m']:.3f} | {figures['rpe_deg']:.3f} |")
        lines.append("")
    lines += ["## Fault cases (synthetic drive)", "",
              "Scans after the fault until the motion from the last good scan is right to 0.3 m / 1 deg "
              "(- : never), and its error at the last scan.", "",
              "| fault | method | right again after (scans) | error at the end m / deg |", "|---|---|---|---|"]
    for fault, methods in fault_results.items():
        for method, figures in methods.items():
            after = figures["recovered_after_scans"]
            lines.append(f"| {fault} | {method} | {'-' if after is None else after} | "
                         f"{figures['final_error_m']:.2f} / {figures['final_error_deg']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scans", type=int, default=100, help="scans of the synthetic drive")
    parser.add_argument("--fault-scans", type=int, default=50, help="scans of the drive used by each fault case")
    parser.add_argument("--threads", type=int, default=1, help="threads of every method (torch, small_gicp, KISS-ICP)")
    parser.add_argument("--methods", default="hybrid,hybrid (node: async checks),learned,kiss_icp,small_gicp")
    parser.add_argument("--fault-methods", default="hybrid,kiss_icp,small_gicp")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "benchmarks" / "odometry")
    args = parser.parse_args(argv)
    if not 2 * GAP_SCANS < args.fault_scans <= args.scans:
        parser.error(f"--fault-scans must be above {2 * GAP_SCANS} (the fault starts halfway and the gap lasts "
                     f"{GAP_SCANS} scans) and at most --scans (the fault cases use the drive's first scans)")
    set_torch_threads(args.threads)
    runners = {"hybrid": run_dbenet("hybrid", args.threads), "learned": run_dbenet("learned", args.threads),
               "hybrid (node: async checks)": run_dbenet("hybrid", args.threads, asynchronous=True),
               "kiss_icp": run_kiss_icp(args.threads), "small_gicp": run_small_gicp(args.threads)}
    drive = drive_sequence(args.scans)
    sequences = [drive, hilti_sequence()]
    results = {sequence.name: {method: errors(runners[method](sequence), sequence.truth)
                               for method in args.methods.split(",")} for sequence in sequences}
    fault_results = {sequence.name: {method: recovery(runners[method](sequence), sequence)
                                     for method in args.fault_methods.split(",")}
                     for sequence in faults(drive, args.fault_scans)}
    report = markdown(results, fault_results, args.threads)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".md").write_text(report)
    args.out.with_suffix(".json").write_text(json.dumps({"results": results, "faults": fault_results}, indent=2) + "\n")
    print(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
