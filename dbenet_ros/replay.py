"""``replay``: run the node's odometry offline over a bag, without DDS, and write every output to a folder.

    replay BAG --out DIR [--overwrite] [--topic T] [--params-file YAML] [--preset P] [--model M]
           [--descriptor D] [-p NAME:=VALUE ...] [--gt POSES [--calib CALIB]]
           [--gt-topic TOPIC | --gt-frame FRAME] [--start I] [--end I] [--every K]
           [--mode odometry | --mode localize --map MAP]

``--mode localize`` localises the clouds in a prior map instead (:mod:`dbenet_ros.localize_replay`:
trajectory_tum.txt of the accepted map-frame poses and metrics.json); the rest of this text is
the odometry mode.

Registration settings are the node's parameters (docs/ROS.md): from ``--params-file`` (the node's
YAML), then ``--preset`` / ``--model`` / ``--descriptor``, then ``-p NAME:=VALUE`` (as ``ros2 run ... -p``).

Reads a rosbag2 (sqlite3 / mcap) or ROS 1 bag through :mod:`msg_tools.bags`, registers every cloud
of the topic (auto-selected when the bag has one) with :class:`dbenet_core.odometry.Odometry`
(the same code path as the live node, same output messages via :mod:`dbenet_ros.outputs`) and writes
into DIR:

- ``bag/``: rosbag2 (mcap) with /odometry, /pose, /correspondences, /diagnostics, /tf;
- ``trajectory_tum.txt`` and ``trajectory_kitti.txt`` (T_odom_sensor of every published odometry);
- ``trajectory.png`` (x-y path, with ground truth when known);
- ``metrics.json``: frame counts, per-frame latency p50 / p95 / max, what a damaged bag lost
  (``bag_damage``), why the run stopped early (``stopped``), and with ground truth ATE / RPE.

``--out`` and the ground truth are checked before any work. Ground truth comes from ``--gt`` (a
KITTI poses file, one pose per cloud of the topic in bag order, camera-0 poses converted with
``--calib``'s Tr when given) or else from the bag (:mod:`dbenet_ros.ground_truth`: a pose or
odometry topic, ``--gt-topic``, default /kitti/ground_truth/pose as kitti2bag writes it, or a
``/tf`` child frame, ``--gt-frame``), matched by stamp. The outputs for the clouds processed are
written however the run ends (SIGINT / SIGTERM, a bag unreadable further, a bug).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from tqdm import tqdm

from dbenet_core.config import OdometryConfig, RegistrationConfig
from dbenet_core.descriptors import set_torch_threads
from dbenet_core.errors import InputError, report_input_error
from dbenet_core.trajectory import Trajectory, write_kitti, write_tum
from dbenet_ros.ground_truth import ground_truth_from_file
from dbenet_ros.outputs import DIAGNOSTICS, OutputOptions
from dbenet_ros.params import DEFAULT_PRESET, NodeParameters, node_parameters
from dbenet_ros.run_figures import latency_figures, plot_trajectory, trajectory_errors
from dbenet_ros.replay_inputs import ReplayError, json_safe, open_inputs
from dbenet_ros.sequential import SequentialStep
from msg_tools.bags import BagError, BagWriter, MalformedCloud

SIGNAL_EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}
NODE_SECTION = "dbenet_register"


@dataclass
class ReplayCounts:
    """What happened to the clouds: accepted registrations, rejections (a registration that failed a
    gate), re-initialisations, refused clouds (malformed or unusable, with the reasons)."""

    frames: int = 0
    accepted: int = 0
    rejected: int = 0
    reinitialisations: int = 0
    refused: int = 0
    refused_reasons: list[str] = field(default_factory=list)


@dataclass
class ReplayResult:
    """The estimated trajectory, the counts, per-frame latencies (s) and the metrics written."""

    trajectory: Trajectory
    counts: ReplayCounts
    latencies_s: list[float]
    metrics: dict[str, Any]


def load_params_file(path: Path | str) -> dict[str, Any]:
    """The ``dbenet_register: ros__parameters`` mapping of a node parameters file."""
    try:
        document = yaml.safe_load(Path(path).read_text())
        return dict(document[NODE_SECTION]["ros__parameters"])
    except (OSError, yaml.YAMLError, KeyError, TypeError) as err:
        raise ReplayError(f"{path}: not a dbenet_register parameters file ({type(err).__name__}: {err})") from err


def parse_parameter(text: str) -> tuple[str, Any]:
    """``"NAME:=VALUE"`` -> (NAME, VALUE parsed as YAML, as ``ros2 run ... -p`` does)."""
    name, separator, value = text.partition(":=")
    if not separator or not name:
        raise ReplayError(f"parameter {text!r} is not of the form NAME:=VALUE")
    try:
        return name, yaml.safe_load(value)
    except yaml.YAMLError as err:
        raise ReplayError(f"parameter {name}: cannot parse value {value!r}: {err}") from err


def replay(
    bag: Path | str,
    out_dir: Path | str,
    config: RegistrationConfig,
    *,
    topic: str | None = None,
    odometry: OdometryConfig | None = None,
    output_options: OutputOptions = OutputOptions(),
    ground_truth_poses: np.ndarray | None = None,
    ground_truth_topic: str | None = None,
    ground_truth_frame: str | None = None,
    start: int | None = None,
    end: int | None = None,
    every: int = 1,
    overwrite: bool = False,
    stop: threading.Event | None = None,
) -> ReplayResult:
    """Register every selected cloud of ``bag`` sequentially and write the outputs into ``out_dir``.

    Everything that can be checked is checked before the work (and before earlier outputs are
    replaced): ``out_dir`` (:func:`check_out_dir`),
    the selection, and the ground truth: ``ground_truth_poses`` ([T, 4, 4], one per cloud of the
    topic in bag order, before selection) must cover the selection; else the bag's
    ``ground_truth_topic`` or ``/tf`` child ``ground_truth_frame`` (:mod:`dbenet_ros.ground_truth`).
    A malformed or unusable cloud (the InputError family) is refused (an ERROR diagnostic, counted
    in ``refused``) and the replay goes on, as in the live node; any other exception is a bug and
    propagates. A damaged bag is read as far as it can be (``metrics["bag_damage"]``). The outputs
    for the clouds processed are written in every case: at the end, when ``stop`` is set (checked
    before each cloud), when the bag cannot be read further, and before a bug's exception propagates.
    Raises BagError / ReplayError / GroundTruthError / TrajectoryError on bad input found before the work.

    ``odometry`` (default: :class:`OdometryConfig`) chooses the tracking mode and the stream
    rules; each cloud goes through :class:`dbenet_ros.sequential.SequentialStep`, the node's
    per-scan step, with the keyframe checks in line (deterministic). A stamp that does not advance
    is refused and counted.
    """
    bag, out_dir = Path(bag), Path(out_dir)
    odometry = odometry or OdometryConfig()
    inputs = open_inputs(bag, out_dir, topic, start, end, every, overwrite, ground_truth_poses, ground_truth_topic,
                         ground_truth_frame)
    first, clouds, report = inputs.first, inputs.clouds, inputs.report
    counts, latencies, stamps, poses, indices = ReplayCounts(), [], [], [], []
    stopped = None
    try:
        with BagWriter(out_dir / "bag") as writer:
            sequential = SequentialStep.offline(config, odometry, output_options, writer.typestore)
            progress = tqdm(inputs.scans(), total=inputs.total, desc="replay", unit="scan")
            try:
                for index, cloud in progress:
                    if stop is not None and stop.is_set():
                        stopped = f"interrupted before cloud {index}"
                        break
                    counts.frames += 1
                    started = time.perf_counter()
                    refusal = cloud.error if isinstance(cloud, MalformedCloud) else None
                    scan_report = None
                    if refusal is None:
                        try:
                            scan_report = sequential.process(cloud.cloud.xyz, cloud.stamp_ns, cloud.frame_id, cloud.cloud.time)
                        except InputError as err:
                            refusal = str(err)
                    if scan_report is not None and scan_report.step.refused:  # a stamp that does not advance
                        refusal = scan_report.step.reason
                    if refusal is not None:
                        counts.refused += 1
                        counts.refused_reasons.append(f"cloud {index}: {refusal}")
                        scan_report = scan_report or sequential.refuse(refusal)
                        writer.write(DIAGNOSTICS, sequential.diagnostics(scan_report, cloud.stamp_ns), cloud.stamp_ns)
                        continue
                    latencies.append(time.perf_counter() - started)
                    step = scan_report.step
                    counts.accepted += int(step.accepted and step.motion is not None)
                    counts.rejected += int(not (step.accepted or step.reinitialized))
                    counts.reinitialisations += int(step.reinitialized)
                    messages = {**scan_report.messages, DIAGNOSTICS: sequential.diagnostics(scan_report, cloud.stamp_ns)}
                    for name, msg in messages.items():
                        writer.write(name if name.startswith("/") else f"/{name}", msg, cloud.stamp_ns)
                    if step.accepted or step.reinitialized:
                        stamps.append(cloud.stamp_ns)
                        poses.append(step.pose)
                        indices.append(index)
            except BagError as err:
                stopped = f"the bag could not be read further: {err}"
    finally:
        trajectory, truth, truth_source, truth_note = inputs.truth_for(stamps, poses, indices)
        metrics = {
            "bag": str(bag),
            "topic": first.topic,
            "counts": counts.__dict__,
            "stopped": stopped,
            "bag_damage": report.to_dict(),
            "latency": latency_figures(latencies),
            "ground_truth": truth_source,
            "ground_truth_note": truth_note,
            "config": config.to_dict(),
            "odometry": dataclasses.asdict(odometry),
        }
        if truth is not None and len(trajectory) >= 2:
            metrics.update(trajectory_errors(trajectory.poses, truth))
        _write_outputs(out_dir, trajectory, truth, metrics)
    return ReplayResult(trajectory, counts, latencies, metrics)


def _write_outputs(out_dir: Path, trajectory: Trajectory, truth: np.ndarray | None, metrics: dict[str, Any]) -> None:
    write_tum(out_dir / "trajectory_tum.txt", trajectory)
    write_kitti(out_dir / "trajectory_kitti.txt", trajectory)
    ate = metrics.get("ate_m", {}).get("rmse")
    title = f"{len(trajectory)} poses" + ("" if ate is None else f", ATE RMSE {ate:.3f} m")
    plot_trajectory(out_dir / "trajectory.png", trajectory.poses, truth, title)
    (out_dir / "metrics.json").write_text(json.dumps(json_safe(metrics), indent=2) + "\n")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="replay", description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", type=Path, help="rosbag2 directory (sqlite3 / mcap) or ROS 1 .bag file")
    parser.add_argument("--out", type=Path, required=True, help="output folder (new or empty, see --overwrite)")
    parser.add_argument("--overwrite", action="store_true", help="replace the replay outputs of a non-empty --out")
    parser.add_argument("--topic", help="PointCloud2 topic (default: the bag's only one)")
    parser.add_argument("--params-file", type=Path, help="dbenet_register parameters YAML (as for the node)")
    parser.add_argument("--preset", help=f"registration preset (default: the params file's, else {DEFAULT_PRESET})")
    parser.add_argument("--model", help="descriptor model name or checkpoint path")
    parser.add_argument("--descriptor", help="dbenet or fpfh")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="NAME:=VALUE",
                        help="set a node parameter, e.g. -p voxel_size:=0.5 -p refine:=point_to_plane")
    parser.add_argument("--gt", type=Path, help="KITTI poses file, one pose per cloud of the topic")
    parser.add_argument("--calib", type=Path, help="KITTI calib.txt: --gt holds camera-0 poses, use its Tr")
    parser.add_argument("--gt-topic", help="ground-truth PoseStamped / PoseWithCovarianceStamped / Odometry topic "
                        "of the bag (default: /kitti/ground_truth/pose when present)")
    parser.add_argument("--gt-frame", help="ground truth from /tf: the child frame whose pose it is (e.g. base_link), "
                        "moved to the clouds' frame through /tf_static")
    parser.add_argument("--start", type=int, help="first cloud index")
    parser.add_argument("--end", type=int, help="cloud index to stop before")
    parser.add_argument("--every", type=int, default=1, help="use every K-th cloud")
    parser.add_argument("--mode", choices=("odometry", "localize"), default="odometry",
                        help="odometry (default), or localize in the prior map --map (dbenet_ros.localize_replay)")
    parser.add_argument("--map", type=Path, help="--mode localize: a map folder of 'dbenet map', or its map.pcd")
    return parser


def config_from_options(options: argparse.Namespace) -> NodeParameters:
    """The node's parameters (checked as the node checks them) from a params file and command-line overrides."""
    values = load_params_file(options.params_file) if options.params_file else {}
    overrides = {"model": options.model, "descriptor": options.descriptor}
    values.update({name: value for name, value in overrides.items() if value is not None})
    values.update(parse_parameter(text) for text in options.param)
    preset = options.preset or values.pop("preset", DEFAULT_PRESET)
    values.pop("preset", None)
    values.pop("use_sim_time", None)
    return node_parameters(preset, values)


def output_options(parameters: NodeParameters) -> OutputOptions:
    """The outputs the node would publish with these parameters.

    ``publish_aligned`` is not honoured (replay never writes the aligned cloud) and
    ``max_input_points`` does not apply (the bag's clouds are read whole)."""
    return dataclasses.replace(parameters.outputs, aligned=False)


def _localize(options: argparse.Namespace, parameters: NodeParameters, truth: np.ndarray | None,
              stop: threading.Event, received: list[int]) -> int:
    """``--mode localize``: :func:`dbenet_ros.localize_replay.replay_localize` and its summary line."""
    from dbenet_ros.localize_replay import replay_localize

    if options.map is None:
        raise ReplayError("--mode localize needs --map (a map folder of 'dbenet map', or its map.pcd)")
    metrics = replay_localize(options.bag, options.out, parameters.registration, options.map, topic=options.topic,
                              odometry=parameters.odometry, localize=parameters.localize,
                              output_options=output_options(parameters), ground_truth_poses=truth,
                              ground_truth_topic=options.gt_topic, ground_truth_frame=options.gt_frame,
                              start=options.start, end=options.end, every=options.every,
                              overwrite=options.overwrite, stop=stop)
    counts, first = metrics["counts"], metrics["first_fix"]
    summary = (f"replay: {counts['scans']} clouds, {counts['fixes']} fixes, {counts['tracked']} tracked, "
               f"{counts['searching']} searching, {counts['lost']} lost, {counts['refused']} refused; first fix "
               + ("none" if first is None else f"after {first['after_s']:.1f} s") +
               f"; tracking p50 {metrics['tracking_latency']['p50_ms']:.0f} ms")
    if "errors" in metrics:
        summary += f"; error p50 {metrics['errors']['translation_m']['p50']:.3f} m"
    print(summary + f"; outputs in {options.out}")
    return SIGNAL_EXIT_CODES[received[0]] if received else 0


def main(args: Sequence[str] | None = None) -> int:
    """Command line entry point; returns 0 on success, 2 on bad input (bag, parameter, file, --out),
    130 / 143 after SIGINT / SIGTERM (which stop the replay after the cloud in progress; the outputs
    for the clouds processed are written, the output bag closed)."""
    options = _parser().parse_args(args)
    stop, received = threading.Event(), []

    def request_stop(number: int, _frame: Any) -> None:
        received.append(number)
        stop.set()

    previous = {number: signal.signal(number, request_stop) for number in SIGNAL_EXIT_CODES}
    try:
        parameters = config_from_options(options)
        set_torch_threads(parameters.registration.descriptor.threads)  # once, before any torch work
        truth = None if options.gt is None else ground_truth_from_file(options.gt, options.calib)
        if options.mode == "localize":
            return _localize(options, parameters, truth, stop, received)
        result = replay(
            options.bag, options.out, parameters.registration, topic=options.topic,
            odometry=parameters.odometry,
            output_options=output_options(parameters), ground_truth_poses=truth,
            ground_truth_topic=options.gt_topic, ground_truth_frame=options.gt_frame, start=options.start,
            end=options.end, every=options.every, overwrite=options.overwrite, stop=stop,
        )
    except InputError as err:
        return report_input_error("replay", err)
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
    counts, metrics = result.counts, result.metrics
    damage = metrics["bag_damage"]
    for note in [*damage["notes"], metrics["ground_truth_note"]]:
        if note:
            print(f"replay: warning: {note}", file=sys.stderr)
    summary = (f"replay: {counts.frames} clouds, {counts.accepted} accepted, {counts.rejected} rejected, "
               f"{counts.refused} refused, {damage['skipped']} lost to bag damage; "
               f"latency p50 {metrics['latency']['p50_ms']:.0f} ms")
    if "ate_m" in metrics:
        summary += f"; ATE RMSE {metrics['ate_m']['rmse']:.3f} m, RPE {metrics['rpe_translation_m']['rmse']:.3f} m"
    if metrics["stopped"]:
        summary += f"; stopped: {metrics['stopped']}"
    print(summary + f"; outputs in {options.out}")
    return SIGNAL_EXIT_CODES[received[0]] if received else 0


if __name__ == "__main__":
    sys.exit(main())
