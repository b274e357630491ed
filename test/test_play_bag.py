"""play_bag: a bag published live through rclpy, into a recorder and into the register_node process."""

from __future__ import annotations

import os

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import rclpy  # noqa: E402

from dbenet_core.evaluation.metrics import absolute_trajectory_error  # noqa: E402
from dbenet_core.synthetic import generate_drive, write_kitti_sequence  # noqa: E402
from dbenet_core.errors import EXIT_BAD_INPUT, InputError  # noqa: E402
from dbenet_ros.play_bag import PlayOptions, main as play_bag_main, parse_remaps, play  # noqa: E402
from bag_helpers import write_drive_bag  # noqa: E402
from dbenet_ros.recorder import BackgroundSpinner, TopicRecorder, wait_until  # noqa: E402
from msg_tools.bags import iter_pointclouds  # noqa: E402
from dbenet_ros.kitti2bag import POINTCLOUD_TOPIC, convert  # noqa: E402
from msg_tools.messages import stamp_ns_of  # noqa: E402
from msg_tools.pointcloud2 import decode_pointcloud2  # noqa: E402
from msg_tools.poses import pose_msg_to_matrix  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DOMAIN_ID = 64
NUM_SCANS = 6


@pytest.fixture(scope="module")
def drive_bag(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    """A synthetic drive written by kitti2bag: (bag, ground-truth velodyne poses)."""
    root = tmp_path_factory.mktemp("play_bag")
    drive = generate_drive(num_scans=NUM_SCANS, seed=7)
    sequence = write_kitti_sequence(drive, root)
    bag = root / "drive"
    convert(sequence, bag)
    return bag, sequence.poses_velo


@pytest.fixture
def context() -> Iterator[rclpy.Context]:
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    yield ctx
    rclpy.shutdown(context=ctx)


def test_play_republishes_clouds_with_their_fields_stamps_and_clock(drive_bag, context) -> None:
    bag, _ = drive_bag
    recorder_node = rclpy.create_node("dbenet_play_probe", context=context)
    player = rclpy.create_node("dbenet_play_bag_test", context=context)
    recorder = TopicRecorder(recorder_node, {"/scans": "sensor_msgs/msg/PointCloud2", "/clock": "rosgraph_msgs/msg/Clock"})
    options = PlayOptions(rate=5.0, remaps=parse_remaps([f"{POINTCLOUD_TOPIC}:=/scans"]), clock=True,
                          wait_for_subscribers_s=10.0)
    with BackgroundSpinner([recorder_node], context=context):
        assert play(bag, player, options) == NUM_SCANS
        assert wait_until(lambda: len(recorder.messages("/scans")) == NUM_SCANS, 10.0)
    clouds, clocks = recorder.messages("/scans"), recorder.messages("/clock")
    player.destroy_node()
    recorder_node.destroy_node()

    originals = list(iter_pointclouds(bag))
    assert [stamp_ns_of(c.header) for c in clouds] == [o.stamp_ns for o in originals]
    assert [stamp_ns_of(c.clock) for c in clocks] == [o.stamp_ns for o in originals]
    for cloud, original in zip(clouds, originals):
        decoded = decode_pointcloud2(cloud)
        assert cloud.header.frame_id == original.frame_id
        assert np.array_equal(decoded.xyz, original.cloud.xyz)
        assert np.array_equal(decoded.fields["i"], original.cloud.fields["i"])


def _play_and_record(bag: Path, name: str, context, expected: int) -> list[int]:
    """Play ``bag`` at 10x with a player node ``name``; the header stamps (ns) a subscriber received.
    Asserts that the player published ``expected`` clouds and that they all arrived."""
    recorder_node = rclpy.create_node(f"{name}_probe", context=context)
    player = rclpy.create_node(name, context=context)
    recorder = TopicRecorder(recorder_node, {"/points": "sensor_msgs/msg/PointCloud2"})
    with BackgroundSpinner([recorder_node], context=context):
        assert play(bag, player, PlayOptions(rate=10.0, wait_for_subscribers_s=10.0)) == expected
        assert wait_until(lambda: len(recorder.messages("/points")) == expected, 10.0)
    received = [stamp_ns_of(c.header) for c in recorder.messages("/points")]
    player.destroy_node()
    recorder_node.destroy_node()
    return received


def test_a_malformed_cloud_is_skipped_and_playback_goes_on(tmp_path: Path, context) -> None:
    bag = tmp_path / "bag"
    stamps = write_drive_bag(bag, num_scans=4, malformed={1})
    assert _play_and_record(bag, "dbenet_play_malformed", context, expected=3) == [stamps[0], stamps[2], stamps[3]]


def test_a_bag_cut_short_is_played_up_to_the_cut(tmp_path: Path, context) -> None:
    """A recorder that crashed: the mcap file ends in the 4th of 5 clouds (no summary, no footer)."""
    bag = tmp_path / "bag"
    stamps = write_drive_bag(bag, num_scans=5)
    (mcap,) = bag.glob("*.mcap")
    os.truncate(mcap, int(mcap.stat().st_size * 0.7))
    assert _play_and_record(bag, "dbenet_play_cut", context, expected=3) == stamps[:3]


def test_parse_remaps_rejects_malformed_entries(capsys) -> None:
    assert parse_remaps(["/a:=/b", "c:=d"]) == {"/a": "/b", "c": "d"}
    with pytest.raises(InputError, match="TOPIC:=NEW_TOPIC"):
        parse_remaps(["/a=/b"])
    assert play_bag_main(["missing_bag", "--remap", "/a=/b"]) == EXIT_BAD_INPUT
    assert capsys.readouterr().err == "play_bag: error: remap '/a=/b' is not of the form TOPIC:=NEW_TOPIC\n"


def test_a_bag_paced_by_diagnostics_drives_the_register_node_process(drive_bag, context) -> None:
    bag, truth = drive_bag
    environment = {key: value for key, value in os.environ.items() if not key.startswith(("FASTRTPS_", "FASTDDS_"))}
    environment["ROS_DOMAIN_ID"] = str(DOMAIN_ID)
    node_process = subprocess.Popen(
        [sys.executable, "-m", "dbenet_ros.register_node", "--ros-args", "-p", "descriptor:=fpfh",
         "-p", "voxel_size:=0.5", "-p", "max_range:=50.0", "-p", "refine:=point_to_plane", "-p", "use_sim_time:=true",
         "-r", f"points:={POINTCLOUD_TOPIC}"],
        cwd=REPO, env=environment, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    probe = rclpy.create_node("dbenet_odometry_probe", context=context)
    recorder = TopicRecorder(probe, {"/odometry": "nav_msgs/msg/Odometry"})
    try:
        with BackgroundSpinner([probe], context=context):
            assert wait_until(lambda: recorder.subscriptions[0].get_publisher_count() > 0, 60.0), "node not up"
            player = subprocess.run(
                [sys.executable, "-m", "dbenet_ros.play_bag", str(bag), "--rate", "2.0", "--clock",
                 "--wait-for-subscribers", "60", "--paced-by", "/diagnostics", "--linger", "0.5"],
                cwd=REPO, env=environment, capture_output=True, text=True, timeout=120,
            )
            assert player.returncode == 0, player.stderr
            assert node_process.poll() is None, "register_node exited early"
            last_stamp = list(iter_pointclouds(bag))[-1].stamp_ns
            assert wait_until(lambda: any(stamp_ns_of(m.header) == last_stamp for m in recorder.messages("/odometry")),
                              60.0)
    finally:
        node_process.send_signal(signal.SIGINT)
        log, _ = node_process.communicate(timeout=30)
        probe.destroy_node()

    assert node_process.returncode == 0, log
    assert "Fast DDS profile for large data" in log and "XMLPARSER" not in log, log
    assert f"published {NUM_SCANS} clouds" in player.stdout
    odometry = recorder.messages("/odometry")
    bag_stamps = [cloud.stamp_ns for cloud in iter_pointclouds(bag)]
    indices = [bag_stamps.index(stamp_ns_of(m.header)) for m in odometry]
    assert indices == list(range(NUM_SCANS)), "paced by the node's diagnostics, no scan is dropped"
    estimate = np.array([pose_msg_to_matrix(m.pose.pose) for m in odometry])
    assert absolute_trajectory_error(estimate, truth[indices]).rmse < 0.005  # measured 1.6 mm (2026-12-17)

pytestmark = pytest.mark.ros  # rclpy over DDS or a colcon build: `pytest -m "not ros"` leaves these out
