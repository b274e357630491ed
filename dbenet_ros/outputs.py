"""The messages dbenet_register outputs, built once for the live node (rclpy) and the replay (rosbags).

:class:`OutputBuilder` turns a registration result or an odometry step into a dict
``{topic: message}`` (topics relative to the node's namespace except /diagnostics and /tf) in the
requested flavour, and keeps the odometry state the messages need: the accumulated pose
covariance and the previous stamp (for the twist). Every stamp is an input header stamp (ns).

Frames (REP 105). The clouds' frame_id is the sensor frame ``s``; :class:`dbenet_core.odometry.Odometry`
estimates the sensor's motion, ``step.pose`` = T_s0_sk (scan k's sensor pose in the first scan's).
``base_frame`` ``b`` carries the sensor at the fixed extrinsic T_b_s (``base_to_sensor``), and
``odom_frame`` is the base's pose at the first scan, so the odometry published is

    T_odom_base_k = T_b_s @ T_s0_sk @ inv(T_b_s)

(the base's relative motion T_bj_bk is T_b_s @ T_sj_sk @ inv(T_b_s) likewise). With the default
identity extrinsic and an empty ``base_frame`` the base is the sensor.

Covariances, everywhere in this package: 6x6 over (x, y, z, roll, pitch, yaw), i.e. a small
translation and a small rotation about the x, y, z axes of the message's header frame, applied on
the left of the estimate (T = Exp(d) @ T_estimate); m^2 and rad^2. A covariance moves to another
frame with the adjoint (:func:`dbenet_core.geometry.adjoint`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from dbenet_core.geometry import change_frame, invert_transform, transform_from_xyz_rpy, transform_points
from dbenet_core.odometry import OdometryStep
from dbenet_core.registration import RegistrationResult
from msg_tools.diagnostics import diagnostic_array
from msg_tools.markers import correspondence_markers
from msg_tools.messages import Flavour
from msg_tools.pointcloud2 import encode_pointcloud2
from msg_tools.poses import odometry, pose_with_covariance_stamped, tf_message, transform_stamped

ODOMETRY, POSE, CORRESPONDENCES, ALIGNED_POINTS = "odometry", "pose", "correspondences", "aligned_points"
DIAGNOSTICS, TF = "/diagnostics", "/tf"
DIAGNOSTIC_NAME = "dbenet_register: registration"
ORIGIN_VARIANCE = 1e-9


@dataclass(frozen=True)
class OutputOptions:
    """Frames and optional outputs. ``base_frame`` empty means the input cloud's frame (the sensor
    is the base); ``base_to_sensor`` is the sensor's pose in ``base_frame`` as (x, y, z, roll,
    pitch, yaw), metres and radians (:func:`~dbenet_core.geometry.transform_from_xyz_rpy`).
    Localize mode: ``map_frame`` names the map, whose latched cloud holds at most
    ``map_cloud_points`` points."""

    odom_frame: str = "odom"
    base_frame: str = ""
    base_to_sensor: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    markers: bool = True
    aligned: bool = False
    tf: bool = True
    max_markers: int = 500
    map_frame: str = "map"
    map_cloud_points: int = 500_000

    @property
    def T_base_sensor(self) -> np.ndarray:
        """4x4 extrinsic T_b_s: maps sensor-frame points into ``base_frame``."""
        return transform_from_xyz_rpy(self.base_to_sensor)


def compose_pose_covariance(pose_covariance: np.ndarray, T_odom_target: np.ndarray, relative_covariance: np.ndarray) -> np.ndarray:
    """Covariance (odom frame) of ``T_odom_target @ T_target_source``.

    ``relative_covariance`` is the registration's covariance in the target frame; it is moved into
    the odom frame with the adjoint of ``T_odom_target`` and added (independent increments).
    """
    return pose_covariance + change_frame(relative_covariance, T_odom_target)


def twist_of(T_previous_current: np.ndarray, covariance: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean twist (vx, vy, vz, wx, wy, wz; m/s, rad/s) over ``dt_s`` seconds of the relative motion
    ``T_previous_current``, expressed in the current frame (the odometry's child_frame_id, as ROS
    wants), and its covariance.

    The motion and its ``covariance`` are in the previous frame; both are rotated by R^T (the
    rotation vector is its own image under R, so only the translation changes)."""
    rotation, translation = T_previous_current[:3, :3], T_previous_current[:3, 3]
    rates = np.concatenate([rotation.T @ translation, rotation.T @ Rotation.from_matrix(rotation).as_rotvec()])
    to_current = np.kron(np.eye(2), rotation.T)
    return rates / dt_s, to_current @ covariance @ to_current.T / dt_s**2


def step_status(step: OdometryStep, max_consecutive_rejections: int) -> tuple[str, str]:
    """Diagnostic level ("OK" / "WARN" / "ERROR") and message of an odometry step."""
    if step.refused:
        return "WARN", f"refused ({step.reason})"
    if step.reinitialized:
        return "WARN", "re-initialised from this scan"
    if step.accepted:
        text = "first scan" if step.motion is None else f"accepted ({step.estimator})"
        return ("WARN", "; ".join([text, *step.warnings])) if step.warnings else ("OK", text)
    if step.consecutive_rejections >= max_consecutive_rejections:
        return "ERROR", (f"rejected ({step.reason}); {step.consecutive_rejections} in a row, "
                         "re-initialising from the next scan")
    return "WARN", f"rejected ({step.reason})"


def result_values(result: RegistrationResult) -> dict[str, object]:
    """Diagnostic figures of a registration."""
    return {
        "fitness": result.fitness,
        "inliers": result.num_inliers,
        "correspondences": result.num_correspondences,
        "inlier_rmse_m": result.inlier_rmse,
        "registration_ms": 1000.0 * result.timings.get("total", 0.0),
    }


def step_values(step: OdometryStep) -> dict[str, object]:
    """Diagnostic figures of an odometry step: its registration's (none on a first or
    re-initialising scan) and the current run of rejections."""
    values = {} if step.result is None else result_values(step.result)
    values["consecutive_rejections"] = step.consecutive_rejections
    return values


class OutputBuilder:
    """Builds the output messages in ``flavour`` ("rclpy" or a rosbags Typestore)."""

    def __init__(self, options: OutputOptions, flavour: Flavour = "rclpy") -> None:
        self.options = options
        self.flavour = flavour
        self.reset()

    def reset(self) -> None:
        """Forget the odometry state (the sensor pose's covariance, in the first scan's sensor
        frame, back to the origin's; no previous stamp)."""
        self.pose_covariance = ORIGIN_VARIANCE * np.eye(6)
        self._previous_stamp_ns: int | None = None

    def registration(self, result: RegistrationResult, source_points: np.ndarray, stamp_ns: int,
                     target_frame: str, target_stamp_ns: int) -> dict[str, Any]:
        """Pose (T_target_source), markers and aligned cloud of an accepted registration, in the
        target frame. The pose carries the source stamp (DESIGN); the markers and the aligned cloud
        are points in the target cloud's frame, so they carry the target stamp: a TF consumer (RViz
        with fixed frame odom) then places them where the target scan was, also when both clouds
        share one sensor frame_id, as consecutive scans do."""
        messages = {POSE: pose_with_covariance_stamped(
            result.transformation, result.covariance, stamp_ns=stamp_ns, frame_id=target_frame, flavour=self.flavour)}
        return {**messages, **self._clouds(result, source_points, target_frame, target_stamp_ns)}

    def _clouds(self, result: RegistrationResult, source_points: np.ndarray, target_frame: str,
                target_stamp_ns: int, T_frame_target: np.ndarray | None = None) -> dict[str, Any]:
        """The optional markers and aligned cloud of a registration, in ``target_frame`` (the
        registration's target frame, or a frame ``T_frame_target`` maps it into) with its stamp."""
        into = np.eye(4) if T_frame_target is None else T_frame_target
        T, options, flavour = into @ result.transformation, self.options, self.flavour
        messages: dict[str, Any] = {}
        if options.markers:
            source_matched, target_matched = result.matched_points()
            messages[CORRESPONDENCES] = correspondence_markers(
                transform_points(source_matched, T), transform_points(target_matched, into), result.inlier_mask,
                stamp_ns=target_stamp_ns, frame_id=target_frame, max_markers=options.max_markers, flavour=flavour)
        if options.aligned:
            messages[ALIGNED_POINTS] = encode_pointcloud2(
                transform_points(source_points, T), stamp_ns=target_stamp_ns, frame_id=target_frame, flavour=flavour)
        return messages

    def odometry_step(self, step: OdometryStep, points: np.ndarray, stamp_ns: int, frame_id: str) -> dict[str, Any]:
        """Messages of one odometry step: nothing for a rejection; odometry (+ /tf) for the first
        scan and a re-initialisation; plus the pose (the step's motion T_sj_sk with its covariance,
        in the previous pose's sensor frame) for an estimated motion, and markers and the aligned
        cloud when the learned registration produced it.

        ``step`` holds the sensor's motion, ``points`` and ``frame_id`` are the scan's (sensor frame);
        the odometry and /tf are the base's, T_odom_base (module docstring)."""
        if not (step.accepted or step.reinitialized):
            return {}
        messages: dict[str, Any] = {}
        twist = twist_covariance = None
        previous = self._previous_stamp_ns  # the last published pose's stamp
        T_base_sensor = self.options.T_base_sensor
        T_sensor_base = invert_transform(T_base_sensor)
        if step.motion is not None:
            self.pose_covariance = compose_pose_covariance(
                self.pose_covariance, step.pose @ invert_transform(step.motion), step.covariance)
            messages[POSE] = pose_with_covariance_stamped(
                step.motion, step.covariance, stamp_ns=stamp_ns, frame_id=frame_id, flavour=self.flavour)
            if step.result is not None and step.estimator == "learned":  # its target: the previous scan or a keyframe
                T_previous_target = step.motion @ invert_transform(step.result.transformation)
                messages.update(self._clouds(step.result, points, frame_id, stamp_ns if previous is None else previous,
                                             T_previous_target))
            if previous is not None and stamp_ns > previous:
                twist, twist_covariance = twist_of(
                    T_base_sensor @ step.motion @ T_sensor_base,
                    change_frame(step.covariance, T_base_sensor), (stamp_ns - previous) * 1e-9)
        self._previous_stamp_ns = stamp_ns
        child, odom = self.options.base_frame or frame_id, self.options.odom_frame
        T_odom_base = T_base_sensor @ step.pose @ T_sensor_base
        messages[ODOMETRY] = odometry(
            T_odom_base, change_frame(self.pose_covariance, T_base_sensor), stamp_ns=stamp_ns, frame_id=odom,
            child_frame_id=child, twist=twist, twist_covariance=twist_covariance, flavour=self.flavour)
        if self.options.tf:
            messages[TF] = tf_message([transform_stamped(
                T_odom_base, stamp_ns=stamp_ns, frame_id=odom, child_frame_id=child, flavour=self.flavour)],
                flavour=self.flavour)
        return messages

    def diagnostics(self, level: str, text: str, values: dict[str, object], stamp_ns: int,
                    hardware_id: str = "") -> Any:
        """/diagnostics message with one status for the input stamped ``stamp_ns``."""
        return diagnostic_array(DIAGNOSTIC_NAME, level, text, values, stamp_ns=stamp_ns, hardware_id=hardware_id,
                                flavour=self.flavour)
