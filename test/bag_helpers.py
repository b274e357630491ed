"""Bags written by tests: clouds of a synthetic drive, some of them deliberately truncated."""

from __future__ import annotations

from collections.abc import Collection
from pathlib import Path

from dbenet_core.synthetic import generate_drive
from msg_tools.bags import BagWriter
from msg_tools.messages import jazzy_typestore
from msg_tools.pointcloud2 import encode_pointcloud2


def write_drive_bag(path: Path, num_scans: int, malformed: Collection[int] = (), seed: int = 5,
                    topic: str = "/points", storage: str = "mcap") -> list[int]:
    """Write ``num_scans`` drive scans as PointCloud2 on ``topic`` (frame velo_link) to a ``storage``
    bag; the clouds whose indices are in ``malformed`` lose their last 4 data bytes. Returns the
    header stamps (ns)."""
    store = jazzy_typestore()
    drive = generate_drive(num_scans=num_scans, seed=seed)
    stamps = [10**9 + round(float(t) * 1e9) for t in drive.times]
    with BagWriter(path, storage=storage) as writer:
        for index, (scan, stamp) in enumerate(zip(drive.scans, stamps)):
            msg = encode_pointcloud2(scan[:, :3], stamp_ns=stamp, frame_id="velo_link", flavour=store)
            if index in malformed:
                msg.data = msg.data[:-4]
            writer.write(topic, msg, stamp)
    return stamps
