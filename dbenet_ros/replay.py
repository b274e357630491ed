"""``replay``: run the node's odometry offline over a bag, without DDS, and write every output to a folder.

    replay BAG --out DIR [--topic T] [--params-file YAML] [--preset P] [--model M] [--descriptor D]
           [-p NAME:=VALUE ...] [--gt POSES [--calib CALIB]] [--start I] [--end I] [--every K]

Registration settings are the node's parameters (docs/ROS.md): from ``--params-file`` (the node's
YAML), then ``--preset`` / ``--model`` / ``--descriptor``, then ``-p NAME:=VALUE`` (as ``ros2 run ... -p``).

Reads a rosbag2 (sqlite3 / mcap) or ROS 1 bag through :mod:`msg_tools.bags`, registers every cloud
of the topic (auto-selected when the bag has one) with :class:`dbenet_core.odometry.Odometry`
(the same code path as the live node, same output messages via :mod:`dbenet_ros.outputs`) and writes
into DIR:

- ``bag/``: rosbag2 (mcap) with /odometry, /pose, /correspondences, /diagnostics, /tf;
- ``trajectory_tum.txt`` and ``trajectory_kitti.txt`` (T_odom_sensor of every published odometry);
- ``trajectory.png`` (x-y path, with ground truth when known);
- ``metrics.json``: frame counts, per-frame latency p50 / p95 / max, and with ground truth ATE / RPE.

Ground truth comes from ``--gt`` (a KITTI poses file, one pose per cloud of the topic in bag order,
camera-0 poses converted with ``--calib``'s Tr when given) or else from a PoseStamped topic of the
bag (``--gt-topic``, default /kitti/ground_truth/pose as kitti2bag writes it), matched by stamp.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import chain
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from tqdm import tqdm

from dbenet_core.config import RegistrationConfig
from dbenet_core.datasets.kitti import read_calib, read_poses, velo_poses_from_camera
from dbenet_core.errors import InputError, report_input_error
from dbenet_core.odometry import Odometry
from dbenet_core.registration import RegistrationError
from dbenet_ros.outputs import DIAGNOSTICS, OutputBuilder, OutputOptions, step_status, step_values
from dbenet_ros.params import DEFAULT_PRESET, NODE_PARAMETERS, check_node_values, registration_config
from dbenet_ros.trajectory import (
    Trajectory,
    ground_truth_at,
    latency_figures,
    plot_trajectory,
    trajectory_errors,
    write_kitti,
    write_tum,
)
from msg_tools.bags import BagError, BagWriter, MalformedCloud, count_messages, iter_messages, iter_pointclouds
from msg_tools.messages import stamp_ns_of
from msg_tools.poses import pose_msg_to_matrix

GROUND_TRUTH_TOPIC = "/kitti/ground_truth/pose"
NODE_SECTION = "dbenet_register"
DEFAULT_MAX_REJECTIONS = next(spec.default for spec in NODE_PARAMETERS if spec.name == "max_consecutive_rejections")


class ReplayError(InputError):
    """Unusable replay input: output folder in use, bad parameters file, ground truth that does not fit."""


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


def ground_truth_from_bag(bag: Path, topic: str) -> Trajectory | None:
    """Poses (PoseStamped, header stamps) of ``topic``, or None when the bag lacks it."""
    try:
        messages = list(iter_messages(bag, [topic]))
    except BagError:
        return None
    stamps = [stamp_ns_of(msg.header) for _, _, _, msg in messages]
    return Trajectory.of(stamps, [pose_msg_to_matrix(msg.pose) for _, _, _, msg in messages]) if messages else None


def ground_truth_from_file(poses_path: Path, calib_path: Path | None) -> np.ndarray:
    """KITTI poses ``[T, 4, 4]``; camera-0 poses become velodyne poses when ``calib_path`` is given."""
    poses = read_poses(poses_path)
    return poses if calib_path is None else velo_poses_from_camera(poses, read_calib(calib_path)["Tr"])


def parse_parameter(text: str) -> tuple[str, Any]:
    """``"NAME:=VALUE"`` -> (NAME, VALUE parsed as YAML, as ``ros2 run ... -p`` does)."""
    name, separator, value = text.partition(":=")
    if not separator or not name:
        raise ReplayError(f"parameter {text!r} is not of the form NAME:=VALUE")
    try:
        return name, yaml.safe_load(value)
    except yaml.YAMLError as err:
        raise ReplayError(f"parameter {name}: cannot parse value {value!r}: {err}") from err


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {key: _json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(item) for item in value]
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def replay(
    bag: Path | str,
    out_dir: Path | str,
    config: RegistrationConfig,
    *,
    topic: str | None = None,
    max_consecutive_rejections: int = DEFAULT_MAX_REJECTIONS,
    output_options: OutputOptions = OutputOptions(),
    ground_truth_poses: np.ndarray | None = None,
    ground_truth_topic: str = GROUND_TRUTH_TOPIC,
    start: int | None = None,
    end: int | None = None,
    every: int = 1,
) -> ReplayResult:
    """Register every selected cloud of ``bag`` sequentially and write the outputs into ``out_dir``.

    ``ground_truth_poses`` ([T, 4, 4], one per cloud of the topic in bag order, before selection)
    take precedence over the bag's ``ground_truth_topic``. A malformed or unusable cloud is refused
    (an ERROR diagnostic, counted in ``refused``) and the replay goes on, as in the live node.
    Raises BagError / ReplayError on bad input.
    """
    bag, out_dir = Path(bag), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    clouds = iter_pointclouds(bag, topic, start, end, every, on_error="report")
    first = next(clouds, None)
    if first is None:
        raise ReplayError(f"{bag}: no cloud selected (start={start}, end={end}, every={every})")
    total = len(range(*slice(start, end, every).indices(count_messages(bag, first.topic))))
    odometry = Odometry(config, max_consecutive_rejections)
    counts, latencies, stamps, poses, indices = ReplayCounts(), [], [], [], []
    with BagWriter(out_dir / "bag") as writer:
        outputs = OutputBuilder(output_options, flavour=writer.typestore)
        selected_indices = range(*slice(start, end, every).indices(10**12))
        progress = tqdm(zip(selected_indices, chain([first], clouds)), total=total, desc="replay", unit="scan")
        for index, cloud in progress:
            counts.frames += 1
            started = time.perf_counter()
            refusal = cloud.error if isinstance(cloud, MalformedCloud) else None
            if refusal is None:
                try:
                    step = odometry.register_frame(cloud.cloud.xyz, cloud.stamp_ns * 1e-9)
                except RegistrationError as err:
                    refusal = str(err)
                except Exception as err:  # noqa: BLE001 - like the node: one frame's failure must not end the run
                    refusal = f"registration failed: {type(err).__name__}: {err}"
            if refusal is not None:
                counts.refused += 1
                counts.refused_reasons.append(f"cloud {index}: {refusal}")
                writer.write(DIAGNOSTICS, outputs.diagnostics("ERROR", f"input refused: {refusal}", {}, cloud.stamp_ns),
                             cloud.stamp_ns)
                continue
            latencies.append(time.perf_counter() - started)
            counts.accepted += int(step.accepted and step.result is not None)
            counts.rejected += int(step.result is not None and not step.accepted)
            counts.reinitialisations += int(step.reinitialized)
            messages = outputs.odometry_step(step, cloud.cloud.xyz, cloud.stamp_ns, cloud.frame_id)
            level, text = step_status(step, max_consecutive_rejections)
            messages[DIAGNOSTICS] = outputs.diagnostics(level, text, step_values(step), cloud.stamp_ns)
            for name, msg in messages.items():
                writer.write(name if name.startswith("/") else f"/{name}", msg, cloud.stamp_ns)
            if step.accepted or step.reinitialized:
                stamps.append(cloud.stamp_ns)
                poses.append(step.pose)
                indices.append(index)
    trajectory = Trajectory.of(stamps, poses)
    truth, truth_source = _ground_truth(bag, trajectory, indices, ground_truth_poses, ground_truth_topic)
    metrics = {
        "bag": str(bag),
        "topic": first.topic,
        "counts": counts.__dict__,
        "latency": latency_figures(latencies),
        "ground_truth": truth_source,
        "config": config.to_dict(),
        "max_consecutive_rejections": max_consecutive_rejections,
    }
    if truth is not None and len(trajectory) >= 2:
        metrics.update(trajectory_errors(trajectory.poses, truth))
    _write_outputs(out_dir, trajectory, truth, metrics)
    return ReplayResult(trajectory, counts, latencies, metrics)


def _ground_truth(
    bag: Path, trajectory: Trajectory, indices: list[int], poses: np.ndarray | None, topic: str
) -> tuple[np.ndarray | None, str | None]:
    if poses is not None:
        if indices and max(indices) >= len(poses):
            raise ReplayError(f"ground truth has {len(poses)} poses, the bag's cloud {max(indices)} has none")
        return poses[indices], "file"
    in_bag = ground_truth_from_bag(bag, topic)
    if in_bag is None:
        return None, None
    matched = ground_truth_at(trajectory.stamps_ns, in_bag)
    return matched, (f"bag topic {topic}" if matched is not None else None)


def _write_outputs(out_dir: Path, trajectory: Trajectory, truth: np.ndarray | None, metrics: dict[str, Any]) -> None:
    write_tum(out_dir / "trajectory_tum.txt", trajectory)
    write_kitti(out_dir / "trajectory_kitti.txt", trajectory)
    ate = metrics.get("ate_m", {}).get("rmse")
    title = f"{len(trajectory)} poses" + ("" if ate is None else f", ATE RMSE {ate:.3f} m")
    plot_trajectory(out_dir / "trajectory.png", trajectory.poses, truth, title)
    (out_dir / "metrics.json").write_text(json.dumps(_json_safe(metrics), indent=2) + "\n")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="replay", description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", type=Path, help="rosbag2 directory (sqlite3 / mcap) or ROS 1 .bag file")
    parser.add_argument("--out", type=Path, required=True, help="output folder (its bag/ must not exist)")
    parser.add_argument("--topic", help="PointCloud2 topic (default: the bag's only one)")
    parser.add_argument("--params-file", type=Path, help="dbenet_register parameters YAML (as for the node)")
    parser.add_argument("--preset", help=f"registration preset (default: the params file's, else {DEFAULT_PRESET})")
    parser.add_argument("--model", help="descriptor model name or checkpoint path")
    parser.add_argument("--descriptor", help="dbenet or fpfh")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="NAME:=VALUE",
                        help="set a node parameter, e.g. -p voxel_size:=0.5 -p refine:=point_to_plane")
    parser.add_argument("--gt", type=Path, help="KITTI poses file, one pose per cloud of the topic")
    parser.add_argument("--calib", type=Path, help="KITTI calib.txt: --gt holds camera-0 poses, use its Tr")
    parser.add_argument("--gt-topic", default=GROUND_TRUTH_TOPIC, help="PoseStamped ground-truth topic in the bag")
    parser.add_argument("--start", type=int, help="first cloud index")
    parser.add_argument("--end", type=int, help="cloud index to stop before")
    parser.add_argument("--every", type=int, default=1, help="use every K-th cloud")
    return parser


def config_from_options(options: argparse.Namespace) -> tuple[RegistrationConfig, dict[str, Any]]:
    """Registration configuration and node parameters from a params file and command-line overrides."""
    values = load_params_file(options.params_file) if options.params_file else {}
    overrides = {"model": options.model, "descriptor": options.descriptor}
    values.update({name: value for name, value in overrides.items() if value is not None})
    values.update(parse_parameter(text) for text in options.param)
    preset = options.preset or values.pop("preset", DEFAULT_PRESET)
    values.pop("preset", None)
    node_names = {spec.name for spec in NODE_PARAMETERS} | {"use_sim_time"}
    node_values = {name: values.pop(name) for name in list(values) if name in node_names}
    node_values.pop("use_sim_time", None)
    return registration_config(preset, values), check_node_values(node_values)


def output_options(node_values: dict[str, Any]) -> OutputOptions:
    """The outputs the node would publish with these node parameters (defaults of NODE_PARAMETERS).

    ``publish_aligned`` is not honoured (replay never writes the aligned cloud) and
    ``max_input_points`` does not apply (the bag's clouds are read whole)."""
    settings = {spec.name: node_values.get(spec.name, spec.default) for spec in NODE_PARAMETERS}
    return OutputOptions(odom_frame=settings["odom_frame"], base_frame=settings["base_frame"],
                         markers=settings["publish_markers"], aligned=False, tf=settings["publish_tf"],
                         max_markers=settings["max_markers"])


def main(args: Sequence[str] | None = None) -> int:
    """Command line entry point; returns 0 on success, 2 on bad input (bag, parameter, file)."""
    options = _parser().parse_args(args)
    try:
        config, node_values = config_from_options(options)
        truth = None if options.gt is None else ground_truth_from_file(options.gt, options.calib)
        result = replay(
            options.bag, options.out, config, topic=options.topic,
            max_consecutive_rejections=node_values.get("max_consecutive_rejections", DEFAULT_MAX_REJECTIONS),
            output_options=output_options(node_values), ground_truth_poses=truth,
            ground_truth_topic=options.gt_topic, start=options.start, end=options.end, every=options.every,
        )
    except InputError as err:
        return report_input_error("replay", err)
    counts, metrics = result.counts, result.metrics
    summary = (f"replay: {counts.frames} clouds, {counts.accepted} accepted, {counts.rejected} rejected, "
               f"{counts.refused} refused; latency p50 {metrics['latency']['p50_ms']:.0f} ms")
    if "ate_m" in metrics:
        summary += f"; ATE RMSE {metrics['ate_m']['rmse']:.3f} m, RPE {metrics['rpe_translation_m']['rmse']:.3f} m"
    print(summary + f"; outputs in {options.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
