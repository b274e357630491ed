"""The node's input side: PointCloud2 subscriptions that follow their publishers' reliability, the
latest-wins slot between the callbacks and the worker thread, and the :class:`Scan` it carries."""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from dbenet_ros.qos import reliability_of_publishers
from msg_tools.messages import rclpy_message_class, stamp_ns_of

QOS_CHECK_PERIOD_S = 1.0

T = TypeVar("T")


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
