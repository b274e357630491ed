"""Odometry benchmark (issues 18 and 27): dbenet hybrid, dbenet learned, KISS-ICP and small_gicp on
the synthetic drive, the Hilti OS0 walk (keyframes 1.5 s apart, and every scan 0.5 s apart), the
drive's street at 2, 10 and 20 Hz, three degenerate scenes, and four fault cases on the drive.

    OMP_NUM_THREADS=1 nice .venv/bin/python bench/odometry.py [--scans 100] [--fault-scans 50] \
        [--rate-seconds 5] [--degenerate-scans 30] [--threads 1] [--sequences drive,hilti,...]

Sequences (``--sequences``, short names; default all; one whose data is absent is skipped):
- drive: the synthetic street drive, ``--scans`` at 10 Hz;
- hilti: the Hilti OS0 keyframes (``hilti_os0``), dbenet tuned for 1.5 s between scans;
- hilti_rate: the same walk at the sensor's own rate (``hilti_os0_rate``, 90 scans 0.5 s apart);
- rate2, rate10, rate20: one street and path for ``--rate-seconds`` at 2 / 10 / 20 Hz;
- corridor, tunnel, ground: ``generate_degenerate`` scenes, ``--degenerate-scans`` at 10 Hz;
- kidnap: from scan F on (F = half of ``--fault-scans``) the sensor is 12.6 m and 90 deg away;
- kidnap20, gap, poor (issue 18's faults on the drive's first ``--fault-scans`` scans, from scan F):
  the sensor 20 m and 90 deg away; 20 scans (2 s) missing; scans F .. F+9 keep only the ground.
dbenet runs at the default ``OdometryConfig()`` everywhere but on the Hilti keyframes: defaults must
work at any rate. The fault and degenerate cases run ``--fault-methods``, the others ``--methods``.

dbenet runs through :class:`dbenet_ros.sequential.SequentialStep`, the per-scan step of the node
and ``replay`` (checks in line, as offline; messages built as replay builds them, for its bag):
each scan is encoded as a PointCloud2 beforehand and the timed latency covers its decoding, the
odometry and every output message; "node: async checks" runs the checks on a worker thread, the
scans fed at their stamps' pace. KISS-ICP: ``register_frame`` with its defaults (max range as the
data, deskew off). small_gicp: GICP scan-to-scan from the constant-velocity guess scaled to the
stamps (each scan prepared once).

Figures per method and sequence: the scans with a pose (dbenet: the accepted ones; the peers give
every scan one), how many dbenet's tracking and its learned registration produced, ATE (SE(3)
aligned) over the scans with a pose, RPE over consecutive scans that both have one, latency p50 /
p95 (the first scan left out) and p50 over KISS-ICP's. Degenerate and kidnap cases add the largest
position error after aligning the first pose only and, for dbenet, the worst 2-sigma shortfall:
max over scans of |error| - 2 sqrt(largest eigenvalue of the xyz block of the published
nav_msgs/Odometry pose covariance) (negative: covered everywhere; issue 27's target: at most 0.2 m).
Fault cases add the first scan after the fault at which the motion from the last good scan (F - 1)
is right to 0.3 m / 1 deg (issue 18's target), and the error at the end.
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

from dbenet_core.config import DescriptorConfig, OdometryConfig  # noqa: E402
from dbenet_core.descriptors import set_torch_threads  # noqa: E402
from dbenet_core.evaluation.metrics import absolute_trajectory_error  # noqa: E402
from dbenet_core.geometry import invert_transform, motion_magnitude, scale_motion, skew  # noqa: E402
from dbenet_core.odometry import Odometry  # noqa: E402
from dbenet_ros.outputs import ODOMETRY, OutputBuilder, OutputOptions  # noqa: E402
from dbenet_ros.sequential import ScanReport, SequentialStep  # noqa: E402
from msg_tools.pointcloud2 import decode_pointcloud2, encode_pointcloud2  # noqa: E402
from odometry_cases import CASES, GAP_SCANS, POOR_SCANS, Sequence, build, rate_agreement, recovery  # noqa: E402
from dbenet_core.presets import preset

SHORTFALL_TARGET_M = 0.2


@dataclass
class Run:
    """One method over one sequence: the pose after each scan (T_first_sensor) and its latency (s);
    dbenet's too: whether the scan got a pose, the estimator that made it and the published
    odometry's pose covariance (6x6, None where none was published); None for the peers."""

    poses: list[np.ndarray] = field(default_factory=list)
    latencies: list[float] = field(default_factory=list)
    accepted: list[bool] | None = None
    estimators: list[str | None] | None = None
    covariances: list[np.ndarray | None] | None = None

    def with_pose(self) -> np.ndarray:
        """Bool [N]: the scans with a pose."""
        return np.ones(len(self.poses), dtype=bool) if self.accepted is None else np.array(self.accepted)

    def timed(self, function: Callable, *args):
        """``function(*args)``, its latency kept."""
        started = time.perf_counter()
        value = function(*args)
        self.latencies.append(time.perf_counter() - started)
        return value

    def record(self, report: ScanReport) -> None:
        """dbenet's pose and figures of one scan."""
        self.poses.append(report.step.pose.copy())
        self.accepted.append(bool(report.step.accepted))
        self.estimators.append(report.step.estimator)
        self.covariances.append(published_covariance(report))


def published_covariance(report: ScanReport) -> np.ndarray | None:
    """The pose covariance (6x6, x y z roll pitch yaw) of the nav_msgs/Odometry that ``report`` published."""
    message = report.messages.get(ODOMETRY)
    return None if message is None else np.asarray(message.pose.covariance, dtype=np.float64).reshape(6, 6)


def run_dbenet(tracking: str, threads: int, asynchronous: bool = False) -> Callable[[Sequence], Run]:
    """dbenet through the per-scan step; ``asynchronous``: the keyframe checks on a worker thread,
    as the node runs them (tracking latency), the scans fed at their stamps' pace, else in line as
    replay runs them."""

    def run(sequence: Sequence) -> Run:
        config = preset("outdoor").replace(descriptor=DescriptorConfig(model="outdoor", threads=threads))
        odometry = OdometryConfig(**{**sequence.odometry.__dict__, "tracking": tracking, "threads": threads})
        typestore = get_typestore(Stores.ROS2_JAZZY)  # as replay writes its bag
        step = SequentialStep(Odometry(config, odometry, asynchronous=asynchronous),
                              OutputBuilder(OutputOptions(markers=True), typestore))
        messages = [encode_pointcloud2(scan, stamp_ns=int(round(stamp * 1e9)), frame_id="velo_link", flavour=typestore)
                    for scan, stamp in zip(sequence.scans, sequence.stamps)]
        result, previous = Run(accepted=[], estimators=[], covariances=[]), sequence.stamps[0]
        for msg, stamp in tqdm(list(zip(messages, sequence.stamps)), desc=f"dbenet {tracking}", unit="scan"):
            if asynchronous:
                time.sleep(max(0.0, float(stamp - previous)))  # the sensor's pace: time for the worker between scans
            previous = stamp
            result.record(result.timed(process, step, msg, stamp))
        step.close()
        return result

    return run


def process(step: SequentialStep, msg, stamp: float) -> ScanReport:
    """One PointCloud2 through the step, as the node and replay take it."""
    cloud = decode_pointcloud2(msg)
    return step.process(cloud.xyz, int(round(stamp * 1e9)), "velo_link", cloud.time)


def run_kiss_icp(threads: int) -> Callable[[Sequence], Run]:
    def run(sequence: Sequence) -> Run:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP

        config = KISSConfig()
        config.data.max_range, config.data.deskew = sequence.max_range, False
        config.mapping.voxel_size = sequence.max_range / 100.0
        config.registration.max_num_threads = threads
        odometry, result = KissICP(config), Run()
        for scan in tqdm(sequence.scans, desc="kiss_icp", unit="scan"):
            result.timed(odometry.register_frame, np.asarray(scan, dtype=np.float64), np.empty(0))
            result.poses.append(odometry.last_pose.copy())
        return result

    return run


class GicpScanToScan:
    """small_gicp GICP scan-to-scan from the constant-velocity guess scaled to the stamps (each scan
    prepared once)."""

    def __init__(self, voxel: float, threads: int) -> None:
        self.voxel, self.threads = voxel, threads
        self.pose, self.motion, self.motion_seconds, self.previous = np.eye(4), np.eye(4), None, None

    def register(self, scan: np.ndarray, elapsed: float) -> np.ndarray:
        """The pose after ``scan``, ``elapsed`` s after the previous one."""
        import small_gicp

        points = np.asarray(scan, dtype=np.float64)
        current = small_gicp.preprocess_points(points, self.voxel, num_threads=self.threads)
        if self.previous is not None:
            guess = (self.motion if self.motion_seconds is None
                     else scale_motion(self.motion, elapsed / self.motion_seconds))
            result = small_gicp.align(self.previous[0], current[0], self.previous[1], init_T_target_source=guess,
                                      registration_type="GICP", max_correspondence_distance=3.0 * self.voxel,
                                      num_threads=self.threads)
            self.motion, self.motion_seconds = np.asarray(result.T_target_source), elapsed
            self.pose = self.pose @ self.motion
        self.previous = current
        return self.pose.copy()


def run_small_gicp(threads: int) -> Callable[[Sequence], Run]:
    def run(sequence: Sequence) -> Run:
        gicp, result = GicpScanToScan(sequence.gicp_voxel, threads), Run()
        elapsed = np.diff(sequence.stamps, prepend=sequence.stamps[0])
        for scan, seconds in zip(tqdm(sequence.scans, desc="small_gicp", unit="scan"), elapsed):
            result.poses.append(result.timed(gicp.register, scan, float(seconds)))
        return result

    return run


def relative(poses: np.ndarray) -> np.ndarray:
    """Poses [N, 4, 4] relative to the first (the first pose aligned)."""
    first = invert_transform(poses[0])
    return np.array([first @ pose for pose in poses])


def rmse(values: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(values)))) if len(values) else float("nan")


def step_errors(estimate: np.ndarray, truth: np.ndarray, with_pose: np.ndarray) -> dict[str, float]:
    """RPE RMSE (m, deg) over the consecutive scans that both have a pose."""
    translations, rotations = [], []
    for i in np.flatnonzero(with_pose[:-1] & with_pose[1:]):
        motion_truth = invert_transform(truth[i]) @ truth[i + 1]
        motion = invert_transform(estimate[i]) @ estimate[i + 1]
        rotation_deg, translation = motion_magnitude(invert_transform(motion_truth) @ motion)
        translations.append(translation)
        rotations.append(rotation_deg)
    return {"rpe_m": rmse(translations), "rpe_deg": rmse(rotations)}


def counts(run: Run) -> dict[str, object]:
    """Scans with a pose (count, share) and, for dbenet, those made by tracking and by the learned registration."""
    with_pose = run.with_pose()
    figures: dict[str, object] = {"scans": len(with_pose), "with_pose": int(with_pose.sum()),
                                  "with_pose_share": float(with_pose.mean())}
    if run.estimators is not None:
        for estimator in ("tracking", "learned"):
            figures[f"by_{estimator}"] = sum(made == estimator for made in run.estimators)
    return figures


def errors(run: Run, sequence: Sequence) -> dict[str, object]:
    """Counts, ATE (SE(3)-aligned) and RPE (1 scan) RMSE over the scans with a pose, latency p50 /
    p95 (ms; the first scan left out), and the drift figures where the sequence asks for them."""
    truth, estimate, with_pose = relative(sequence.truth), np.array(run.poses), run.with_pose()
    latencies = np.array(run.latencies[1:] or run.latencies) * 1e3
    enough = with_pose.sum() >= 2
    ate = absolute_trajectory_error(estimate[with_pose], truth[with_pose]).rmse if enough else float("nan")
    figures = {**counts(run), "ate_m": ate, **step_errors(estimate, truth, with_pose),
               "p50_ms": float(np.median(latencies)), "p95_ms": float(np.percentile(latencies, 95))}
    return {**figures, **drift(run, truth)} if sequence.drift else figures


def drift(run: Run, truth: np.ndarray) -> dict[str, float]:
    """Largest position error with the first pose aligned (what a robot sees; the scans after the
    first) and, with covariances, the worst 2-sigma shortfall: max |error| - 2 sqrt(largest eigenvalue of the covariance's xyz
    block); also (JSON only) the same with the position's covariance [I, -[t]x] C [I, -[t]x]^T,
    which adds the rotation's uncertainty acting over the lever arm from the odom origin (the
    covariance perturbs the pose on the left, in the odom frame)."""
    estimate, with_pose = relative(np.array(run.poses)), run.with_pose()
    with_pose[0] = False  # aligned: no error by construction
    error = np.linalg.norm(estimate[:, :3, 3] - truth[:, :3, 3], axis=1)
    figures = {"max_error_m": float(error[with_pose].max(initial=0.0))}
    if run.covariances is None:
        return figures
    covered = [(i, c) for i, c in enumerate(run.covariances) if c is not None and with_pose[i]]
    for key, block in (("worst_shortfall_m", lambda i, c: c[:3, :3]),
                       ("worst_shortfall_position_m", lambda i, c: position_covariance(c, estimate[i][:3, 3]))):
        figures[key] = max((float(error[i] - 2.0 * np.sqrt(max(0.0, np.linalg.eigvalsh(block(i, c))[-1])))
                            for i, c in covered), default=float("nan"))
    return figures


def position_covariance(covariance: np.ndarray, position: np.ndarray) -> np.ndarray:
    """3x3 covariance of the position of a pose whose left 6x6 covariance is ``covariance``."""
    jacobian = np.hstack([np.eye(3), -skew(position)])
    return jacobian @ covariance @ jacobian.T


def with_ratios(methods: dict[str, dict]) -> dict[str, dict]:
    """Each method's p50 over KISS-ICP's in the same run (NaN without KISS-ICP)."""
    kiss = methods.get("kiss_icp")
    for figures in methods.values():
        figures["p50_over_kiss_icp"] = figures["p50_ms"] / kiss["p50_ms"] if kiss else float("nan")
    return methods


def cell(value: object, digits: int = 3) -> str:
    """A table cell: ``-`` for a missing figure."""
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "-"
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def table(name: str, methods: dict[str, dict], drift_columns: bool) -> list[str]:
    header = ("| method | scans with a pose | by tracking / learned | ATE m | RPE m | RPE deg | p50 ms | p95 ms "
              "| p50 / KISS-ICP |")
    extra = " max error m | worst 2-sigma shortfall m |" if drift_columns else ""
    lines = [f"## {name}", "", header + extra, "|---" * (9 + 2 * drift_columns) + "|"]
    for method, f in methods.items():
        by = f"{f['by_tracking']} / {f['by_learned']}" if "by_tracking" in f else "-"
        row = (f"| {method} | {f['with_pose']} of {f['scans']} ({100 * f['with_pose_share']:.0f} %) | {by} | "
               f"{cell(f['ate_m'])} | {cell(f['rpe_m'])} | {cell(f['rpe_deg'])} | {cell(f['p50_ms'], 0)} | "
               f"{cell(f['p95_ms'], 0)} | {cell(f['p50_over_kiss_icp'], 1)}x |")
        if drift_columns:
            row += f" {cell(f['max_error_m'], 2)} | {cell(f.get('worst_shortfall_m'), 2)} |"
        lines.append(row)
    return lines + [""]


def markdown(results: dict, drifts: set[str], fault_results: dict, agreement: dict | None, threads: int) -> str:
    lines = [f"# Odometry benchmark (bench/odometry.py, {threads} thread(s) per method)", ""]
    if agreement:
        lines += [f"Rate cases: the true end positions at the rates run lie within {agreement['spread_m']:.3f} m "
                  f"of one another ({agreement['end_positions_m']}).", ""]
    for name, methods in results.items():
        lines += table(name, methods, name in drifts)
    if drifts:
        lines += ["Worst 2-sigma shortfall: max over scans of |true position error| - 2 sqrt(largest eigenvalue of "
                  "the published odometry's xyz covariance), first pose aligned; target: at most "
                  f"{SHORTFALL_TARGET_M} m.", ""]
    if not fault_results:
        return "\n".join(lines)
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


def check_fault_scans(parser: argparse.ArgumentParser, args: argparse.Namespace, names: list[str]) -> None:
    """The fault cases take the drive's first --fault-scans scans, the fault from half of them."""
    needs = {"gap": 2 * GAP_SCANS, "poor": 2 * POOR_SCANS, "kidnap": 2, "kidnap20": 2}
    chosen = [name for name in names if name in needs]
    if chosen and args.fault_scans > args.scans:
        parser.error("--fault-scans must be at most --scans (the fault cases use the drive's first scans)")
    for name in chosen:
        if not args.fault_scans > needs[name]:
            parser.error(f"--fault-scans must be above {needs[name]} for {name} (the fault starts halfway)")


def parse(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scans", type=int, default=100, help="scans of the synthetic drive")
    parser.add_argument("--fault-scans", type=int, default=50, help="scans of the drive used by each fault case")
    parser.add_argument("--rate-seconds", type=float, default=5.0, help="duration of the rate cases (s)")
    parser.add_argument("--degenerate-scans", type=int, default=30, help="scans of each degenerate case (10 Hz)")
    parser.add_argument("--threads", type=int, default=1, help="threads of every method (torch, small_gicp, KISS-ICP)")
    parser.add_argument("--sequences", default=",".join(CASES), help=f"comma list of {', '.join(CASES)}")
    parser.add_argument("--methods", default="hybrid,hybrid (node: async checks),learned,kiss_icp,small_gicp")
    parser.add_argument("--fault-methods", default="hybrid,kiss_icp,small_gicp",
                        help="methods of the fault, kidnap and degenerate cases")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "benchmarks" / "odometry")
    args = parser.parse_args(argv)
    args.sequences = args.sequences.split(",")
    unknown = [name for name in args.sequences if name not in CASES]
    if unknown:
        parser.error(f"unknown sequence(s) {unknown}; expected some of {list(CASES)}")
    check_fault_scans(parser, args, args.sequences)
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    set_torch_threads(args.threads)
    runners = {"hybrid": run_dbenet("hybrid", args.threads), "learned": run_dbenet("learned", args.threads),
               "hybrid (node: async checks)": run_dbenet("hybrid", args.threads, asynchronous=True),
               "kiss_icp": run_kiss_icp(args.threads), "small_gicp": run_small_gicp(args.threads)}
    sequences = build(args.sequences, args)
    agreement = rate_agreement(sequences)
    if agreement:
        print(f"rate cases: true end positions within {agreement['spread_m']:.3f} m: {agreement['end_positions_m']}")
    results, fault_results = {}, {}
    for sequence in sequences.values():
        methods = (args.fault_methods if sequence.fault or sequence.drift else args.methods).split(",")
        runs = {method: runners[method](sequence) for method in methods}
        results[sequence.name] = with_ratios({method: errors(run, sequence) for method, run in runs.items()})
        if sequence.fault_start is not None:
            fault_results[sequence.name] = {method: recovery(run, sequence) for method, run in runs.items()}
    drifts = {sequence.name for sequence in sequences.values() if sequence.drift}
    report = markdown(results, drifts, fault_results, agreement, args.threads)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".md").write_text(report)
    args.out.with_suffix(".json").write_text(json.dumps({"results": results, "faults": fault_results,
                                                         "rate_agreement": agreement}, indent=2) + "\n")
    print(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
