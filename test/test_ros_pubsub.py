"""rclpy with the Fast DDS middleware from the wheels initialises and exchanges a message."""

from __future__ import annotations

import os
import time

import pytest

os.environ.setdefault("ROS_DOMAIN_ID", "41")

import rclpy  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from std_msgs.msg import String  # noqa: E402


def test_publisher_and_subscriber_exchange_a_message() -> None:
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node("dbenet_pubsub_test", context=context)
        received: list[str] = []
        node.create_subscription(String, "dbenet_pubsub_test", lambda m: received.append(m.data), 10)
        pub = node.create_publisher(String, "dbenet_pubsub_test", 10)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        deadline = time.monotonic() + 10.0
        while not received and time.monotonic() < deadline:
            pub.publish(String(data="hello dbenet"))
            executor.spin_once(timeout_sec=0.1)
        assert received and received[0] == "hello dbenet"
        executor.shutdown()
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)

pytestmark = pytest.mark.ros  # rclpy over DDS or a colcon build: `pytest -m "not ros"` leaves these out
