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
- ``localize``: subscribes ``points`` (and ``/initialpose``, optionally ``odom_topic``), localises
  each scan in the prior map at ``map_path`` (:mod:`dbenet_ros.localize_node`) and publishes
  ``pose`` (T_map_base), ``map`` -> ``odom`` on ``/tf``, the latched ``map_points`` and ``/diagnostics``.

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
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

import numpy as np
import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from dbenet_core.descriptors import set_torch_threads
from dbenet_core.errors import InputError
from dbenet_core.features import warm_up
from dbenet_core.odometry import Odometry
from dbenet_core.registration import register
from dbenet_ros.inputs import InputSubscription, LatestSlot, Scan
from dbenet_ros.localize_node import LocalizeMode
from dbenet_ros.localize_outputs import LocalizeOutputs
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
from dbenet_ros.node_parameters import declare_parameters
from dbenet_ros.qos import use_large_data_profile
from dbenet_ros.sequential import SequentialStep
from msg_tools.messages import rclpy_message_class
from msg_tools.pairing import ApproxTimePairer
from msg_tools.pointcloud2 import decode_pointcloud2

NODE_NAME = "dbenet_register"
OUTPUT_DEPTH = 10
TF_DEPTH = 100
SPIN_PERIOD_S = 0.1
SHUTDOWN_LOG_PERIOD_S = 5.0


class InputRejected(InputError):
    """A message the node refuses before registration (e.g. more points than ``max_input_points``)."""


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
        mode = self.settings.mode
        if mode == "sequential":
            topics[ODOMETRY] = "nav_msgs/msg/Odometry"
        if mode == "localize":
            topics = {POSE: topics[POSE], DIAGNOSTICS: topics[DIAGNOSTICS]}
        publish_tf = options.tf and mode in ("sequential", "localize")
        if publish_tf:
            try:
                rclpy_message_class("tf2_msgs/msg/TFMessage")
                topics[TF] = "tf2_msgs/msg/TFMessage"
            except ImportError:
                publish_tf = False
                self.get_logger().warning(
                    "publish_tf is true but tf2_msgs is not importable (not on PyPI); /tf is not published, "
                    "the odometry (localize: the pose) topic carries the same transform"
                )
        self._output_publishers = {
            topic: self.create_publisher(rclpy_message_class(msgtype), topic, TF_DEPTH if topic == TF else OUTPUT_DEPTH)
            for topic, msgtype in topics.items()
        }
        builder = LocalizeOutputs if mode == "localize" else OutputBuilder
        self._outputs = builder(dataclasses.replace(options, tf=publish_tf))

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
        if settings.mode == "localize":
            self._localize = LocalizeMode(self, self.parameters, self._outputs, self._publish)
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
        if self.settings.mode == "localize":
            self._localize.close()

    @property
    def fatal_error(self) -> str | None:
        """Why the node cannot work (the localize mode's map could not be described), or None."""
        return self._localize.failure if self.settings.mode == "localize" else None

    def destroy_node(self) -> None:
        """:meth:`stop`, then destroy the node: never while the worker may still publish."""
        self.stop()
        super().destroy_node()

    def _run(self) -> None:
        if self.settings.mode == "localize" and not self._localize.load():
            return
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
        if self.settings.mode == "localize":
            report = self._localize.process(points, scan.stamp_ns, scan.frame_id)
        else:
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
        while not stop.is_set() and node.fatal_error is None:
            executor.spin_once(timeout_sec=SPIN_PERIOD_S)
    except ExternalShutdownException:
        pass
    finally:
        executor.remove_node(node)
        node.destroy_node()
        if node.fatal_error is not None:
            logger.fatal(f"cannot start: {node.fatal_error} (see docs/ROS.md)")
        logger.info("stopped")
        rclpy.try_shutdown()
        for number, handler in handlers.items():
            signal.signal(number, handler)
    return 2 if node.fatal_error is not None else 0


if __name__ == "__main__":
    sys.exit(main())
