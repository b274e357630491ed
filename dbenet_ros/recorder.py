"""Recording live topics in-process: a subscriber that keeps every message, and a background spinner.

Used by the demo (to record the node's odometry) and by the tests (to watch every output).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable, Mapping
from types import TracebackType
from typing import Any

from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy

from msg_tools.messages import rclpy_message_class

POLL_PERIOD_S = 0.02


class TopicRecorder:
    """Subscribes ``node`` to ``topics`` (name -> "pkg/msg/Type") with a reliable, deep QoS and
    keeps every message received, in arrival order (thread-safe)."""

    def __init__(self, node: Node, topics: Mapping[str, str], depth: int = 200) -> None:
        self._lock = threading.Lock()
        self._messages: dict[str, list[Any]] = {topic: [] for topic in topics}
        qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
        self.subscriptions = [
            node.create_subscription(rclpy_message_class(msgtype), topic, self._keeper(topic), qos)
            for topic, msgtype in topics.items()
        ]

    def _keeper(self, topic: str) -> Callable[[Any], None]:
        def keep(msg: Any) -> None:
            with self._lock:
                self._messages[topic].append(msg)

        return keep

    def messages(self, topic: str) -> list[Any]:
        """A copy of the messages received on ``topic`` so far."""
        with self._lock:
            return list(self._messages[topic])

    def clear(self) -> None:
        """Forget every message received so far."""
        with self._lock:
            for kept in self._messages.values():
                kept.clear()


def wait_until(condition: Callable[[], bool], timeout_s: float) -> bool:
    """Poll ``condition`` until it holds or ``timeout_s`` seconds pass; returns its last value."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return condition()
        time.sleep(POLL_PERIOD_S)
    return True


class BackgroundSpinner:
    """Spins ``nodes`` with a multi-threaded executor in a daemon thread while in the ``with`` block."""

    def __init__(self, nodes: Iterable[Node], context: Any = None) -> None:
        self._executor = MultiThreadedExecutor(num_threads=2, context=context)
        for node in nodes:
            self._executor.add_node(node)
        self._thread = threading.Thread(target=self._executor.spin, name="dbenet_spinner", daemon=True)

    def __enter__(self) -> BackgroundSpinner:
        self._thread.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc_val: BaseException | None, exc_tb: TracebackType | None
    ) -> None:
        self._executor.shutdown(timeout_sec=5.0)
        self._thread.join(timeout=5.0)
