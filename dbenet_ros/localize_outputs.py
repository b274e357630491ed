"""The messages of the localize mode, built once for the live node (rclpy) and ``replay --mode
localize`` (rosbags), so that the two cannot drift.

Frames (REP 105). The Localizer returns T_map_sensor, the pose of the clouds' frame ``s`` in the
map; the node publishes the base ``b`` (``base_frame``, carrying the sensor at the extrinsic
T_b_s, ``base_to_sensor``; empty: the sensor is the base):

    T_map_base = T_map_sensor @ inv(T_b_s)
    T_map_odom = T_map_base(k) @ inv(T_odom_base(k))

with T_odom_base(k) the odometry running beside the node at the scan's stamp, or the identity
when there is none (odom is then the base itself, and map -> odom is T_map_base). The covariance
(6x6 over x y z roll pitch yaw of a small motion on the left, in the map frame; m^2, rad^2) is
the Localizer's unchanged: Exp(d) T_map_sensor inv(T_b_s) = Exp(d) T_map_base, so a fixed
extrinsic on the right leaves it as it is (never smaller than the Localizer's).

Only an accepted pose yields ``pose`` and /tf; every scan yields a diagnostic with the state
("localised" OK, "searching" WARN, "lost" ERROR) and the reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from dbenet_core.geometry import invert_transform
from dbenet_core.localization.localizer import LocalizeStep
from dbenet_ros.outputs import POSE, TF, OutputOptions
from dbenet_ros.sequential import ScanReport
from msg_tools.diagnostics import diagnostic_array
from msg_tools.messages import Flavour
from msg_tools.pointcloud2 import encode_pointcloud2
from msg_tools.poses import pose_with_covariance_stamped, tf_message, transform_stamped

MAP_POINTS = "map_points"
LOCALIZE_DIAGNOSTIC_NAME = "dbenet_register: localization"
STATE_LEVELS = {"localised": "OK", "searching": "WARN", "lost": "ERROR"}
LOADING_STATE = "loading map"


@dataclass(frozen=True)
class OdomPose:
    """The odometry's base pose T_odom_base at a scan, in frame ``frame``; ``pose`` None (with the
    ``note`` why) when no odometry message was close enough to the scan's stamp."""

    pose: np.ndarray | None
    frame: str
    note: str | None = None


class LocalizeOutputs:
    """Builds the localize mode's messages in ``flavour`` ("rclpy" or a rosbags Typestore)."""

    def __init__(self, options: OutputOptions, flavour: Flavour = "rclpy") -> None:
        self.options = options
        self.flavour = flavour

    def identity_odom(self) -> OdomPose:
        """odom when no odometry runs beside the node: the base itself (T_odom_base = I)."""
        return OdomPose(np.eye(4), self.options.odom_frame)

    def step(self, step: LocalizeStep, stamp_ns: int, frame_id: str, odom: OdomPose | None = None) -> ScanReport:
        """The outputs of one localised scan stamped ``stamp_ns`` from sensor frame ``frame_id``:
        ``pose`` (T_map_base) and /tf (map -> odom, when ``options.tf`` and ``odom`` has a pose;
        default the identity odom) for an accepted pose, nothing else otherwise; and the
        diagnostic's level, text and values (``ScanReport.step`` is None: not an odometry step)."""
        odom = odom or self.identity_odom()
        values = step_values(step)
        if not step.accepted:
            return ScanReport(None, {}, STATE_LEVELS[step.state], f"{step.state}: {step.reason}", values)
        map_frame, T_sensor_base = self.options.map_frame, invert_transform(self.options.T_base_sensor)
        T_map_base = step.pose @ T_sensor_base
        messages: dict[str, Any] = {POSE: pose_with_covariance_stamped(
            T_map_base, step.covariance, stamp_ns=stamp_ns, frame_id=map_frame, flavour=self.flavour)}
        level, text = "OK", f"localised ({'global fix' if step.estimator == 'global' else 'tracking'})"
        if odom.pose is None:
            level, text = "WARN", f"{text}; map -> {odom.frame} not published: {odom.note}"
            values["map_to_odom"] = f"not published: {odom.note}"
        elif self.options.tf:
            messages[TF] = tf_message([transform_stamped(
                T_map_base @ invert_transform(odom.pose), stamp_ns=stamp_ns, frame_id=map_frame,
                child_frame_id=odom.frame, flavour=self.flavour)], flavour=self.flavour)
            values["map_to_odom"] = "published"
        else:
            values["map_to_odom"] = "off (publish_tf false, or tf2_msgs not importable)"
        values["base_frame"] = self.options.base_frame or frame_id
        return ScanReport(None, messages, level, text, values)

    def diagnostics(self, level: str, text: str, values: dict[str, object], stamp_ns: int,
                    hardware_id: str = "") -> Any:
        """/diagnostics message with one status (the localisation's) for the input stamped ``stamp_ns``."""
        return diagnostic_array(LOCALIZE_DIAGNOSTIC_NAME, level, text, values, stamp_ns=stamp_ns,
                                hardware_id=hardware_id, flavour=self.flavour)

    def loading(self, text: str, stamp_ns: int, hardware_id: str = "") -> Any:
        """The diagnostic while the map is being read or described: WARN, state "loading map"."""
        return self.diagnostics("WARN", f"{LOADING_STATE}: {text}", {"state": LOADING_STATE}, stamp_ns, hardware_id)

    def map_cloud(self, points: np.ndarray, stamp_ns: int) -> Any:
        """The map as a PointCloud2 in ``map_frame`` for RViz: at most ``map_cloud_points`` points,
        thinned evenly (every k-th voxel of map.pcd), float32 coordinates."""
        stride = max(1, math.ceil(len(points) / self.options.map_cloud_points))
        return encode_pointcloud2(np.asarray(points[::stride], dtype=np.float32), stamp_ns=stamp_ns,
                                  frame_id=self.options.map_frame, flavour=self.flavour)


def step_values(step: LocalizeStep) -> dict[str, object]:
    """Diagnostic figures of a localised scan: state, estimator, reason, submap, notes, stage times (ms)."""
    values: dict[str, object] = {"state": step.state, "estimator": step.estimator or "none",
                                 "reason": step.reason or "none"}
    if step.submap is not None:
        values["submap"] = step.submap
    values.update({f"{stage}_ms": 1000.0 * seconds for stage, seconds in step.timings.items()})
    if step.notes:
        values["note"] = "; ".join(step.notes)
    return values
