"""The messages dbenet_register outputs, built once for the live node (rclpy) and the replay (rosbags).

:class:`OutputBuilder` turns a registration result or an odometry step into a dict
``{topic: message}`` (topics relative to the node's namespace except /diagnostics and /tf) in the
requested flavour, and keeps the odometry state the messages need: the accumulated pose
covariance and the previous stamp (for the twist). Every stamp is an input header stamp (ns).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from dbenet_core.geometry import invert_transform, skew, transform_points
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
    """Frames and optional outputs: ``base_frame`` empty means the input cloud's frame."""

    odom_frame: str = "odom"
    base_frame: str = ""
    markers: bool = True
    aligned: bool = False
    tf: bool = True
    max_markers: int = 500


def compose_pose_covariance(pose_covariance: np.ndarray, T_odom_target: np.ndarray, relative_covariance: np.ndarray) -> np.ndarray:
    """Covariance (x, y, z, roll, pitch, yaw; odom frame) of ``T_odom_target @ T_target_source``.

    ``relative_covariance`` is the registration's covariance in the target frame; it is moved into
    the odom frame with the adjoint of ``T_odom_target`` and added (independent increments).
    """
    rotation, translation = T_odom_target[:3, :3], T_odom_target[:3, 3]
    adjoint = np.zeros((6, 6))
    adjoint[:3, :3] = rotation
    adjoint[:3, 3:] = skew(translation) @ rotation
    adjoint[3:, 3:] = rotation
    return pose_covariance + adjoint @ relative_covariance @ adjoint.T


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
    if step.result is None:
        return ("WARN", "re-initialised from this scan") if step.reinitialized else ("OK", "first scan")
    if step.accepted:
        return "OK", "accepted"
    if step.consecutive_rejections >= max_consecutive_rejections:
        return "ERROR", (f"rejected ({step.result.reason}); {step.consecutive_rejections} in a row, "
                         "re-initialising from the next scan")
    return "WARN", f"rejected ({step.result.reason})"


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
        """Forget the odometry state (covariance back to the origin's, no previous stamp)."""
        self.pose_covariance = ORIGIN_VARIANCE * np.eye(6)
        self._previous_stamp_ns: int | None = None

    def registration(self, result: RegistrationResult, source_points: np.ndarray, stamp_ns: int,
                     target_frame: str, target_stamp_ns: int) -> dict[str, Any]:
        """Pose (T_target_source), markers and aligned cloud of an accepted registration, in the
        target frame. The pose carries the source stamp (DESIGN); the markers and the aligned cloud
        are points in the target cloud's frame, so they carry the target stamp: a TF consumer (RViz
        with fixed frame odom) then places them where the target scan was, also when both clouds
        share one sensor frame_id, as consecutive scans do."""
        T, options, flavour = result.transformation, self.options, self.flavour
        messages = {POSE: pose_with_covariance_stamped(
            T, result.covariance, stamp_ns=stamp_ns, frame_id=target_frame, flavour=flavour)}
        if options.markers:
            source_matched, target_matched = result.matched_points()
            messages[CORRESPONDENCES] = correspondence_markers(
                transform_points(source_matched, T), target_matched, result.inlier_mask,
                stamp_ns=target_stamp_ns, frame_id=target_frame, max_markers=options.max_markers, flavour=flavour)
        if options.aligned:
            messages[ALIGNED_POINTS] = encode_pointcloud2(
                transform_points(source_points, T), stamp_ns=target_stamp_ns, frame_id=target_frame, flavour=flavour)
        return messages

    def odometry_step(self, step: OdometryStep, points: np.ndarray, stamp_ns: int, frame_id: str) -> dict[str, Any]:
        """Messages of one odometry step: nothing for a rejection; odometry (+ /tf) for the first
        scan and a re-initialisation; plus pose, markers, aligned cloud for an accepted registration."""
        result = step.result
        if not (step.accepted or step.reinitialized):
            return {}
        messages: dict[str, Any] = {}
        twist = twist_covariance = None
        previous = self._previous_stamp_ns  # the reference scan's: the last accepted or re-initialising one
        if result is not None:
            self.pose_covariance = compose_pose_covariance(
                self.pose_covariance, step.pose @ invert_transform(result.transformation), result.covariance)
            messages.update(self.registration(result, points, stamp_ns, frame_id,
                                              stamp_ns if previous is None else previous))
            if previous is not None and stamp_ns > previous:
                twist, twist_covariance = twist_of(result.transformation, result.covariance, (stamp_ns - previous) * 1e-9)
        self._previous_stamp_ns = stamp_ns
        child = self.options.base_frame or frame_id
        messages[ODOMETRY] = odometry(
            step.pose, self.pose_covariance, stamp_ns=stamp_ns, frame_id=self.options.odom_frame,
            child_frame_id=child, twist=twist, twist_covariance=twist_covariance, flavour=self.flavour)
        if self.options.tf:
            messages[TF] = tf_message([transform_stamped(
                step.pose, stamp_ns=stamp_ns, frame_id=self.options.odom_frame, child_frame_id=child,
                flavour=self.flavour)], flavour=self.flavour)
        return messages

    def diagnostics(self, level: str, text: str, values: dict[str, object], stamp_ns: int,
                    hardware_id: str = "") -> Any:
        """/diagnostics message with one status for the input stamped ``stamp_ns``."""
        return diagnostic_array(DIAGNOSTIC_NAME, level, text, values, stamp_ns=stamp_ns, hardware_id=hardware_id,
                                flavour=self.flavour)
