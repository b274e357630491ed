"""The node's ``mode: localize``: every scan on ``points`` localised in a prior map
(:class:`dbenet_core.localization.Localizer`), the outputs of :mod:`dbenet_ros.localize_outputs`.

- At start-up (in the node's constructor) the map is read (``read_map``: a missing or damaged map
  stops the node with one line, exit status 2) and published once as a latched (transient local)
  PointCloud2 ``map_points``; its submaps are described or read from their cache by :meth:`load`
  on the node's worker thread, so the executor keeps spinning; until then a "loading map"
  diagnostic goes out every second, and scans wait in the latest-wins slot.
- ``/initialpose`` (geometry_msgs/PoseWithCovarianceStamped, the base's pose in ``map_frame`` as
  RViz sends it) is the prior of the next scan; one in another frame is refused with a warning.
- ``odom_topic`` (nav_msgs/Odometry of the odometry running beside the node), when set, gives
  map -> odom: the message nearest the scan's stamp within ``odom_tolerance`` s (none close
  enough: no /tf for that scan, and a WARN that says so); empty: odom is the base itself.

Frames and units as in :mod:`dbenet_ros.localize_outputs`; stamps in nanoseconds.
"""

from __future__ import annotations

import bisect
import dataclasses
import threading
import traceback
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from dbenet_core.errors import InputError
from dbenet_core.localization import Localizer, MapError, describe_submaps, read_map
from dbenet_ros.localize_outputs import MAP_POINTS, LocalizeOutputs, OdomPose
from dbenet_ros.params import NodeParameters, ParameterError
from dbenet_ros.sequential import ScanReport
from msg_tools.messages import rclpy_message_class, stamp_ns_of
from msg_tools.poses import pose_msg_to_matrix

INITIAL_POSE = "/initialpose"
LOADING_PERIOD_S = 1.0
ODOM_HISTORY = 1000  # odometry messages kept: 10 s at 100 Hz


class OdomBuffer:
    """The latest odometry poses T_odom_base by stamp (thread-safe), looked up by the nearest stamp."""

    def __init__(self, tolerance_s: float, size: int = ODOM_HISTORY) -> None:
        self.tolerance_ns = round(tolerance_s * 1e9)
        self._lock = threading.Lock()
        self._entries: deque[tuple[int, np.ndarray, str]] = deque(maxlen=size)

    def add(self, stamp_ns: int, T_odom_base: np.ndarray, frame: str) -> None:
        """Keep one odometry pose in stamp order (one older than the newest is inserted in place),
        forgetting the oldest when ``size`` are kept."""
        with self._lock:
            if len(self._entries) == self._entries.maxlen:
                self._entries.popleft()
            stamps = [entry[0] for entry in self._entries]
            self._entries.insert(bisect.bisect(stamps, stamp_ns), (stamp_ns, T_odom_base, frame))

    def at(self, stamp_ns: int, default_frame: str) -> OdomPose:
        """The pose nearest ``stamp_ns`` within the tolerance, else one without a pose saying why."""
        with self._lock:
            entries = list(self._entries)
        if not entries:
            return OdomPose(None, default_frame, "no odometry message received yet")
        nearest = min(entries, key=lambda entry: abs(entry[0] - stamp_ns))
        gap_s = abs(nearest[0] - stamp_ns) * 1e-9
        if abs(nearest[0] - stamp_ns) > self.tolerance_ns:
            return OdomPose(None, nearest[2], f"the nearest odometry message is {gap_s:.3f} s from the scan "
                                              f"(odom_tolerance {self.tolerance_ns * 1e-9:g} s)")
        return OdomPose(nearest[1], nearest[2])


class LocalizeMode:
    """The localize mode of ``node`` with its ``parameters``; ``outputs`` builds the messages and
    ``publish`` sends {topic: message} through the node's publishers."""

    def __init__(self, node: Node, parameters: NodeParameters, outputs: LocalizeOutputs,
                 publish: Callable[[dict[str, Any]], None]) -> None:
        settings, options = parameters.node, parameters.outputs
        if not settings.map_path:
            raise ParameterError("parameter 'map_path' is empty: mode 'localize' needs a map folder of "
                                 "'dbenet map' (or its map.pcd)")
        self.node, self.parameters, self.outputs, self._publish = node, parameters, outputs, publish
        self.prior_map = read_map(settings.map_path)
        if self.prior_map.trajectory is None:
            raise MapError(f"{self.prior_map.path}: no trajectory_tum.txt beside it, so the map cannot be cut into "
                           "submaps (a map folder of 'dbenet map' has one)")
        if self.prior_map.frame != options.map_frame:
            node.get_logger().warning(
                f"the map was built in frame {self.prior_map.frame!r} (map.json) and is published as "
                f"{options.map_frame!r} (parameter map_frame): the same coordinates under another name")
        self.localizer: Localizer | None = None
        self.failure: str | None = None
        self._initial_pose: np.ndarray | None = None
        self._lock = threading.Lock()
        latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._map_publisher = node.create_publisher(rclpy_message_class("sensor_msgs/msg/PointCloud2"), MAP_POINTS,
                                                    latched)
        self._map_publisher.publish(outputs.map_cloud(self.prior_map.points, self._now_ns()))
        pose_type = rclpy_message_class("geometry_msgs/msg/PoseWithCovarianceStamped")
        self._subscriptions = [node.create_subscription(pose_type, INITIAL_POSE, self._offer_initial_pose, 10)]
        self.odom = OdomBuffer(settings.odom_tolerance) if settings.odom_topic else None
        if self.odom is not None:
            self._subscriptions.append(node.create_subscription(
                rclpy_message_class("nav_msgs/msg/Odometry"), settings.odom_topic, self._offer_odometry, 50))
        self._loading_timer = node.create_timer(LOADING_PERIOD_S, self._report_loading,
                                                clock=Clock(clock_type=ClockType.STEADY_TIME))
        node.get_logger().info(f"map {self.prior_map.path}: {len(self.prior_map.points)} points, frame "
                               f"{self.prior_map.frame!r}; describing its submaps (or reading their cache)")

    def _now_ns(self) -> int:
        return self.node.get_clock().now().nanoseconds

    def _report_loading(self) -> None:
        if self.localizer is not None or self.failure is not None:
            return
        self._publish({"/diagnostics": self.outputs.loading(
            f"describing the submaps of {self.prior_map.path}", self._now_ns(), self.node.get_fully_qualified_name())})

    def load(self) -> bool:
        """Describe the map's submaps (or read their cache) and make the Localizer; on the worker
        thread. False (``failure`` says why; the node then exits) when the map cannot be described."""
        parameters = self.parameters
        try:
            described = describe_submaps(self.prior_map, parameters.registration)
            localize = dataclasses.replace(parameters.localize, check_asynchronous=True)  # tracking never waits
            self.localizer = Localizer(self.prior_map, described, parameters.registration, localize, parameters.odometry)
        except InputError as err:  # the map cannot be described: the node cannot work
            self.failure = str(err)
            return False
        except Exception as err:  # noqa: BLE001 - a bug: the node must exit, not wait for ever without a localizer
            self.node.get_logger().error(f"the map could not be loaded: {err}\n{traceback.format_exc()}")
            self.failure = f"the map could not be loaded: {type(err).__name__}: {err}"
            return False
        self.node.get_logger().info(
            f"{len(described.submaps)} submaps {'read from the cache' if described.cache_hit else 'described'} in "
            f"{described.seconds:.1f} s; localising")
        return True

    def _offer_initial_pose(self, msg: Any) -> None:
        """Keep an /initialpose in the map frame as the next scan's prior; refuse others with a warning."""
        map_frame = self.parameters.outputs.map_frame
        if msg.header.frame_id != map_frame:
            self.node.get_logger().warning(f"{INITIAL_POSE} in frame {msg.header.frame_id!r} refused: expected the "
                                           f"map frame {map_frame!r}")
            return
        try:
            T_map_base = pose_msg_to_matrix(msg.pose.pose)
        except ValueError as err:  # the InputError family: a zero or non-finite quaternion
            self.node.get_logger().warning(f"{INITIAL_POSE} refused: {err}")
            return
        with self._lock:
            self._initial_pose = T_map_base @ self.parameters.outputs.T_base_sensor
        self.node.get_logger().info(f"{INITIAL_POSE} received: the prior of the next scan")

    def _offer_odometry(self, msg: Any) -> None:
        try:
            self.odom.add(stamp_ns_of(msg.header), pose_msg_to_matrix(msg.pose.pose), msg.header.frame_id)
        except ValueError as err:
            self.node.get_logger().warning(f"odometry message refused: {err}", throttle_duration_sec=5.0)

    def process(self, points: np.ndarray, stamp_ns: int, frame_id: str) -> ScanReport:
        """Localise one scan (``[N, 3]`` metres, sensor frame ``frame_id``) with the pending
        /initialpose, if any; the InputError family on an unusable cloud (the prior is kept)."""
        with self._lock:
            initial_pose = self._initial_pose
        step = self.localizer.step(points, stamp_ns * 1e-9, initial_pose)
        if initial_pose is not None:
            with self._lock:
                if self._initial_pose is initial_pose:  # not replaced by a newer one meanwhile
                    self._initial_pose = None
        odom = None if self.odom is None else self.odom.at(stamp_ns, self.parameters.outputs.odom_frame)
        report = self.outputs.step(step, stamp_ns, frame_id, odom)
        if initial_pose is not None:
            report.values["initial_pose"] = "used"
        return report

    def close(self) -> None:
        """Stop the /initialpose and odometry subscriptions, the loading timer and the Localizer's
        check worker (after the worker thread has ended)."""
        for subscription in self._subscriptions:
            self.node.destroy_subscription(subscription)
        self.node.destroy_timer(self._loading_timer)
        if self.localizer is not None:
            self.localizer.close()
