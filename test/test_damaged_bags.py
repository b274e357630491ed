"""Damaged bags are read as far as they can be: written with the project's writer, then cut short or
overwritten; what is lost is counted and explained (msg_tools.recovery)."""

from __future__ import annotations

import os
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from bag_helpers import write_drive_bag
from msg_tools.bags import BagCloud, BagWriter, MalformedCloud, ReadReport, iter_messages, iter_pointclouds
from msg_tools.messages import jazzy_typestore
from msg_tools.pointcloud2 import encode_pointcloud2

SCANS = 6
STORAGES = ["mcap", "sqlite3"]
SICK_ROS2 = Path("bags") / "sick_lms1xx_ros2"
SICK_ROS1 = Path("bags") / "sick_lms1xx_ros1" / "rms_1xxx_lms_1xx_movement_off.bag"


@pytest.fixture(scope="module")
def drive_bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A 6-scan synthetic drive in each storage (each scan its own mcap chunk, ~1.4 MB)."""
    root = tmp_path_factory.mktemp("drive_bags")
    for storage in STORAGES:
        write_drive_bag(root / storage, SCANS, storage=storage)
    return {storage: root / storage for storage in STORAGES}


def storage_file(bag: Path) -> Path:
    (file,) = (child for child in bag.iterdir() if child.suffix in (".mcap", ".db3"))
    return file


def copy_bag(bag: Path, destination: Path) -> tuple[Path, Path]:
    shutil.copytree(bag, destination)
    return destination, storage_file(destination)


def read_clouds(bag: Path, **kwargs) -> tuple[list[BagCloud | MalformedCloud], ReadReport]:
    report = ReadReport()
    return list(iter_pointclouds(bag, on_error="report", report=report, **kwargs)), report


def assert_same_clouds(read: list, intact: list) -> None:
    assert [cloud.stamp_ns for cloud in read] == [cloud.stamp_ns for cloud in intact]
    for got, expected in zip(read, intact):
        np.testing.assert_array_equal(got.cloud.xyz, expected.cloud.xyz)


def file_offset(file: Path, message: bytes, start: int) -> int:
    """Where byte ``start`` of the CDR bytes ``message`` lies in the storage file (found by 256 unique bytes)."""
    data, needle = file.read_bytes(), bytes(message[start : start + 256])
    at = data.find(needle)
    assert at > 0 and data.find(needle, at + 1) < 0
    return at


@pytest.mark.parametrize("storage", STORAGES)
@pytest.mark.parametrize("keep", [0.6, 0.99])
def test_a_bag_cut_short_keeps_every_message_before_the_cut(drive_bags, tmp_path: Path, storage: str, keep: float) -> None:
    intact, clean = read_clouds(drive_bags[storage])
    assert len(intact) == SCANS and not clean.damaged
    bag, file = copy_bag(drive_bags[storage], tmp_path / "cut")
    os.truncate(file, int(file.stat().st_size * keep))

    read, report = read_clouds(bag)
    assert 2 <= len(read) < SCANS and all(isinstance(cloud, BagCloud) for cloud in read)
    assert_same_clouds(read, intact[: len(read)])
    assert report.skipped == SCANS - len(read)
    assert any(f"{len(read)} messages read of the {SCANS} in metadata.yaml" in note for note in report.notes), report.notes


@pytest.mark.parametrize("storage", STORAGES)
def test_a_damaged_message_in_the_middle_is_skipped_counted_and_reading_goes_on(drive_bags, tmp_path: Path,
                                                                                storage: str) -> None:
    intact, _ = read_clouds(drive_bags[storage])
    bag, file = copy_bag(drive_bags[storage], tmp_path / "damaged")
    store = jazzy_typestore()
    (raw,) = [store.serialize_cdr(msg, msgtype) for _, msgtype, stamp, msg in iter_messages(drive_bags[storage])
              if stamp == intact[2].stamp_ns]
    with file.open("r+b") as handle:
        if storage == "mcap":  # the message record's length, 8 bytes before its 22-byte header
            handle.seek(file_offset(file, raw, 0) - 22 - 8)
            handle.write(struct.pack("<Q", 2**40))
        else:  # the overflow page holding the middle of the message: its next-page pointer and data
            handle.seek(file_offset(file, raw, len(raw) // 2) // 4096 * 4096)
            handle.write(b"\xff" * 64)

    read, report = read_clouds(bag)
    assert_same_clouds(read, intact[:2] + intact[3:])
    assert report.skipped == 1 and report.damaged, report.notes


def test_a_cut_last_message_is_refused_by_index_and_counted_by_iter_messages(tmp_path: Path) -> None:
    """A recorder that died while writing: the last message's bytes end early."""
    store = jazzy_typestore()
    writer = Writer(tmp_path / "bag", version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    connection = writer.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=store)
    xyz = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    for index in range(3):
        data = store.serialize_cdr(encode_pointcloud2(xyz, stamp_ns=index + 1, frame_id="lidar", flavour=store),
                                   "sensor_msgs/msg/PointCloud2")
        writer.write(connection, index + 1, data if index < 2 else data[:100])
    writer.close()

    read, _ = read_clouds(tmp_path / "bag")
    assert [type(cloud) for cloud in read] == [BagCloud, BagCloud, MalformedCloud]
    assert read[2].index == 2 and read[2].stamp_ns == 3 and "cannot deserialise" in read[2].error
    report = ReadReport()
    assert len(list(iter_messages(tmp_path / "bag", report=report))) == 2
    assert report.skipped == 1 and "cannot deserialise" in report.notes[0]


def test_a_bag_without_metadata_yaml_is_read_from_its_storage_file(drive_bags, tmp_path: Path) -> None:
    """A recorder killed before it wrote metadata.yaml (mcap cut short too)."""
    intact, _ = read_clouds(drive_bags["mcap"])
    bag, file = copy_bag(drive_bags["mcap"], tmp_path / "crashed")
    (bag / "metadata.yaml").unlink()
    os.truncate(file, int(file.stat().st_size * 0.8))
    read, report = read_clouds(bag)
    assert 3 <= len(read) < SCANS and report.damaged
    assert_same_clouds(read, intact[: len(read)])


@pytest.fixture
def sick_bags(shared_data: Path) -> tuple[Path, Path]:
    ros2, ros1 = shared_data / SICK_ROS2, shared_data / SICK_ROS1
    if not ros2.is_dir() or not ros1.is_file():
        pytest.skip(f"SICK bags not found under {shared_data / 'bags'}")
    return ros2, ros1


def test_the_real_sick_sqlite3_bag_cut_in_half_keeps_the_first_clouds(sick_bags, tmp_path: Path) -> None:
    ros2, _ = sick_bags
    intact, _ = read_clouds(ros2, topic="/cloud")
    bag, file = copy_bag(ros2, tmp_path / "sick")
    file.chmod(0o644)
    os.truncate(file, file.stat().st_size // 2)
    read, report = read_clouds(bag, topic="/cloud")
    assert 0 < len(read) < len(intact)
    assert_same_clouds(read, intact[: len(read)])
    assert report.skipped == len(intact) - len(read)


def test_the_real_sick_clouds_rewritten_as_mcap_and_cut_keep_the_first_clouds(sick_bags, tmp_path: Path) -> None:
    _, ros1 = sick_bags
    store = jazzy_typestore()
    intact, _ = read_clouds(ros1, topic="/cloud")
    with BagWriter(tmp_path / "sick_mcap") as writer:
        for cloud in intact:
            writer.write("/cloud", encode_pointcloud2(cloud.cloud.xyz, stamp_ns=cloud.stamp_ns, frame_id=cloud.frame_id,
                                                      flavour=store), cloud.stamp_ns)
    file = storage_file(tmp_path / "sick_mcap")
    os.truncate(file, int(file.stat().st_size * 0.7))
    read, report = read_clouds(tmp_path / "sick_mcap")
    assert len(intact) // 2 < len(read) < len(intact)
    assert_same_clouds(read, intact[: len(read)])
    assert report.skipped == len(intact) - len(read)


def test_a_ros1_bag_cut_short_keeps_every_message_before_the_cut(tmp_path: Path) -> None:
    """A ROS 1 bag (Noetic types, one uncompressed chunk) whose recorder died: no index at the end, the
    chunk cut in the middle; the messages before the cut are read."""
    store = get_typestore(Stores.ROS1_NOETIC)
    xyz = np.random.default_rng(2).normal(size=(2000, 3)).astype(np.float32)
    path = tmp_path / "drive.bag"
    writer = Ros1Writer(path)
    writer.open()
    connection = writer.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=store)
    for index in range(6):
        cloud = encode_pointcloud2(xyz + index, stamp_ns=(index + 1) * 10**8, frame_id="lidar", flavour=jazzy_typestore())
        header = store.types["std_msgs/msg/Header"](seq=index, stamp=cloud.header.stamp, frame_id="lidar")
        fields = [store.types["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype,
                                                            count=f.count) for f in cloud.fields]
        message = store.types["sensor_msgs/msg/PointCloud2"](
            header=header, height=cloud.height, width=cloud.width, fields=fields, is_bigendian=cloud.is_bigendian,
            point_step=cloud.point_step, row_step=cloud.row_step, data=cloud.data, is_dense=cloud.is_dense)
        writer.write(connection, (index + 1) * 10**8, store.serialize_ros1(message, "sensor_msgs/msg/PointCloud2"))
    writer.close()
    intact, _ = read_clouds(path)
    assert len(intact) == 6
    os.truncate(path, int(path.stat().st_size * 0.6))
    read, report = read_clouds(path)
    assert 2 <= len(read) < 6 and report.damaged
    assert_same_clouds(read, intact[: len(read)])
    np.testing.assert_array_equal(read[1].cloud.xyz, xyz + 1)


def test_the_real_sick_ros1_bag_cut_keeps_the_first_clouds(sick_bags, tmp_path: Path) -> None:
    _, ros1 = sick_bags
    intact, _ = read_clouds(ros1, topic="/cloud")
    cut = tmp_path / "sick.bag"
    cut.write_bytes(ros1.read_bytes()[: ros1.stat().st_size // 2])
    read, report = read_clouds(cut, topic="/cloud")
    assert len(intact) // 4 < len(read) < len(intact) and report.damaged
    assert_same_clouds(read, intact[: len(read)])
