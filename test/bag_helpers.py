"""Bags written by tests: clouds of a synthetic drive, some of them deliberately truncated."""

from __future__ import annotations

from collections.abc import Collection, Sequence
from pathlib import Path

import numpy as np

from dbenet_core.synthetic import generate_drive
from msg_tools.bags import BagWriter
from msg_tools.messages import jazzy_typestore
from msg_tools.pointcloud2 import encode_pointcloud2
from msg_tools.poses import pose_stamped


def write_drive_bag(path: Path, num_scans: int, malformed: Collection[int] = (), seed: int = 5,
                    topic: str = "/points", storage: str = "mcap") -> list[int]:
    """Write ``num_scans`` drive scans as PointCloud2 on ``topic`` (frame velo_link) to a ``storage``
    bag; the clouds whose indices are in ``malformed`` lose their last 4 data bytes. Returns the
    header stamps (ns)."""
    drive = generate_drive(num_scans=num_scans, seed=seed)
    stamps = [10**9 + round(float(t) * 1e9) for t in drive.times]
    write_clouds_bag(path, drive.scans, stamps, malformed, topic, storage)
    return stamps


def write_clouds_bag(path: Path, scans: Sequence[np.ndarray], stamps: Sequence[int], malformed: Collection[int] = (),
                     topic: str = "/points", storage: str = "mcap",
                     poses: tuple[str, Sequence[np.ndarray]] | None = None) -> None:
    """Write ``scans`` ([N, >= 3], frame velo_link) at header ``stamps`` (ns) as PointCloud2 on
    ``topic``; those whose indices are in ``malformed`` lose their last 4 data bytes. ``poses``
    (topic, T_world_velo per scan) adds a PoseStamped (frame world) at each cloud's stamp."""
    store = jazzy_typestore()
    with BagWriter(path, storage=storage) as writer:
        for index, (scan, stamp) in enumerate(zip(scans, stamps)):
            msg = encode_pointcloud2(scan[:, :3], stamp_ns=stamp, frame_id="velo_link", flavour=store)
            if index in malformed:
                msg.data = msg.data[:-4]
            writer.write(topic, msg, stamp)
            if poses is not None:
                writer.write(poses[0], pose_stamped(poses[1][index], stamp_ns=stamp, frame_id="world", flavour=store),
                             stamp)
