"""Sequential odometry on the real handheld Hilti OS0 walk at the bag's own rate (issue 27): offline
``replay``, the live ``register_node`` fed in real time over DDS, and KISS-ICP on the same scans.

    OMP_NUM_THREADS=1 nice .venv/bin/python bench/live_stream.py [--sequence DIR] [--scans N] [--out DIR] \
        [--descriptor dbenet|fpfh] [--preset outdoor] [--runs K] [--skip-live] [--skip-replay]

1. the KITTI folder (default ../shared/data/train/hilti_os0_rate, 90 scans 0.5 s apart), its first
   ``--scans``, is converted with kitti2bag (poses as ground truth) into ``OUT/bag``;
2. ``replay`` (``python -m dbenet_ros.replay``, default parameters but ``--preset`` and
   ``--descriptor``) runs ``--runs`` times into ``OUT/replay_K``; whether the poses of the runs are
   bit-identical is reported (determinism);
3. the live node (the demo's :func:`~dbenet_ros.demo.run_live`: register_node as its own process,
   ``use_sim_time``, one torch thread) is fed by play_bag at the bag's rate in real time (not
   paced by /diagnostics: the latest-wins queue drops the scans that arrive while a slow step
   runs), its /odometry and /diagnostics recorded, summarised into ``OUT/live`` by the demo's
   :func:`~dbenet_ros.demo.summarise`;
4. KISS-ICP (bench/odometry.py's runner: max range 40 m, voxel 0.4 m, deskew off, one thread).

Figures per method: scans in the bag, scans with a pose (count, %), how many of those the tracking
and the learned registration made (each /diagnostics status's ``estimator``; the first scan has
none), frames dropped (node), ATE RMSE (SE(3)-aligned, against the ground truth at the stamps with
a pose), RPE RMSE between consecutive poses (for the node these can be scans apart, after a drop),
latency p50 / p95 (replay: per-scan processing time; node: the diagnostics' ``latency_ms``, arrival
to report, queueing included; KISS-ICP: ``register_frame`` timed). Writes ``OUT/live_stream.md``,
``OUT/live_stream.json`` and ``OUT/trajectories.png`` (truth and each method seen from above, each
aligned to the truth at its first pose).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dbenet_core.datasets.kitti import KittiSequence  # noqa: E402
from dbenet_core.datasets.paths import shared_data_folder  # noqa: E402
from dbenet_ros.demo import run_live, summarise, weights_problem  # noqa: E402
from dbenet_ros.kitti2bag import convert  # noqa: E402
from dbenet_ros.run_figures import latency_figures, trajectory_errors  # noqa: E402
from msg_tools.bags import iter_messages  # noqa: E402
from msg_tools.messages import stamp_ns_of  # noqa: E402
from msg_tools.poses import pose_msg_to_matrix  # noqa: E402
from odometry import cell, run_kiss_icp  # noqa: E402  (bench/odometry.py: its table cell and KISS-ICP runner)
from odometry_cases import kitti_sequence  # noqa: E402

DEFAULT_SEQUENCE = shared_data_folder() / "train" / "hilti_os0_rate"
KISS_THREADS = 1
ESTIMATORS = ("tracking", "learned")


def make_bag(sequence_dir: Path, scans: int | None, out_dir: Path) -> tuple[Path, np.ndarray, np.ndarray]:
    """The first ``scans`` of the KITTI folder -> rosbag2 ``out_dir/bag`` (replaced) with ground
    truth; returns (bag, header stamps ns, ground-truth poses T_first_velo)."""
    sequence = KittiSequence.from_dir(sequence_dir, sequence_dir / "poses.txt")
    if scans is not None:
        sequence = dataclasses.replace(sequence, scan_paths=sequence.scan_paths[:scans], times=sequence.times[:scans],
                                       poses_camera=sequence.poses_camera[:scans])
    bag = out_dir / "bag"
    if bag.exists():
        shutil.rmtree(bag)
    convert(sequence, bag)
    return bag, np.round(sequence.times * 1e9).astype(np.int64), sequence.poses_velo


def estimator_counts(pose_stamps: list[int], diagnostics: list[Any]) -> dict[str, int]:
    """How many of the poses (by stamp) each estimator made, from the /diagnostics statuses'
    ``estimator`` values (``other``: the first scan, a re-initialisation, no status)."""
    made = {stamp_ns_of(msg.header): {kv.key: kv.value for kv in msg.status[0].values}.get("estimator")
            for msg in diagnostics}
    counts = {f"by_{name}": 0 for name in (*ESTIMATORS, "other")}
    for stamp in pose_stamps:
        name = made.get(stamp)
        counts[f"by_{name}" if name in ESTIMATORS else "by_other"] += 1
    return counts


def read_replay_bag(bag: Path) -> tuple[list[int], np.ndarray, list[Any]]:
    """(stamps ns, poses [T, 4, 4], /diagnostics messages) of a replay output bag."""
    stamps, poses, diagnostics = [], [], []
    for topic, _type, _stamp, msg in iter_messages(bag, ["/odometry", "/diagnostics"]):
        if topic == "/odometry":
            stamps.append(stamp_ns_of(msg.header))
            poses.append(pose_msg_to_matrix(msg.pose.pose))
        else:
            diagnostics.append(msg)
    return stamps, np.asarray(poses).reshape(-1, 4, 4), diagnostics


def run_replays(bag: Path, out_dir: Path, runs: int, preset: str, descriptor: str) -> tuple[dict, list[int], np.ndarray]:
    """``replay`` ``runs`` times (default parameters but preset / descriptor); returns the figures of
    the first run with the determinism of all, its pose stamps and poses."""
    results = []
    for run in range(1, runs + 1):
        run_dir = out_dir / f"replay_{run}"
        command = [sys.executable, "-m", "dbenet_ros.replay", str(bag), "--out", str(run_dir), "--overwrite",
                   "--preset", preset, "--descriptor", descriptor]
        print(f"live_stream: replay run {run} of {runs} -> {run_dir}")
        subprocess.run(command, cwd=ROOT, check=True)
        metrics = json.loads((run_dir / "metrics.json").read_text())
        results.append((metrics, *read_replay_bag(run_dir / "bag")))
    metrics, stamps, poses, diagnostics = results[0]
    identical = all(other[1] == stamps and np.array_equal(other[2], poses) for other in results[1:])
    differences = [float(np.abs(other[2] - poses).max()) if other[1] == stamps else float("inf")
                   for other in results[1:]]
    figures = {"with_pose": len(stamps), **estimator_counts(stamps, diagnostics), "frames_dropped": None,
               **error_figures(metrics), "p50_ms": metrics["latency"]["p50_ms"], "p95_ms": metrics["latency"]["p95_ms"],
               "latency": "per-scan processing time (replay's metrics.json)", "runs": runs,
               "runs_identical": identical if runs > 1 else None, "largest_pose_difference": differences,
               "counts": metrics["counts"]}
    return figures, stamps, poses


def error_figures(metrics: dict[str, Any]) -> dict[str, float]:
    """ATE / RPE RMSE of :func:`~dbenet_ros.run_figures.trajectory_errors` figures (NaN when absent)."""
    def rmse(key: str) -> float:
        return float(metrics.get(key, {}).get("rmse", float("nan")))
    return {"ate_m": rmse("ate_m"), "rpe_m": rmse("rpe_translation_m"), "rpe_deg": rmse("rpe_rotation_deg")}


def run_node(bag: Path, stamps_ns: np.ndarray, truth: np.ndarray, out_dir: Path, descriptor: str) -> tuple[dict, list[int], np.ndarray]:
    """The live node fed in real time (rate 1, unpaced); returns its figures, pose stamps and poses."""
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    out_dir.mkdir(parents=True, exist_ok=True)
    print(f"live_stream: live node, real time, ROS_DOMAIN_ID {os.environ['ROS_DOMAIN_ID']} -> {out_dir}")
    recorded = run_live(bag, stamps_ns, descriptor, 1.0, False, out_dir)
    metrics = summarise(recorded, stamps_ns, truth, out_dir, descriptor)
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    stamps = [stamp_ns_of(msg.header) for msg in recorded["odometry"]]
    poses = np.asarray([pose_msg_to_matrix(msg.pose.pose) for msg in recorded["odometry"]]).reshape(-1, 4, 4)
    figures = {"with_pose": len(stamps), **estimator_counts(stamps, recorded["diagnostics"]),
               "frames_dropped": metrics["frames_dropped"], **error_figures(metrics),
               "p50_ms": metrics["latency"]["p50_ms"], "p95_ms": metrics["latency"]["p95_ms"],
               "latency": "arrival to /diagnostics (latency_ms), queueing included",
               **{key: metrics[key] for key in ("frames_received", "frames_processed", "rejected", "node_exit_status")}}
    return figures, stamps, poses


def run_kiss(sequence_dir: Path, scans: int | None, truth: np.ndarray) -> tuple[dict, np.ndarray]:
    """KISS-ICP through bench/odometry.py's runner on the same scans; returns its figures and poses."""
    sequence = kitti_sequence(sequence_dir, "live_stream ({scans} scans)")
    sequence = dataclasses.replace(sequence, scans=sequence.scans[:scans], stamps=sequence.stamps[:scans],
                                   truth=sequence.truth[:scans])
    run = run_kiss_icp(KISS_THREADS)(sequence)
    poses, latency = np.asarray(run.poses), latency_figures(run.latencies)
    errors = trajectory_errors(poses, truth) if len(poses) >= 2 else {}
    figures = {"with_pose": len(poses), "frames_dropped": None, **error_figures(errors), "p50_ms": latency["p50_ms"],
               "p95_ms": latency["p95_ms"], "latency": "register_frame timed"}
    return figures, poses


def in_truth_frame(stamps: list[int], poses: np.ndarray, stamps_ns: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``poses`` moved so that the first coincides with the truth (relative to scan 0) at its stamp."""
    truth = np.linalg.inv(truth[0]) @ truth
    first = truth[int(np.flatnonzero(stamps_ns == stamps[0])[0])]
    return first @ np.linalg.inv(poses[0]) @ poses


def plot(path: Path, truth: np.ndarray, paths: dict[str, np.ndarray], title: str) -> None:
    """PNG of the x-y paths (seen from above) of the truth and of each method."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot

    figure, axes = pyplot.subplots(figsize=(7, 7))
    relative = np.linalg.inv(truth[0]) @ truth
    axes.plot(relative[:, 0, 3], relative[:, 1, 3], "k--", lw=2, label="ground truth")
    for (name, poses), style in zip(paths.items(), ("b.-", "r.-", "g.-")):
        axes.plot(poses[:, 0, 3], poses[:, 1, 3], style, ms=4, label=f"{name} ({len(poses)} poses)")
    axes.set(xlabel="x (m)", ylabel="y (m)")
    axes.set_title(title, fontsize=9)
    axes.set_aspect("equal", adjustable="datalim")
    axes.grid(True)
    axes.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    pyplot.close(figure)


def markdown(methods: dict[str, dict], scans: int, title: str) -> str:
    """The comparison table, with notes on latency and determinism."""
    lines = [f"# {title}", "", "| method | scans in bag | scans with a pose | by tracking / learned / other | "
             "frames dropped | ATE RMSE m | RPE m | RPE deg | latency p50 ms | latency p95 ms |", "|---" * 10 + "|"]
    for name, f in methods.items():
        by = f"{f['by_tracking']} / {f['by_learned']} / {f['by_other']}" if "by_tracking" in f else "-"
        lines.append(f"| {name} | {scans} | {f['with_pose']} ({100 * f['with_pose'] / scans:.0f} %) | {by} | "
                     f"{cell(f['frames_dropped'])} | {cell(f['ate_m'])} | {cell(f['rpe_m'])} | {cell(f['rpe_deg'])} | "
                     f"{cell(f['p50_ms'], 0)} | {cell(f['p95_ms'], 0)} |")
    lines += ["", "ATE: SE(3)-aligned, over the scans with a pose; RPE: between consecutive poses (node: scans apart "
              "after a drop). Latency: " + "; ".join(f"{name}: {f['latency']}" for name, f in methods.items()) + "."]
    if (replay := methods.get("replay")) and replay["runs_identical"] is not None:
        lines.append(f"Replay determinism: {replay['runs']} runs, poses "
                     f"{'bit-identical' if replay['runs_identical'] else 'differ'} (largest difference "
                     f"{', '.join(f'{d:.3g}' for d in replay['largest_pose_difference'])}).")
    if node := methods.get("live node"):
        lines.append(f"Live node: {node['frames_received']} frames received, {node['frames_processed']} processed, "
                     f"{node['rejected']} rejected, exit status {node['node_exit_status']}.")
    return "\n".join(lines) + "\n"


def parse(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sequence", type=Path, default=DEFAULT_SEQUENCE, help="KITTI-layout folder with poses.txt")
    parser.add_argument("--scans", type=int, help="use the first N scans (default all)")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "live_stream", help="output folder")
    parser.add_argument("--descriptor", choices=("dbenet", "fpfh"), default="dbenet",
                        help="descriptor (default dbenet, the shipped outdoor weights)")
    parser.add_argument("--preset", default="outdoor", help="registration preset of replay and node (default outdoor)")
    parser.add_argument("--runs", type=int, default=2, help="replay runs, to check determinism (default 2)")
    parser.add_argument("--skip-live", action="store_true", help="do not run the live node")
    parser.add_argument("--skip-replay", action="store_true", help="do not run replay")
    args = parser.parse_args(argv)
    if args.preset != "outdoor" and not args.skip_live:
        parser.error("the live node runs the demo's preset outdoor: pass --skip-live with another preset")
    if args.runs < 1 or (args.scans is not None and args.scans < 2):
        parser.error("--runs must be at least 1 and --scans at least 2")
    return args


def main(argv: list[str] | None = None) -> int:
    """Run the measurement; returns 0, or 1 when the shipped weights do not load."""
    args = parse(argv)
    if problem := weights_problem(args.descriptor, "outdoor"):
        print(f"live_stream: error: {problem}; try --descriptor fpfh", file=sys.stderr)
        return 1
    args.out.mkdir(parents=True, exist_ok=True)
    bag, stamps_ns, truth = make_bag(args.sequence, args.scans, args.out)
    methods, paths = {}, {}
    if not args.skip_replay:
        methods["replay"], stamps, poses = run_replays(bag, args.out, args.runs, args.preset, args.descriptor)
        paths["replay"] = in_truth_frame(stamps, poses, stamps_ns, truth)
    if not args.skip_live:
        methods["live node"], stamps, poses = run_node(bag, stamps_ns, truth, args.out / "live", args.descriptor)
        if len(stamps):
            paths["live node"] = in_truth_frame(stamps, poses, stamps_ns, truth)
    methods["KISS-ICP"], paths["KISS-ICP"] = run_kiss(args.sequence, args.scans, truth)
    title = (f"Live stream: {args.sequence.name}, {len(stamps_ns)} scans at the bag's rate "
             f"({args.descriptor}, preset {args.preset})")
    report = markdown(methods, len(stamps_ns), title)
    (args.out / "live_stream.md").write_text(report)
    (args.out / "live_stream.json").write_text(json.dumps({"sequence": str(args.sequence), "scans": len(stamps_ns),
                                                           "descriptor": args.descriptor, "preset": args.preset,
                                                           "methods": methods}, indent=2) + "\n")
    plot(args.out / "trajectories.png", truth, paths, title)
    print(report)
    print(f"live_stream: wrote {args.out / 'live_stream.md'}, live_stream.json and trajectories.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
