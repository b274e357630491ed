"""``replay BAG --out DIR --mode localize --map MAP``: localise every selected cloud of a bag in a
prior map (:class:`dbenet_core.localization.Localizer`), offline and deterministic, and write

- ``trajectory_tum.txt``: T_map_sensor of every scan that got an accepted pose (TUM lines
  ``stamp x y z qx qy qz qw``, the cloud's header stamp);
- ``bag/``: rosbag2 (mcap) with what the node publishes (:mod:`dbenet_ros.localize_outputs`, the
  same builder): /pose (T_map_base) and /tf (map -> odom; no odometry runs beside a replay, so odom
  is the base itself) for every accepted pose, /diagnostics for every cloud, and /map_points once
  (transient local, at the first cloud's stamp);
- ``metrics.json``: counts (scans, fixes, tracked, searching, lost, refused), the time to the
  first fix (from the first scan's stamp to the fix's, and the wall seconds spent until it), the
  latency p50 / p95 / max of every scan and of the tracked ones, and with ground truth the errors
  of every pose (map frame against the truth's frame, unaligned: the map must be in the truth's
  frame, as a map built from the truth poses is) and the fixes beyond the check tolerance (wrong).

Inputs are checked as replay checks them (:mod:`dbenet_ros.replay_inputs`); the map is read and
its submaps described (or read from their cache beside it) before the work.
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from dbenet_core.config import OdometryConfig, RegistrationConfig
from dbenet_core.errors import InputError
from dbenet_core.geometry import transform_errors
from dbenet_core.localization import LocalizeConfig, Localizer, describe_submaps, read_map
from dbenet_core.trajectory import Trajectory, write_tum
from dbenet_ros.localize_outputs import MAP_POINTS, LocalizeOutputs
from dbenet_ros.outputs import DIAGNOSTICS, OutputOptions
from dbenet_ros.replay_inputs import json_safe, open_inputs
from dbenet_ros.run_figures import latency_figures
from msg_tools.bags import BagError, BagWriter, MalformedCloud

STATES = ("searching", "localised", "lost")


def _spread(values: list[float]) -> dict[str, float]:
    array = np.asarray(values, dtype=np.float64)
    return {"p50": float(np.percentile(array, 50)), "p95": float(np.percentile(array, 95)), "max": float(array.max()),
            "count": len(array)}


def replay_localize(bag: Path | str, out_dir: Path | str, config: RegistrationConfig, map_path: Path | str, *,
                    topic: str | None = None, odometry: OdometryConfig | None = None,
                    localize: LocalizeConfig = LocalizeConfig(), output_options: OutputOptions = OutputOptions(),
                    ground_truth_poses: np.ndarray | None = None,
                    ground_truth_topic: str | None = None, ground_truth_frame: str | None = None,
                    start: int | None = None, end: int | None = None, every: int = 1, overwrite: bool = False,
                    stop: threading.Event | None = None) -> dict[str, Any]:
    """Localise the selected clouds of ``bag`` in the map at ``map_path`` (a map folder or its
    map.pcd) and write the outputs into ``out_dir`` (the bag's messages in ``output_options``'
    frames); returns the metrics. A malformed or unusable cloud is refused (an ERROR diagnostic)
    and counted; the outputs are written however the loop ends (``stop``, a bag unreadable
    further). MapError, BagError, ReplayError, GroundTruthError on bad input."""
    bag, out_dir = Path(bag), Path(out_dir)
    prior_map = read_map(map_path)
    described = describe_submaps(prior_map, config)
    inputs = open_inputs(bag, out_dir, topic, start, end, every, overwrite, ground_truth_poses, ground_truth_topic,
                         ground_truth_frame)
    localizer = Localizer(prior_map, described, config, localize, odometry)
    counts = {"scans": 0, "fixes": 0, "tracked": 0, "searching": 0, "lost": 0, "refused": 0}
    latencies, tracking, stamps, poses, indices, estimators, refused = [], [], [], [], [], [], []
    first_stamp = first_fix = None
    wall_started, stopped = time.perf_counter(), None
    try:
        with BagWriter(out_dir / "bag", transient_local_topics=(f"/{MAP_POINTS}",)) as writer:
            outputs = LocalizeOutputs(output_options, writer.typestore)
            for index, cloud in tqdm(inputs.scans(), total=inputs.total, desc="localize", unit="scan"):
                if stop is not None and stop.is_set():
                    stopped = f"interrupted before cloud {index}"
                    break
                counts["scans"] += 1
                if first_stamp is None:
                    first_stamp = cloud.stamp_ns
                    writer.write(f"/{MAP_POINTS}", outputs.map_cloud(prior_map.points, first_stamp), first_stamp)
                started = time.perf_counter()
                try:
                    if isinstance(cloud, MalformedCloud):
                        raise InputError(cloud.error)
                    step = localizer.step(cloud.cloud.xyz, cloud.stamp_ns * 1e-9)
                except InputError as err:
                    counts["refused"] += 1
                    refused.append(f"cloud {index}: {err}")
                    writer.write(DIAGNOSTICS, outputs.diagnostics("ERROR", f"input refused: {err}", {}, cloud.stamp_ns),
                                 cloud.stamp_ns)
                    continue
                latencies.append(time.perf_counter() - started)
                report = outputs.step(step, cloud.stamp_ns, cloud.frame_id)
                messages = {**report.messages, DIAGNOSTICS: outputs.diagnostics(
                    report.level, report.text, {**report.values, "latency_ms": 1000.0 * latencies[-1]}, cloud.stamp_ns)}
                for name, msg in messages.items():
                    writer.write(name if name.startswith("/") else f"/{name}", msg, cloud.stamp_ns)
                if not step.accepted:
                    counts[step.state] += 1
                    continue
                counts["fixes" if step.estimator == "global" else "tracked"] += 1
                if step.estimator == "tracking":
                    tracking.append(latencies[-1])
                if first_fix is None:
                    first_fix = {"after_s": (cloud.stamp_ns - first_stamp) * 1e-9,
                                 "wall_s": time.perf_counter() - wall_started, "scan": counts["scans"]}
                stamps.append(cloud.stamp_ns)
                poses.append(step.pose)
                indices.append(index)
                estimators.append(step.estimator)
    except BagError as err:
        stopped = f"the bag could not be read further: {err}"
    finally:
        localizer.close()
        trajectory, truth, truth_source, truth_note = inputs.truth_for(stamps, poses, indices)
        metrics = {
            "bag": str(bag), "topic": inputs.first.topic, "map": str(prior_map.path), "submaps": len(described.submaps),
            "submap_cache_hit": described.cache_hit, "counts": counts, "refused_reasons": refused,
            "stopped": stopped, "bag_damage": inputs.report.to_dict(), "first_fix": first_fix,
            "latency": latency_figures(latencies), "tracking_latency": latency_figures(tracking),
            "ground_truth": truth_source, "ground_truth_note": truth_note, "config": config.to_dict(),
            "localize": dataclasses.asdict(localize),
        }
        if truth is not None and len(trajectory):
            metrics["errors"] = _errors(trajectory.poses, truth, estimators, localize)
        write_tum(out_dir / "trajectory_tum.txt", trajectory)
        (out_dir / "metrics.json").write_text(json.dumps(json_safe(metrics), indent=2) + "\n")
    return metrics


def _errors(poses: np.ndarray, truth: np.ndarray, estimators: list[str], localize: LocalizeConfig) -> dict[str, Any]:
    """Translation (m) and rotation (deg) errors of every pose, of the tracked ones, and the fixes
    beyond the check tolerance (``wrong_fixes``)."""
    rotation, translation = np.array([transform_errors(pose, true) for pose, true in zip(poses, truth)]).T
    tracked = np.array([name == "tracking" for name in estimators])
    fixes = ~tracked
    wrong = (translation[fixes] > localize.check_tolerance) | (rotation[fixes] > localize.check_tolerance_deg)
    figures: dict[str, Any] = {"translation_m": _spread(translation.tolist()), "rotation_deg": _spread(rotation.tolist()),
                               "wrong_fixes": int(wrong.sum())}
    if tracked.any():
        figures["tracked_translation_m"] = _spread(translation[tracked].tolist())
    return figures
