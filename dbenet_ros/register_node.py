"""``dbenet_register``: the ROS 2 registration node (sequential odometry or pair registration).

Modes (parameter ``mode``):

- ``sequential``: subscribes ``points``; registers each scan to the previous accepted scan through
  :class:`dbenet_core.odometry.Odometry` and publishes ``odometry`` (T_odom_base: the sensor's
  motion moved to ``base_frame`` through the extrinsic ``base_to_sensor``, see
  :mod:`dbenet_ros.outputs`),
  ``pose`` (T_target_source of the last registration, in the previous scan's frame),
  ``correspondences``, optional ``aligned_points``, ``/diagnostics`` and ``/tf``.
- ``pair``: subscribes ``source_points`` and ``target_points``, pairs them by header stamp within
  ``pair_slop`` and publishes ``pose`` (T_target_source in the target frame, source stamp; there is
  no prior, so the jump gates do not apply),
  ``correspondences``, optional ``aligned_points`` and ``/diagnostics``.

Callbacks only store the newest message in a latest-wins slot; a worker thread registers it, so
no backlog builds up and overwritten messages are counted as dropped. Torch's thread count is set
once, at start-up, before the worker starts; shutting down (SIGINT / SIGTERM) goes in order: stop
accepting messages, wait for the worker to publish the frame in progress, then destroy the node.
Every output stamp is the input header stamp (wall time is only used for latency figures), so
``use_sim_time`` and bag replays behave. A registration that fails a gate is never published as a pose; a message that
cannot be used (empty, non-finite, missing fields, too large) yields a diagnostic and no pose.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, MutableMapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, TypeVar

import numpy as np
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from dbenet_core.errors import InputError
from dbenet_core.features import set_torch_threads
from dbenet_core.odometry import Odometry
from dbenet_core.registration import register, warm_up
from dbenet_ros.outputs import (
    ALIGNED_POINTS,
    CORRESPONDENCES,
    DIAGNOSTICS,
    ODOMETRY,
    POSE,
    TF,
    OutputBuilder,
    result_values,
)
from dbenet_ros.params import declare_parameters
from dbenet_ros.sequential import SequentialStep
from msg_tools.messages import rclpy_message_class, stamp_ns_of
from msg_tools.pairing import ApproxTimePairer
from msg_tools.pointcloud2 import decode_pointcloud2

NODE_NAME = "dbenet_register"
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
PROFILE_FILE = "fastdds_large_data.xml"
QOS_CHECK_PERIOD_S = 1.0
OUTPUT_DEPTH = 10
TF_DEPTH = 100
SPIN_PERIOD_S = 0.1
SHUTDOWN_LOG_PERIOD_S = 5.0

T = TypeVar("T")


class InputRejected(InputError):
    """A message the node refuses before registration (e.g. more points than ``max_input_points``)."""


def large_data_profile() -> Path:
    """Path of ``config/fastdds_large_data.xml``: the installed share folder, else the source tree."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

        installed = Path(get_package_share_directory("dbenet_ros")) / "config" / PROFILE_FILE
        if installed.is_file():
            return installed
    except (ImportError, OSError, PackageNotFoundError, ValueError):
        pass
    return Path(__file__).resolve().parents[1] / "config" / PROFILE_FILE


def use_large_data_profile(environ: MutableMapping[str, str] = os.environ) -> Path | None:
    """Point Fast DDS at the large-data profile unless the user chose a profile file already.

    Must run before ``rclpy.init``. Returns the profile set, or None when the user's setting is
    kept (or the file is missing).
    """
    if any(environ.get(name) for name in PROFILE_VARIABLES):
        return None
    profile = large_data_profile()
    if not profile.is_file():
        return None
    for name in PROFILE_VARIABLES:
        environ[name] = str(profile)
    return profile


class LatestSlot(Generic[T]):
    """A one-item mailbox between callbacks and the worker: ``put`` never blocks and replaces an
    item the worker has not taken yet (counted in ``dropped``)."""

    def __init__(self) -> None:
        self._condition = threading.Condition()
        self._item: T | None = None
        self._closed = False
        self.dropped = 0

    def put(self, item: T) -> None:
        """Hold ``item``, replacing (and counting as dropped) an item not taken yet; ignored once closed."""
        with self._condition:
            if self._closed:
                return
            if self._item is not None:
                self.dropped += 1
            self._item = item
            self._condition.notify()

    def take(self) -> T | None:
        """The newest item, waiting for one; None once the slot is closed."""
        with self._condition:
            while self._item is None and not self._closed:
                self._condition.wait()
            item, self._item = self._item, None
            return item

    def close(self) -> None:
        """Close the slot: an item not taken yet is dropped (and counted), :meth:`take` returns None."""
        with self._condition:
            self._closed = True
            if self._item is not None:
                self.dropped += 1
            self._item = None
            self._condition.notify_all()


@dataclass
class Scan:
    """One input message, the wall time it arrived (seconds, for latency only) and, once decoded,
    its points ``[N, 3]`` (metres, message frame) and per-point times (seconds) when it has them."""

    msg: Any
    received_at: float
    points: np.ndarray | None = None
    times: np.ndarray | None = None

    @property
    def stamp_ns(self) -> int:
        """The message's header stamp (ns)."""
        return stamp_ns_of(self.msg.header)

    @property
    def frame_id(self) -> str:
        """The message's header frame_id."""
        return self.msg.header.frame_id


def reliability_of_publishers(node: Node, topic: str) -> ReliabilityPolicy | None:
    """Reliability to subscribe ``topic`` with so that every current publisher matches (as rosbag2 does):
    RELIABLE when all offer reliable, BEST_EFFORT when any offers best effort, None without publishers."""
    infos = node.get_publishers_info_by_topic(node.resolve_topic_name(topic))
    if not infos:
        return None
    if all(info.qos_profile.reliability == ReliabilityPolicy.RELIABLE for info in infos):
        return ReliabilityPolicy.RELIABLE
    return ReliabilityPolicy.BEST_EFFORT


class InputSubscription:
    """A PointCloud2 subscription with keep-last ``depth`` and the configured reliability.

    With ``auto`` it starts reliable and, every second of steady (wall) time, re-subscribes when the
    publishers' QoS calls for another reliability (a reliable reader never matches a best-effort
    writer). The timer is on a steady clock so that it also runs with ``use_sim_time`` before any /clock.
    """

    def __init__(self, node: Node, topic: str, callback: Callable[[Any], None], reliability: str, depth: int) -> None:
        self._node, self._topic, self._callback, self._depth = node, topic, callback, depth
        self._auto = reliability == "auto"
        initial = ReliabilityPolicy.BEST_EFFORT if reliability == "best_effort" else ReliabilityPolicy.RELIABLE
        self.reliability = initial
        self._subscription = self._subscribe(initial)
        self._timer = None
        if self._auto:
            self._timer = node.create_timer(QOS_CHECK_PERIOD_S, self.follow_publishers,
                                            clock=Clock(clock_type=ClockType.STEADY_TIME))

    def close(self) -> None:
        """Stop receiving: destroy the subscription (and the QoS check timer)."""
        if self._timer is not None:
            self._node.destroy_timer(self._timer)
        self._node.destroy_subscription(self._subscription)

    def _subscribe(self, reliability: ReliabilityPolicy) -> Any:
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self._depth, reliability=reliability)
        pointcloud2 = rclpy_message_class("sensor_msgs/msg/PointCloud2")
        return self._node.create_subscription(pointcloud2, self._topic, self._callback, qos)

    def follow_publishers(self) -> None:
        """Re-subscribe when the publishers' reliability differs from the subscription's."""
        wanted = reliability_of_publishers(self._node, self._topic)
        if wanted is None or wanted == self.reliability:
            return
        self._node.destroy_subscription(self._subscription)
        self._subscription = self._subscribe(wanted)
        self.reliability = wanted
        self._node.get_logger().info(f"{self._topic}: following the publishers, now {wanted.name.lower()}")


class RegisterNode(Node):
    """The ``dbenet_register`` node; ``node_kwargs`` go to :class:`rclpy.node.Node` (context,
    parameter_overrides, namespace, cli_args ...)."""

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        self.parameters = declare_parameters(self)
        self.settings, self.config = self.parameters.node, self.parameters.registration
        # Process-wide and per thread once used: set before the worker thread makes its first torch call.
        set_torch_threads(self.config.descriptor.threads)
        # before the inputs exist: the first scan does not pay the first description's costs
        self.get_logger().info(f"descriptor warmed up in {warm_up(self.config):.2f} s")
        self._slot: LatestSlot[tuple[Scan, Scan | None]] = LatestSlot()
        self._processed = 0
        self._messages_received = 0
        self._frame_warning_given = False
        self._create_publishers()
        self._inputs = self._create_inputs()
        self._worker = threading.Thread(target=self._run, name="dbenet_register_worker", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"mode {self.settings.mode}, preset {self.parameters.preset}, descriptor {self.config.descriptor.name}, "
            f"voxel {self.config.voxel_size} m, input QoS {self.settings.qos_reliability} depth {self.settings.qos_depth}"
            + (", no jump gates (pair mode has no prior)" if self.settings.mode == "pair" else "")
        )

    @property
    def frames_received(self) -> int:
        """Input messages received (in pair mode both topics together, as ``frames_dropped``)."""
        return self._messages_received

    @property
    def frames_dropped(self) -> int:
        """Messages overwritten before the worker took them, plus messages the stamp pairing dropped."""
        return self._slot.dropped + (self._pairer.dropped if self.settings.mode == "pair" else 0)

    def _create_publishers(self) -> None:
        options = self.parameters.outputs
        topics = {POSE: "geometry_msgs/msg/PoseWithCovarianceStamped", DIAGNOSTICS: "diagnostic_msgs/msg/DiagnosticArray"}
        if options.markers:
            topics[CORRESPONDENCES] = "visualization_msgs/msg/MarkerArray"
        if options.aligned:
            topics[ALIGNED_POINTS] = "sensor_msgs/msg/PointCloud2"
        if self.settings.mode == "sequential":
            topics[ODOMETRY] = "nav_msgs/msg/Odometry"
        publish_tf = options.tf and self.settings.mode == "sequential"
        if publish_tf:
            try:
                rclpy_message_class("tf2_msgs/msg/TFMessage")
                topics[TF] = "tf2_msgs/msg/TFMessage"
            except ImportError:
                publish_tf = False
                self.get_logger().warning(
                    "publish_tf is true but tf2_msgs is not importable (not on PyPI); /tf is not published, "
                    "the odometry topic carries the same transform"
                )
        self._output_publishers = {
            topic: self.create_publisher(rclpy_message_class(msgtype), topic, TF_DEPTH if topic == TF else OUTPUT_DEPTH)
            for topic, msgtype in topics.items()
        }
        self._outputs = OutputBuilder(dataclasses.replace(options, tf=publish_tf))

    def _publish(self, messages: dict[str, Any]) -> None:
        for topic, msg in messages.items():
            self._output_publishers[topic].publish(msg)

    def _create_inputs(self) -> list[InputSubscription]:
        settings = self.settings

        def subscribe(topic: str, callback: Callable[[Any], None]) -> InputSubscription:
            return InputSubscription(self, topic, callback, settings.qos_reliability, settings.qos_depth)

        if settings.mode == "sequential":
            self._sequential = SequentialStep(Odometry(self.config, self.parameters.odometry, asynchronous=True),
                                              self._outputs)
            return [subscribe("points", self._offer_scan)]
        self._pairer = ApproxTimePairer(settings.pair_slop)
        return [
            subscribe("source_points", lambda msg: self._offer_pair(self._pairer.push_source, msg)),
            subscribe("target_points", lambda msg: self._offer_pair(self._pairer.push_target, msg)),
        ]

    def _offer_scan(self, msg: Any) -> None:
        self._messages_received += 1
        self._slot.put((Scan(msg, time.monotonic()), None))

    def _offer_pair(self, push: Callable[[int, Scan], tuple[Scan, Scan] | None], msg: Any) -> None:
        self._messages_received += 1
        scan = Scan(msg, time.monotonic())
        pair = push(scan.stamp_ns, scan)
        if pair is not None:
            self._slot.put(pair)

    def stop(self) -> None:
        """Stop in order: stop accepting messages (inputs destroyed, a message not taken yet
        dropped), then wait until the worker has published the frame in progress and ended."""
        for subscription in self._inputs:
            subscription.close()
        self._inputs = []
        self._slot.close()
        self._worker.join(timeout=SHUTDOWN_LOG_PERIOD_S)
        while self._worker.is_alive():
            self.get_logger().info("shutting down: waiting for the frame in progress")
            self._worker.join(timeout=SHUTDOWN_LOG_PERIOD_S)
        if self.settings.mode == "sequential":
            self._sequential.close()

    def destroy_node(self) -> None:
        """:meth:`stop`, then destroy the node: never while the worker may still publish."""
        self.stop()
        super().destroy_node()

    def _run(self) -> None:
        while (job := self._slot.take()) is not None:
            scan, target = job
            self._processed += 1
            try:
                if target is None:
                    self._process_scan(scan)
                else:
                    self._process_pair(scan, target)
                continue
            except InputError as err:
                text = f"input refused: {err}"
            except Exception as err:  # noqa: BLE001 - one frame's failure must not stop the node
                self.get_logger().error(f"registration failed: {err}\n{traceback.format_exc()}")
                text = f"registration failed: {type(err).__name__}: {err}"
            try:
                self._report(scan, "ERROR", text, {})
            except Exception as err:  # noqa: BLE001 - the worker must survive a failing publisher too
                self.get_logger().error(f"stamp {scan.stamp_ns}: {text}; its diagnostic was not published: "
                                        f"{type(err).__name__}: {err}")

    def _points_of(self, scan: Scan) -> np.ndarray:
        """Decoded points of ``scan``; messages over ``max_input_points`` are refused before decoding."""
        msg = scan.msg
        num_points = int(msg.width) * int(msg.height)
        if num_points > self.settings.max_input_points:
            raise InputRejected(
                f"{num_points} points in the message, more than max_input_points={self.settings.max_input_points}"
            )
        cloud = decode_pointcloud2(msg)
        scan.points, scan.times = cloud.xyz, cloud.time
        return scan.points

    def _warn_on_frame_mismatch(self, frame_id: str) -> None:
        """Warn once when ``base_frame`` names another frame than the clouds' and no extrinsic is set."""
        options = self.parameters.outputs
        base_frame = options.base_frame
        identity = not any(options.base_to_sensor)
        if base_frame and base_frame != frame_id and identity and not self._frame_warning_given:
            self._frame_warning_given = True
            self.get_logger().warning(
                f"base_frame {base_frame!r} differs from the clouds' frame_id {frame_id!r} but base_to_sensor is "
                f"the identity: the odometry treats {frame_id!r} as sitting at the origin of {base_frame!r}")

    def _process_scan(self, scan: Scan) -> None:
        self._warn_on_frame_mismatch(scan.frame_id)
        points = self._points_of(scan)
        report = self._sequential.process(points, scan.stamp_ns, scan.frame_id, scan.times)
        self._publish(report.messages)
        self._report(scan, report.level, report.text, report.values)

    def _process_pair(self, source: Scan, target: Scan) -> None:
        result = register(self._points_of(source), self._points_of(target), self.config)
        values = {**result_values(result), "target_stamp_ns": target.stamp_ns}
        if result.accepted:
            self._publish(self._outputs.registration(
                result, source.points, source.stamp_ns, target.frame_id, target.stamp_ns))
            self._report(source, "OK", "accepted", values)
        else:
            self._report(source, "WARN", f"rejected ({result.reason})", values)

    def _report(self, scan: Scan, level: str, text: str, values: dict[str, object]) -> None:
        counters = {
            "frames_received": self.frames_received,
            "frames_processed": self._processed,
            "frames_dropped": self.frames_dropped,
            "latency_ms": 1000.0 * (time.monotonic() - scan.received_at),
            "stamp_ns": scan.stamp_ns,
        }
        self._publish({DIAGNOSTICS: self._outputs.diagnostics(
            level, text, {**values, **counters}, scan.stamp_ns, self.get_fully_qualified_name())})
        if level != "OK":
            self.get_logger().warning(f"stamp {scan.stamp_ns}: {text}")


def stop_on_signals(stop: threading.Event) -> dict[int, Any]:
    """Set ``stop`` on the first SIGINT / SIGTERM; a second one acts as if no handler were set
    (KeyboardInterrupt / termination), for a shutdown that hangs. Returns the handlers replaced."""
    previous = {number: signal.getsignal(number) for number in (signal.SIGINT, signal.SIGTERM)}

    def request_stop(number: int, frame: Any) -> None:
        stop.set()
        for restored, handler in previous.items():
            signal.signal(restored, handler)

    for number in previous:
        signal.signal(number, request_stop)
    return previous


def main(args: list[str] | None = None) -> int:
    """Run ``dbenet_register`` until SIGINT / SIGTERM; ROS arguments via ``--ros-args``.

    rclpy's own signal handlers are off: they shut the context down at once, under a worker that is
    still publishing. Here a signal only ends the spinning; the node then stops in order
    (:meth:`RegisterNode.destroy_node`) before the context is shut down.
    """
    profile = use_large_data_profile()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    logger = rclpy.logging.get_logger(NODE_NAME)
    try:
        node = RegisterNode()
    except (InputError, ParameterException) as err:
        logger.fatal(f"cannot start: {err} (see docs/ROS.md; descriptor:=fpfh needs no weights)")
        rclpy.try_shutdown()
        return 2
    if profile is not None:
        logger.info(f"Fast DDS profile for large data: {profile}")
    stop = threading.Event()
    handlers = stop_on_signals(stop)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        while not stop.is_set():
            executor.spin_once(timeout_sec=SPIN_PERIOD_S)
    except ExternalShutdownException:
        pass
    finally:
        executor.remove_node(node)
        node.destroy_node()
        logger.info("stopped")
        rclpy.try_shutdown()
        for number, handler in handlers.items():
            signal.signal(number, handler)
    return 0


if __name__ == "__main__":
    sys.exit(main())
