"""Finishing a rosbag2 bag that rosbags has just written, so that it reads as ros2 bag writes it.

- **chunk CRCs**: rosbags' mcap writer (0.11) writes every chunk's ``uncompressed_crc`` as 0 ("not
  computed") and has no option for it, so damage to a chunk could not be found. :func:`write_chunk_crcs`
  fills in the CRC32 of each chunk's (uncompressed) records in place; nothing else in the file changes
  (the data-end and footer CRCs stay 0, "not computed", so they stay valid).
- **storage file name**: rosbags names the storage file after the bag folder it wrote (``NAME.mcap``,
  also when the folder is renamed afterwards); :func:`name_storage_file` renames it to rosbag2's
  ``NAME_0.mcap`` / ``NAME_0.db3`` and updates metadata.yaml (``relative_file_paths``, ``files``).
  The copy of the metadata that rosbags embeds in an mcap file keeps the old name: readers
  (ros2 bag, rosbags) take the file list from metadata.yaml.
"""

from __future__ import annotations

import mmap
import struct
from binascii import crc32
from pathlib import Path

import yaml
from rosbags.rosbag2.storage_mcap import DECOMPRESSORS

from msg_tools.recovery.mcap import MCAP_MAGIC, OP_CHUNK, OP_DATA_END, OP_FOOTER, RECORD_HEADER

CHUNK_CRC_AT = 24  # in a chunk record's body: start time, end time, uncompressed size (u64 each), then crc (u32)


def write_chunk_crcs(mcap: Path) -> int:
    """Write the CRC32 of each chunk's uncompressed records into the chunks of the finished mcap file
    ``mcap`` (where it is 0); returns the number of chunks. ValueError for a file that is not mcap."""
    count = 0
    with mcap.open("r+b") as handle, mmap.mmap(handle.fileno(), 0) as data:
        if data[:8] != MCAP_MAGIC:
            raise ValueError(f"{mcap}: not an mcap file")
        position, end = 8, len(data)
        while position + RECORD_HEADER <= end:
            op, length = data[position], struct.unpack_from("<Q", data, position + 1)[0]
            body = position + RECORD_HEADER
            if op in (OP_DATA_END, OP_FOOTER) or body + length > end:
                break
            if op == OP_CHUNK and struct.unpack_from("<I", data, body + CHUNK_CRC_AT)[0] == 0:
                size = struct.unpack_from("<Q", data, body + 16)[0]
                name_size = struct.unpack_from("<I", data, body + 28)[0]
                compression = data[body + 32 : body + 32 + name_size].decode()
                at = body + 32 + name_size
                records = data[at + 8 : at + 8 + struct.unpack_from("<Q", data, at)[0]]
                if compression:
                    records = DECOMPRESSORS[compression](records, size)
                struct.pack_into("<I", data, body + CHUNK_CRC_AT, crc32(records))
                count += 1
            position = body + length
        data.flush()
    return count


def name_storage_file(bag: Path, name: str) -> Path:
    """Rename the one storage file of the rosbag2 folder ``bag`` to ``NAME_0<suffix>`` and list it so
    in metadata.yaml; returns its new path."""
    metadata_path = bag / "metadata.yaml"
    metadata = yaml.safe_load(metadata_path.read_text())
    info = metadata["rosbag2_bagfile_information"]
    (old,) = info["relative_file_paths"]
    stored = bag / old
    new = bag / f"{name}_0{stored.suffix}"
    if new != stored:
        stored.rename(new)
        info["relative_file_paths"] = [new.name]
        for item in info.get("files") or []:
            if item.get("path") == old:
                item["path"] = new.name
        tmp = metadata_path.with_suffix(".yaml.tmp")
        tmp.write_text(yaml.safe_dump(metadata, default_flow_style=False, sort_keys=False), "utf8")
        tmp.replace(metadata_path)
    return new
