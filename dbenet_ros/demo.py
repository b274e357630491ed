"""The end-to-end demo (``make demo``): a synthetic LiDAR drive through the live register_node.

1. generate a synthetic street drive (:func:`dbenet_core.synthetic.generate_drive`), write it in
   the KITTI layout and convert it to a rosbag2 with kitti2bag;
2. start ``register_node`` as its own process (real DDS, preset outdoor, ``use_sim_time``) with
   the DBENet descriptor and the shipped ``outdoor`` weights (``--descriptor fpfh`` runs FPFH
   instead); when the shipped weights do not load the demo stops at once with exit status 1 and
   says why, rather than falling back to another descriptor;
3. play the bag into it with play_bag (with /clock), paced by the node's /diagnostics (one per
   processed scan) so that no scan is dropped, or in real time with ``--realtime`` (the
   latest-wins queue then drops what the node cannot keep up with); record odometry and diagnostics;
4. print ATE / RPE against the drive's ground truth, latency and dropped frames, and write
   trajectory.png, trajectory_tum.txt and metrics.json into the output folder;
5. register the shared real 3DMatch pair (``DBENET_SHARED_DATA``, default ../shared/data) with the
   ``dbenet register`` CLI when that folder exists, and print its rotation / translation errors.

    python -m dbenet_ros.demo [--out DIR] [--scans N] [--realtime] [--rate R] [--seed S] [--descriptor dbenet|fpfh]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dbenet_core.datasets.paths import shared_data_folder

REPO = Path(__file__).resolve().parents[1]
THREEDMATCH_PAIR = shared_data_folder() / "3dmatch" / "geotransformer_demo"
NODE_START_TIMEOUT_S = 120.0
DRAIN_TIMEOUT_S = 120.0


def weights_problem(descriptor: str, model: str) -> str | None:
    """Why the ``dbenet`` descriptor cannot run with the shipped ``model`` weights, or None when
    they load (or the descriptor is not ``dbenet``)."""
    from dbenet_core.checkpoints import CheckpointError, load_model

    if descriptor != "dbenet":
        return None
    try:
        load_model(model)
    except (CheckpointError, OSError, ImportError) as err:
        return f"the shipped '{model}' DBENet weights are unusable: {err}"
    return None


def make_drive_bag(out_dir: Path, num_scans: int, seed: int) -> tuple[Path, np.ndarray, np.ndarray]:
    """Synthetic drive -> KITTI folder -> rosbag2; returns (bag, header stamps ns, ground-truth poses)."""
    from dbenet_core.synthetic import generate_drive

    return write_drive_bag(generate_drive(num_scans=num_scans, seed=seed, progress=True), out_dir)


def write_drive_bag(drive: Any, out_dir: Path) -> tuple[Path, np.ndarray, np.ndarray]:
    """A :class:`~dbenet_core.synthetic.Drive` -> ``out_dir/kitti`` (KITTI layout) -> rosbag2
    ``out_dir/drive_bag`` (both replaced: a second demo run starts afresh); returns (bag, header
    stamps ns, ground-truth poses T_first_velo)."""
    from dbenet_core.synthetic import write_kitti_sequence
    from dbenet_ros.kitti2bag import convert

    kitti, bag = out_dir / "kitti", out_dir / "drive_bag"
    for earlier in (kitti, bag):
        if earlier.exists():
            shutil.rmtree(earlier)
    sequence = write_kitti_sequence(drive, kitti)
    convert(sequence, bag)
    stamps = np.round(sequence.times * 1e9).astype(np.int64)
    return bag, stamps, sequence.poses_velo


def start_register_node(descriptor: str, environment: dict[str, str], log_path: Path) -> subprocess.Popen:
    """register_node in its own process, reading /kitti/velo/pointcloud, output to ``log_path``; one
    torch thread, as in config/register_node.yaml (the player and the recorder share the cores)."""
    from dbenet_ros.kitti2bag import POINTCLOUD_TOPIC

    command = [sys.executable, "-m", "dbenet_ros.register_node", "--ros-args", "-p", "preset:=outdoor",
               "-p", f"descriptor:={descriptor}", "-p", "threads:=1", "-p", "use_sim_time:=true",
               "-r", f"points:={POINTCLOUD_TOPIC}"]
    log = log_path.open("w")
    return subprocess.Popen(command, cwd=REPO, env=environment, stdout=log, stderr=subprocess.STDOUT, text=True)


def stop(process: subprocess.Popen) -> int:
    """SIGINT, then wait (SIGKILL after 30 s); returns the exit status."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    return process.returncode


def run_live(bag: Path, stamps_ns: np.ndarray, descriptor: str, rate: float, paced: bool, out_dir: Path) -> dict[str, Any]:
    """Play ``bag`` into a register_node process; returns the recorded odometry and diagnostics."""
    import rclpy

    from dbenet_ros.play_bag import PlayOptions, play
    from dbenet_ros.recorder import BackgroundSpinner, TopicRecorder, wait_until
    from msg_tools.messages import stamp_ns_of

    environment = dict(os.environ)
    node = start_register_node(descriptor, environment, out_dir / "register_node.log")
    rclpy.init()
    probe = rclpy.create_node("dbenet_demo_recorder")
    player = rclpy.create_node("dbenet_demo_player")
    recorder = TopicRecorder(probe, {"/odometry": "nav_msgs/msg/Odometry",
                                     "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray"})
    last_stamp = int(stamps_ns[-1])

    def last_scan_done() -> bool:
        return any(stamp_ns_of(msg.header) == last_stamp for msg in recorder.messages("/diagnostics"))

    try:
        with BackgroundSpinner([probe]):
            print(f"demo: waiting for register_node (log: {out_dir / 'register_node.log'}) ...")
            if not wait_until(lambda: all(s.get_publisher_count() > 0 for s in recorder.subscriptions),
                              NODE_START_TIMEOUT_S):
                print("demo: register_node did not come up; see its log", file=sys.stderr)
            play(bag, player, PlayOptions(rate=rate, clock=True, wait_for_subscribers_s=NODE_START_TIMEOUT_S,
                                          paced_by="/diagnostics" if paced else None))
            if not wait_until(last_scan_done, DRAIN_TIMEOUT_S):
                print("demo: the node did not report the last scan in time", file=sys.stderr)
    finally:
        status = stop(node)
        player.destroy_node()
        probe.destroy_node()
        rclpy.try_shutdown()
    return {"odometry": recorder.messages("/odometry"), "diagnostics": recorder.messages("/diagnostics"),
            "node_exit_status": status}


def summarise(recorded: dict[str, Any], stamps_ns: np.ndarray, truth: np.ndarray, out_dir: Path,
              descriptor: str) -> dict[str, Any]:
    """Metrics of the recorded odometry against the ground truth; writes the trajectory files and plot."""
    from dbenet_core.trajectory import Trajectory, write_tum
    from dbenet_ros.run_figures import latency_figures, plot_trajectory, trajectory_errors
    from msg_tools.messages import stamp_ns_of
    from msg_tools.poses import pose_msg_to_matrix

    odometry = recorded["odometry"]
    index_of = {int(stamp): index for index, stamp in enumerate(stamps_ns)}
    indices = [index_of[stamp_ns_of(msg.header)] for msg in odometry]
    trajectory = Trajectory([stamp_ns_of(msg.header) for msg in odometry],
                            [pose_msg_to_matrix(msg.pose.pose) for msg in odometry])
    statuses = [msg.status[0] for msg in recorded["diagnostics"]]
    values = [{kv.key: kv.value for kv in status.values} for status in statuses]
    last = values[-1] if values else {}
    metrics: dict[str, Any] = {
        "descriptor": descriptor,
        "scans": len(stamps_ns),
        "odometry_poses": len(odometry),
        "frames_received": int(last.get("frames_received", 0)),
        "frames_processed": int(last.get("frames_processed", 0)),
        "frames_dropped": int(last.get("frames_dropped", 0)),
        "rejected": sum(1 for status in statuses if status.message.startswith("rejected")),
        "latency": latency_figures([float(v["latency_ms"]) / 1000.0 for v in values if "latency_ms" in v]),
        "node_exit_status": recorded["node_exit_status"],
    }
    if len(trajectory) >= 2:
        metrics.update(trajectory_errors(trajectory.poses, truth[indices]))
    write_tum(out_dir / "trajectory_tum.txt", trajectory)
    ate = metrics.get("ate_m", {}).get("rmse", float("nan"))
    plot_trajectory(out_dir / "trajectory.png", trajectory.poses, truth[indices] if indices else None,
                    f"register_node ({descriptor}): {len(trajectory)} poses, ATE RMSE {ate:.3f} m")
    return metrics


def register_threedmatch_pair(pair_dir: Path, descriptor: str) -> dict[str, Any] | None:
    """``dbenet register`` on the shared 3DMatch pair (None when it is absent); its JSON result plus
    RE (deg) / TE (m) vs gt.npy. Raises :class:`~dbenet_core.errors.DbenetError` when the command produced no result."""
    from dbenet_core.errors import DbenetError
    from dbenet_core.geometry import transform_errors

    if not (pair_dir / "src.npy").is_file():
        return None
    print(f"demo: 3DMatch pair with descriptor {descriptor}" + (" (shipped 'indoor' weights)" if descriptor == "dbenet" else ""))
    executable = shutil.which("dbenet")
    command = [executable] if executable else [sys.executable, "-m", "dbenet_core.cli"]
    completed = subprocess.run(
        [*command, "register", str(pair_dir / "src.npy"), str(pair_dir / "ref.npy"), "--preset", "indoor",
         "--descriptor", descriptor, "--json"], cwd=REPO, capture_output=True, text=True, timeout=300,
    )
    if not completed.stdout.strip():
        raise DbenetError(f"dbenet register failed on the 3DMatch pair (exit {completed.returncode}): {completed.stderr.strip()}")
    result = json.loads(completed.stdout)
    rotation_error, translation_error = transform_errors(np.array(result["transformation"]), np.load(pair_dir / "gt.npy"))
    return {"descriptor": descriptor, "accepted": result["accepted"], "rotation_error_deg": rotation_error,
            "translation_error_m": translation_error, "inliers": result["num_inliers"],
            "seconds": result["timings"]["total"]}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dbenet_ros.demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=REPO / "out" / "demo", help="output folder (default out/demo)")
    parser.add_argument("--scans", type=int, default=60, help="scans of the synthetic drive (10 Hz)")
    parser.add_argument("--realtime", action="store_true", help="play at --rate without waiting for the node")
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor of the bag")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic drive")
    parser.add_argument("--descriptor", choices=("dbenet", "fpfh"), default="dbenet",
                        help="descriptor of the node and of the 3DMatch pair (default dbenet, the shipped weights)")
    return parser


def main(args: Sequence[str] | None = None) -> int:
    """Run the demo; returns 0 when the node produced an odometry, 1 otherwise or when a step
    could not run (unusable shipped weights, a failed registration of the 3DMatch pair)."""
    from dbenet_core.errors import DbenetError

    options = _parser().parse_args(args)
    started = time.monotonic()
    descriptor = options.descriptor
    problems = [problem for problem in (weights_problem(descriptor, "outdoor"), weights_problem(descriptor, "indoor"))
                if problem]
    if problems:
        print(f"demo: error: {'; '.join(problems)}. Restore or retrain the weights (docs/MODELS.md), "
              "or run the demo with --descriptor fpfh.", file=sys.stderr)
        return 1
    out_dir = options.out
    out_dir.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    print(f"demo: descriptor {descriptor}" + (" (shipped 'outdoor' weights)" if descriptor == "dbenet" else "")
          + f"; ROS_DOMAIN_ID {os.environ['ROS_DOMAIN_ID']}")
    bag, stamps_ns, truth = make_drive_bag(out_dir, options.scans, options.seed)
    recorded = run_live(bag, stamps_ns, descriptor, options.rate, not options.realtime, out_dir)
    metrics = summarise(recorded, stamps_ns, truth, out_dir, descriptor)
    print(f"demo: {metrics['odometry_poses']} odometry poses from {metrics['scans']} scans "
          f"({metrics['frames_dropped']} dropped by the latest-wins queue, {metrics['rejected']} rejected)")
    if "ate_m" in metrics:
        print(f"demo: ATE RMSE {metrics['ate_m']['rmse']:.3f} m, RPE {metrics['rpe_translation_m']['rmse']:.3f} m / "
              f"{metrics['rpe_rotation_deg']['rmse']:.3f} deg per processed step")
    latency = metrics["latency"]
    print(f"demo: latency p50 {latency['p50_ms']:.0f} ms, p95 {latency['p95_ms']:.0f} ms, max {latency['max_ms']:.0f} ms")
    print(f"demo: wrote {out_dir / 'trajectory.png'} and trajectory_tum.txt; metrics.json follows")
    try:
        pair = register_threedmatch_pair(THREEDMATCH_PAIR, descriptor)
    except DbenetError as error:
        print(f"demo: error: {error}", file=sys.stderr)
        return 1
    if pair is not None:
        print(f"demo: 3DMatch pair ({pair['descriptor']}): {'accepted' if pair['accepted'] else 'rejected'}, "
              f"RE {pair['rotation_error_deg']:.2f} deg, TE {pair['translation_error_m']:.3f} m, "
              f"{pair['inliers']} inliers, {pair['seconds']:.1f} s")
    else:
        print(f"demo: no shared 3DMatch pair at {THREEDMATCH_PAIR}; skipped")
    metrics["threedmatch_pair"] = pair
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    print(f"demo: done in {time.monotonic() - started:.0f} s")
    return 0 if metrics["odometry_poses"] >= 2 else 1


if __name__ == "__main__":
    sys.exit(main())
