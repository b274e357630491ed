"""Bags that report their damage: chunk CRCs written by the project's writer, a chunk whose CRC does
not match counted lost (not read), and the storage file named as rosbag2 names it (issue 28, item 3)."""

from __future__ import annotations

import struct
from binascii import crc32
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader

from bag_helpers import write_drive_bag
from dbenet_ros import kitti2bag
from msg_tools.bags import BagCloud, ReadReport, iter_messages, iter_pointclouds
from msg_tools.messages import jazzy_typestore

MAGIC = b"\x89MCAP0\r\n"
OP_CHUNK, OP_DATA_END = 0x06, 0x0F


def chunks(mcap: Path) -> list[tuple[int, int, bytes]]:
    """(file offset of the chunk's records, stored uncompressed_crc, records) of each chunk of an
    uncompressed mcap file, parsed by hand from the mcap spec's layout."""
    data = mcap.read_bytes()
    assert data[:8] == MAGIC
    found, position = [], 8
    while position < len(data):
        op, length = data[position], struct.unpack_from("<Q", data, position + 1)[0]
        body = position + 9
        if op == OP_DATA_END:
            break
        if op == OP_CHUNK:
            crc = struct.unpack_from("<I", data, body + 24)[0]
            compression_size = struct.unpack_from("<I", data, body + 28)[0]
            assert compression_size == 0, "the project's writer does not compress chunks"
            records_at = body + 32 + compression_size + 8
            records_size = struct.unpack_from("<Q", data, body + 32 + compression_size)[0]
            found.append((records_at, crc, data[records_at : records_at + records_size]))
        position = body + length
    return found


def storage_file(bag: Path, suffix: str = ".mcap") -> Path:
    (file,) = bag.glob(f"*{suffix}")
    return file


def test_a_bag_written_by_the_project_has_chunk_crcs_that_match(tmp_path: Path) -> None:
    write_drive_bag(tmp_path / "bag", num_scans=3)
    found = chunks(storage_file(tmp_path / "bag"))
    assert len(found) >= 3, "one chunk per cloud of the drive (each cloud is over 1 MiB)"
    for _, crc, records in found:
        assert crc != 0
        assert crc == crc32(records)
    with AnyReader([tmp_path / "bag"], default_typestore=jazzy_typestore()) as reader:
        assert sum(1 for _ in reader.messages()) == 3, "rosbags verifies the CRCs and reads every message"


def test_a_chunk_whose_crc_does_not_match_loses_its_messages_and_counts_them(tmp_path: Path) -> None:
    stamps = write_drive_bag(tmp_path / "bag", num_scans=4)
    mcap = storage_file(tmp_path / "bag")
    found = chunks(mcap)
    assert len(found) == 4 and all(crc for _, crc, _ in found)
    records_at, _, records = found[2]
    data = bytearray(mcap.read_bytes())
    flip = records_at + len(records) // 2  # inside the third cloud's point data: still parses
    data[flip] ^= 0xFF
    mcap.write_bytes(bytes(data))

    report = ReadReport()
    clouds = list(iter_pointclouds(tmp_path / "bag", report=report))
    assert all(isinstance(cloud, BagCloud) for cloud in clouds)
    assert [cloud.stamp_ns for cloud in clouds] == [stamps[0], stamps[1], stamps[3]]
    assert report.skipped == 1
    assert any("checksum" in note for note in report.notes), report.notes

    report = ReadReport()
    assert [stamp for _, _, stamp, _ in iter_messages(tmp_path / "bag", report=report)] == [
        stamps[0], stamps[1], stamps[3]]
    assert report.skipped == 1


@pytest.mark.parametrize("storage, suffix", [("mcap", ".mcap"), ("sqlite3", ".db3")])
def test_kitti2bag_names_the_storage_file_as_rosbag2_does(tmp_path: Path, storage: str, suffix: str) -> None:
    sequence = tmp_path / "sequences" / "00"
    (sequence / "velodyne").mkdir(parents=True)
    rng = np.random.default_rng(3)
    for index in range(2):
        rng.standard_normal((50, 4)).astype(np.float32).tofile(sequence / "velodyne" / f"{index:06d}.bin")
    (sequence / "times.txt").write_text("0.0\n0.1\n")
    (sequence / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    out = tmp_path / "drive"
    assert kitti2bag.main([str(sequence), str(out), "--storage", storage]) == 0

    assert sorted(child.name for child in out.iterdir()) == sorted(["metadata.yaml", f"drive_0{suffix}"])
    info = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["relative_file_paths"] == [f"drive_0{suffix}"]
    assert [item["path"] for item in info["files"]] == [f"drive_0{suffix}"]
    with AnyReader([out], default_typestore=jazzy_typestore()) as reader:
        assert sum(1 for _ in reader.messages()) == 2 + 1  # two clouds and /tf_static, no poses
    report = ReadReport()
    assert len(list(iter_pointclouds(out, report=report))) == 2
    assert not report.damaged
