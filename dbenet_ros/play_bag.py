"""``play_bag``: publish a bag's PointCloud2 topics (and /clock) live through rclpy, without ros2cli.

Reads a rosbag2 (sqlite3 / mcap) or ROS 1 bag with :mod:`msg_tools.bags`, converts each cloud to an
rclpy message with the msg_tools codec (every field is kept, rows with non-finite x/y/z are
dropped, so organised clouds arrive unorganised) and publishes it at the pace of its header stamps
divided by ``--rate``. With ``--clock`` each cloud is preceded by a rosgraph_msgs/Clock holding its
stamp, so nodes with ``use_sim_time`` follow the bag.

With ``--paced-by TOPIC`` the player waits, after each cloud, for one message on TOPIC (for
example the node's ``/diagnostics``, one per processed scan) before the next, up to
``--pace-timeout`` seconds: a consumer slower than the bag then drops nothing (offline evaluation
through the live node); the stamps, and so ``/clock``, are unchanged.

    play_bag BAG [--rate R] [--topic T ...] [--remap T:=NEW ...] [--clock] [--wait-for-subscribers S]
             [--paced-by TOPIC [--pace-timeout S]]
"""

from __future__ import annotations

import argparse
import heapq
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args
from tqdm import tqdm

from dbenet_core.errors import InputError, report_input_error
from dbenet_ros.recorder import wait_until
from msg_tools.bags import (
    BagCloud,
    BagError,
    MalformedCloud,
    ReadReport,
    count_messages,
    iter_pointclouds,
    pointcloud_topics,
)
from msg_tools.messages import make_time, rclpy_message_class
from msg_tools.pointcloud2 import POSITION_NAMES, encode_pointcloud2

NODE_NAME = "dbenet_play_bag"
CLOCK_TOPIC = "/clock"


class PlayBagError(InputError):
    """A play option that cannot be used (rate, remap, a --paced-by topic without publisher)."""


@dataclass
class PlayOptions:
    """How to play: speed factor, topics (None: every PointCloud2 topic), renames, /clock, QoS, and
    how long to wait for subscribers before the first message and after the last (seconds)."""

    rate: float = 1.0
    topics: list[str] | None = None
    remaps: dict[str, str] = field(default_factory=dict)
    clock: bool = False
    best_effort: bool = False
    wait_for_subscribers_s: float = 0.0
    linger_s: float = 1.0
    paced_by: str | None = None
    pace_timeout_s: float = 60.0


class Pacer:
    """Counts the messages arriving on a topic (type looked up in the graph) with its own executor."""

    def __init__(self, node: Node, topic: str, timeout_s: float) -> None:
        self._executor = SingleThreadedExecutor(context=node.context)
        self._executor.add_node(node)
        self._timeout_s = timeout_s
        self.count = 0
        msgtype = self._wait_for(lambda: dict(node.get_topic_names_and_types()).get(topic), timeout_s)
        if not msgtype:
            raise PlayBagError(f"--paced-by topic {topic} has no publisher after {timeout_s} s")
        node.create_subscription(rclpy_message_class(msgtype[0]), topic, self._count, QoSProfile(depth=100))

    def _count(self, _msg: Any) -> None:
        self.count += 1

    def _wait_for(self, condition: Any, timeout_s: float) -> Any:
        deadline = time.monotonic() + timeout_s
        while not (value := condition()) and time.monotonic() < deadline:
            self._executor.spin_once(timeout_sec=0.05)
        return value

    def wait_for_messages(self, count: int) -> bool:
        """Spin until ``count`` messages arrived in all (or the timeout passed); True when they did."""
        return bool(self._wait_for(lambda: self.count >= count, self._timeout_s))


def parse_remaps(remaps: Sequence[str]) -> dict[str, str]:
    """``["T:=NEW", ...]`` -> {T: NEW}; :class:`PlayBagError` naming a malformed entry."""
    pairs = {}
    for remap in remaps:
        old, separator, new = remap.partition(":=")
        if not separator or not old or not new:
            raise PlayBagError(f"remap {remap!r} is not of the form TOPIC:=NEW_TOPIC")
        pairs[old] = new
    return pairs


def rclpy_cloud(cloud: BagCloud) -> Any:
    """The rclpy PointCloud2 of a decoded bag cloud: same stamp, frame and fields (x, y, z first)."""
    fields = cloud.cloud.fields
    extra = {name: fields[name] for name in fields.dtype.names if name not in POSITION_NAMES}
    return encode_pointcloud2(cloud.cloud.xyz, stamp_ns=cloud.stamp_ns, frame_id=cloud.frame_id, extra_fields=extra)


def bag_clouds(bag: Path, topics: Sequence[str], report: ReadReport | None = None) -> Iterator[BagCloud | MalformedCloud]:
    """Clouds of ``topics`` merged in header-stamp order; a cloud that does not decode comes as a
    :class:`MalformedCloud` so that playback can skip it and go on; what a damaged bag lost goes to ``report``."""
    streams = [iter_pointclouds(bag, topic, on_error="report", report=report) for topic in topics]
    return heapq.merge(*streams, key=lambda cloud: cloud.stamp_ns)


def play(bag: Path | str, node: Node, options: PlayOptions) -> int:
    """Publish the bag's clouds on ``node`` paced by their header stamps / ``options.rate``; returns
    the number of clouds published. A cloud that does not decode is skipped with a warning; a damaged
    bag is played as far as it can be read, and what was lost is logged as warnings at the end.
    Raises BagError for an unreadable bag or unknown topic."""
    bag = Path(bag)
    if not options.rate > 0:
        raise PlayBagError(f"rate must be positive, got {options.rate}")
    topics = options.topics or pointcloud_topics(bag)
    if not topics:
        raise BagError(f"{bag}: no PointCloud2 topic to play")
    reliability = ReliabilityPolicy.BEST_EFFORT if options.best_effort else ReliabilityPolicy.RELIABLE
    qos = QoSProfile(depth=10, reliability=reliability)
    pointcloud2 = rclpy_message_class("sensor_msgs/msg/PointCloud2")
    publishers = {topic: node.create_publisher(pointcloud2, options.remaps.get(topic, topic), qos) for topic in topics}
    clock = node.create_publisher(rclpy_message_class("rosgraph_msgs/msg/Clock"), CLOCK_TOPIC, 10) if options.clock else None
    if options.wait_for_subscribers_s > 0 and not wait_until(
        lambda: all(p.get_subscription_count() > 0 for p in publishers.values()), options.wait_for_subscribers_s
    ):
        node.get_logger().warning(f"not every topic has a subscriber after {options.wait_for_subscribers_s} s; playing")
    pacer = None if options.paced_by is None else Pacer(node, options.paced_by, options.pace_timeout_s)
    total = sum(count_messages(bag, topic) for topic in topics)
    published = 0
    first_stamp_ns = started = None
    report = ReadReport()
    for cloud in tqdm(bag_clouds(bag, topics, report), total=total, desc="play_bag", unit="cloud"):
        if isinstance(cloud, MalformedCloud):
            node.get_logger().warning(f"skipping malformed cloud {cloud.index} on {cloud.topic}: {cloud.error}")
            continue
        if first_stamp_ns is None:
            first_stamp_ns, started = cloud.stamp_ns, time.monotonic()
        delay = started + (cloud.stamp_ns - first_stamp_ns) * 1e-9 / options.rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        if clock is not None:
            clock.publish(rclpy_message_class("rosgraph_msgs/msg/Clock")(clock=make_time(cloud.stamp_ns)))
        publishers[cloud.topic].publish(rclpy_cloud(cloud))
        published += 1
        if pacer is not None and not pacer.wait_for_messages(published):
            node.get_logger().warning(f"no message on {options.paced_by} for cloud {published} within "
                                      f"{options.pace_timeout_s} s; going on")
            pacer.count = published
    for note in report.notes:
        node.get_logger().warning(f"damaged bag: {note}")
    time.sleep(options.linger_s)
    return published


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="play_bag", description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", type=Path, help="rosbag2 directory (sqlite3 / mcap) or ROS 1 .bag file")
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1.0)")
    parser.add_argument("--topic", action="append", dest="topics", help="topic to play (repeatable; default: all clouds)")
    parser.add_argument("--remap", action="append", default=[], metavar="T:=NEW", help="publish topic T as NEW")
    parser.add_argument("--clock", action="store_true", help="publish /clock with the cloud stamps")
    parser.add_argument("--best-effort", action="store_true", help="publish with best-effort reliability")
    parser.add_argument("--wait-for-subscribers", type=float, default=0.0, metavar="S",
                        help="wait up to S seconds for a subscriber on every topic before playing")
    parser.add_argument("--paced-by", metavar="TOPIC",
                        help="after each cloud wait for one message on TOPIC (e.g. /diagnostics) before the next")
    parser.add_argument("--pace-timeout", type=float, default=60.0, metavar="S", help="longest wait per cloud")
    parser.add_argument("--linger", type=float, default=1.0, metavar="S",
                        help="keep the publishers S seconds after the last cloud (reliable delivery)")
    return parser


def main(args: Sequence[str] | None = None) -> int:
    """Command line entry point; returns 0 on success, 2 on a bad bag or argument."""
    argv = list(sys.argv if args is None else ["play_bag", *args])
    options = _parser().parse_args(remove_ros_args(argv)[1:])
    try:
        play_options = PlayOptions(
            rate=options.rate, topics=options.topics, remaps=parse_remaps(options.remap), clock=options.clock,
            best_effort=options.best_effort, wait_for_subscribers_s=options.wait_for_subscribers,
            linger_s=options.linger, paced_by=options.paced_by, pace_timeout_s=options.pace_timeout,
        )
    except InputError as err:
        return report_input_error("play_bag", err)
    rclpy.init(args=argv)
    node = rclpy.create_node(NODE_NAME)
    try:
        count = play(options.bag, node, play_options)
    except InputError as err:
        return report_input_error("play_bag", err)
    except KeyboardInterrupt:
        return 130
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    print(f"play_bag: published {count} clouds from {options.bag}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
