"""Bag reading and writing through rosbags: real ROS 1 / rosbag2 bags, written bags, broken bags."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from msg_tools.bags import BagError, BagWriter, count_messages, iter_messages, iter_pointclouds, pointcloud_topics
from msg_tools.diagnostics import diagnostic_array
from msg_tools.markers import correspondence_markers
from msg_tools.messages import jazzy_typestore
from msg_tools.pointcloud2 import encode_pointcloud2
from msg_tools.poses import odometry, pose_msg_to_matrix, pose_stamped, tf_message, transform_stamped

SICK_TOPICS = ["/cloud", "/cloud_radar_rawtarget", "/cloud_radar_track"]


@pytest.fixture
def sick_bags(shared_data: Path) -> tuple[Path, Path]:
    ros1 = shared_data / "bags" / "sick_lms1xx_ros1" / "rms_1xxx_lms_1xx_movement_off.bag"
    ros2 = shared_data / "bags" / "sick_lms1xx_ros2"
    if not ros1.is_file() or not ros2.is_dir():
        pytest.skip(f"SICK bags not found under {shared_data / 'bags'}")
    return ros1, ros2


def test_real_ros1_bag_and_its_rosbag2_conversion_decode_identically(sick_bags: tuple[Path, Path]) -> None:
    ros1, ros2 = sick_bags
    assert pointcloud_topics(ros1) == pointcloud_topics(ros2) == SICK_TOPICS
    clouds1, clouds2 = (list(iter_pointclouds(path, "/cloud")) for path in sick_bags)
    assert len(clouds1) == len(clouds2) == 89 == count_messages(ros2, "/cloud")
    for first, second in zip(clouds1, clouds2):
        assert first.cloud.fields.dtype.names == ("x", "y", "z", "intensity")
        assert first.cloud.xyz.shape == (541, 3) and first.cloud.num_dropped == 0
        assert (first.stamp_ns, first.frame_id) == (second.stamp_ns, second.frame_id)
        np.testing.assert_array_equal(first.cloud.xyz, second.cloud.xyz)
        np.testing.assert_array_equal(first.cloud.intensity, second.cloud.intensity)
    assert np.all(clouds1[0].cloud.xyz[:, 2] == 0.0) and np.ptp(clouds1[0].cloud.xyz[:, 0]) > 0.1
    stamps = [cloud.stamp_ns for cloud in clouds1]
    assert stamps == sorted(stamps) and len(set(stamps)) == 89


def test_topic_must_be_chosen_when_several_clouds_exist(sick_bags: tuple[Path, Path]) -> None:
    with pytest.raises(BagError, match="3 PointCloud2 topics.*/cloud_radar_track.*/tf \\[tf2_msgs/msg/TFMessage\\]"):
        next(iter_pointclouds(sick_bags[1]))
    with pytest.raises(BagError, match="'/tf' is not a PointCloud2 topic"):
        next(iter_pointclouds(sick_bags[1], "/tf"))


def write_cloud_bag(path: Path, topics: tuple[str, ...], count: int) -> None:
    """``count`` small clouds per topic, cloud k stamped k ms, its x filled with k."""
    store = jazzy_typestore()
    with BagWriter(path) as bag:
        for k in range(count):
            for topic in topics:
                xyz = np.full((4, 3), float(k), dtype=np.float32)
                bag.write(topic, encode_pointcloud2(xyz, stamp_ns=k * 1_000_000, frame_id="lidar", flavour=store), k)


def test_selection_by_index(tmp_path: Path) -> None:
    write_cloud_bag(tmp_path / "bag", ("/points",), 12)
    selected = [cloud.cloud.xyz[0, 0] for cloud in iter_pointclouds(tmp_path / "bag", start=2, end=11, every=3)]
    assert selected == [2.0, 5.0, 8.0]
    with pytest.raises(BagError, match="every=0"):
        next(iter_pointclouds(tmp_path / "bag", every=0))


def test_several_cloud_topics_need_a_choice(tmp_path: Path) -> None:
    write_cloud_bag(tmp_path / "bag", ("/front", "/rear"), 2)
    assert pointcloud_topics(tmp_path / "bag") == ["/front", "/rear"]
    with pytest.raises(BagError, match="2 PointCloud2 topics \\(/front, /rear\\)"):
        next(iter_pointclouds(tmp_path / "bag"))
    assert [cloud.topic for cloud in iter_pointclouds(tmp_path / "bag", "/rear")] == ["/rear", "/rear"]


def test_malformed_cloud_in_a_bag_is_named(tmp_path: Path) -> None:
    store = jazzy_typestore()
    good = encode_pointcloud2(np.zeros((2, 3)), stamp_ns=1, frame_id="lidar", flavour=store)
    truncated = encode_pointcloud2(np.zeros((2, 3)), stamp_ns=2, frame_id="lidar", flavour=store)
    truncated.data = truncated.data[:-4]
    with BagWriter(tmp_path / "bag") as bag:
        bag.write("/points", good, 1)
        bag.write("/points", truncated, 2)
    with pytest.raises(BagError, match="message 1 on /points: data length 20"):
        list(iter_pointclouds(tmp_path / "bag"))


def write_example_bag(path: Path, storage: str) -> dict[str, object]:
    """A bag with one message of each kind msg_tools builds; returns what was written per topic."""
    store = jazzy_typestore()
    T = np.eye(4)
    T[:3, 3] = (1.0, 2.0, 3.0)
    xyz = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    written = {
        "/points": encode_pointcloud2(xyz, stamp_ns=10, frame_id="lidar", intensity=np.arange(100.0), flavour=store),
        "/pose": pose_stamped(T, stamp_ns=10, frame_id="map", flavour=store),
        "/odometry": odometry(T, np.eye(6), stamp_ns=10, frame_id="odom", child_frame_id="base", flavour=store),
        "/correspondences": correspondence_markers(
            xyz[:5], xyz[:5], np.ones(5, dtype=bool), stamp_ns=10, frame_id="map", flavour=store
        ),
        "/diagnostics": diagnostic_array("dbenet", "OK", "", {"fitness": 0.5}, stamp_ns=10, flavour=store),
        "/tf": tf_message(
            [transform_stamped(T, stamp_ns=10, frame_id="odom", child_frame_id="base", flavour=store)], flavour=store
        ),
    }
    with BagWriter(path, storage=storage) as bag:
        for topic, message in written.items():
            bag.write(topic, message, 10)
    return written


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_written_bag_reads_back(tmp_path: Path, storage: str) -> None:
    path = tmp_path / "out"
    written = write_example_bag(path, storage)
    assert len(list(path.glob("*.mcap" if storage == "mcap" else "*.db3"))) == 1
    read = {topic: (msgtype, stamp, message) for topic, msgtype, stamp, message in iter_messages(path)}
    assert set(read) == set(written)
    for topic, message in written.items():
        msgtype, stamp, back = read[topic]
        assert (msgtype, stamp) == (message.__msgtype__, 10)
        store = jazzy_typestore()
        assert store.serialize_cdr(back, msgtype) == store.serialize_cdr(message, msgtype), topic
    (cloud,) = iter_pointclouds(path)
    assert (cloud.topic, cloud.stamp_ns, cloud.frame_id) == ("/points", 10, "lidar")
    np.testing.assert_array_equal(cloud.cloud.intensity, np.arange(100.0, dtype=np.float32))
    (pose,) = (message for _, _, _, message in iter_messages(path, ["/pose"]))
    assert pose_msg_to_matrix(pose.pose)[:3, 3].tolist() == [1.0, 2.0, 3.0]


def test_writer_refuses_existing_bag_and_mixed_types(tmp_path: Path) -> None:
    store = jazzy_typestore()
    path = tmp_path / "out"
    with BagWriter(path) as bag:
        bag.write("/pose", pose_stamped(np.eye(4), stamp_ns=1, frame_id="map", flavour=store), 1)
        with pytest.raises(BagError, match="carries geometry_msgs/msg/PoseStamped"):
            bag.write("/pose", diagnostic_array("d", 0, "", {}, stamp_ns=1, flavour=store), 1)
        with pytest.raises(BagError, match="not a rosbags message"):
            bag.write("/other", object(), 1)
    with pytest.raises(BagError, match="already exists"):
        with BagWriter(path):
            pass
    with pytest.raises(BagError, match="unknown storage"):
        BagWriter(tmp_path / "x", storage="zip")


def test_missing_and_corrupt_bags_raise_bag_error(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="not found"):
        pointcloud_topics(tmp_path / "absent")
    garbage = tmp_path / "garbage.bag"
    garbage.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(BagError, match="cannot read bag"):
        pointcloud_topics(garbage)
    good = tmp_path / "good"
    write_example_bag(good, "mcap")
    (mcap,) = good.glob("*.mcap")
    mcap.write_bytes(b"\x89MCAX0\r\n" + mcap.read_bytes()[8:])
    with pytest.raises(BagError, match="cannot read bag.*not an mcap file"):
        list(iter_messages(good))
    (good / "metadata.yaml").write_text("rosbag2_bagfile_information: [")
    with pytest.raises(BagError, match="cannot read bag"):
        count_messages(good, "/points")


def test_topic_errors_list_the_topics(tmp_path: Path) -> None:
    path = tmp_path / "out"
    write_example_bag(path, "mcap")
    with pytest.raises(BagError, match="no topic '/cloud'.*/diagnostics"):
        count_messages(path, "/cloud")
    with pytest.raises(BagError, match="no topic\\(s\\) \\['/cloud'\\]"):
        list(iter_messages(path, ["/cloud", "/pose"]))
