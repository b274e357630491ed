"""A ROS 1 bag (format 2.0) read record by record, whatever its damage (see :mod:`msg_tools.recovery`).

Record layout: the magic ``#ROSBAG V2.0\\n``, then records of a header (uint32 length, then fields
of uint32 length + ``name=value``, ``op`` giving the kind) and data (uint32 length + bytes). Chunks
(op 5, compression none / bz2 / lz4) hold connection (op 7) and message (op 2) records; the index
at the end (op 4 / 6, pointed at by the bag header) is not needed: a bag cut short, or never
indexed (a recorder that died), keeps every message before the cut. A chunk whose inside is
damaged keeps the messages before the damage; a damaged top-level record ends the scan.
Messages are deserialised with the types of the bag's own connection records (ROS 1 definitions).
"""

from __future__ import annotations

import bz2
import struct
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import lz4.frame
from rosbags.rosbag1.reader import decompressors, normalize
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.msg import normalize_msgtype

from msg_tools.recovery.damage import BagDamageError, ReadReport, RecordDamage, RecoveredConnection

ROSBAG1_MAGIC = b"#ROSBAG V2.0\n"
OP_MESSAGE, OP_CHUNK, OP_CONNECTION = 2, 5, 7


def _records(data: bytes, start: int, end: int) -> Iterator[tuple[dict[str, bytes], bytes]]:
    """(header fields, data) of the records in ``data[start:end]``; RecordDamage where one does not fit,
    after yielding what there is of a chunk record that the end cuts (its data then shorter)."""
    position = start
    while position < end:
        try:
            header_end = position + 4 + struct.unpack_from("<I", data, position)[0]
            fields = _fields(data, position + 4, header_end) if header_end <= end else {}
            data_size = struct.unpack_from("<I", data, header_end)[0] if header_end + 4 <= end else end
        except struct.error:
            raise RecordDamage(position, f"{end - position} bytes left, not a whole record header") from None
        if header_end + 4 + data_size > end:
            if fields.get("op") == bytes([OP_CHUNK]):
                yield fields, data[header_end + 4 : end]
            raise RecordDamage(position, f"record of {header_end - position} + {data_size} bytes, {end - position} left")
        yield fields, data[header_end + 4 : header_end + 4 + data_size]
        position = header_end + 4 + data_size


def _fields(data: bytes, at: int, end: int) -> dict[str, bytes]:
    """The ``name=value`` fields of a record header ``data[at:end]``."""
    fields = {}
    while at < end:
        length = struct.unpack_from("<I", data, at)[0]
        name, separator, value = data[at + 4 : at + 4 + length].partition(b"=")
        if not separator or at + 4 + length > end:
            raise RecordDamage(at, "a header field that is not name=value")
        fields[name.decode(errors="replace")] = value
        at += 4 + length
    return fields


def _decompress_prefix(compression: str, body: bytes) -> bytes:
    """What a streaming decompressor gives of a cut or damaged chunk's start (bz2 blocks, lz4 frames); b"" if nothing."""
    try:
        if compression == "bz2":
            return bz2.BZ2Decompressor().decompress(body)
        if compression == "lz4":
            return lz4.frame.LZ4FrameDecompressor().decompress(body)
    except Exception:  # noqa: BLE001 - damaged beyond the first block
        return b""
    return b""


def _u32(fields: dict[str, bytes], name: str) -> int:
    return struct.unpack("<I", fields[name])[0]


class Ros1File:
    """One ROS 1 bag scanned record by record (see the module docstring)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.findings: list[str] = []
        self.lost: Counter[int] = Counter()
        self._data = path.read_bytes()
        if not self._data.startswith(ROSBAG1_MAGIC):
            raise BagDamageError(f"{path}: not a ROS 1 bag (no '#ROSBAG V2.0' line)")
        self._channels: dict[int, RecoveredConnection] = {}
        self._definitions: dict[str, str] = {}
        counts = Counter(connection for connection, _, _ in self._scan(None, self.findings))
        self.counts = Counter({self._channels[key].topic: n for key, n in counts.items() if key in self._channels})
        self.typestore = get_typestore(Stores.EMPTY)
        types: dict[str, Any] = {}
        for msgtype, definition in self._definitions.items():
            try:
                types.update(get_types_from_msg(definition, msgtype))
            except Exception as error:  # noqa: BLE001 - a bad definition only makes its messages undecodable
                self.findings.append(f"{path.name}: the definition of {msgtype} cannot be parsed ({error})")
        self.typestore.register(types)

    @property
    def connections(self) -> list[RecoveredConnection]:
        return list(self._channels.values())

    def messages(self, connection_ids: set[int], report: ReadReport) -> Iterator[tuple[int, int, bytes]]:
        """(connection id, receive time ns, ROS 1 bytes) of the intact messages of ``connection_ids``;
        the damage was reported when the file was opened (the same scan)."""
        self.lost.clear()
        yield from self._scan(connection_ids, [])

    def deserialize(self, rawdata: bytes, msgtype: str) -> Any:
        """Deserialise ROS 1 ``rawdata`` of ``msgtype`` with the bag's own definitions."""
        return self.typestore.deserialize_ros1(rawdata, msgtype)

    def close(self) -> None:
        """Nothing to release: the file was read whole."""

    def _scan(self, wanted: set[int] | None, findings: list[str]) -> Iterator[tuple[int, int, bytes]]:
        data = self._data
        try:
            for fields, body in _records(data, len(ROSBAG1_MAGIC), len(data)):
                if fields.get("op") == bytes([OP_CHUNK]):
                    yield from self._chunk(fields, body, wanted, findings)
                else:
                    yield from self._record(fields, body, wanted)
        except RecordDamage as damage:
            findings.append(f"{self.path.name}: unreadable record at {damage}; "
                            f"{len(data) - damage.offset} bytes skipped (the rest of the file)")

    def _chunk(self, fields: dict[str, bytes], body: bytes, wanted: set[int] | None, findings: list[str]
               ) -> Iterator[tuple[int, int, bytes]]:
        compression = fields.get("compression", b"none").decode(errors="replace")
        try:
            records = decompressors[compression](body) if compression != "none" else body
        except Exception as error:  # noqa: BLE001 - a decompressor's failure loses this chunk only
            records = _decompress_prefix(compression, body)
            findings.append(f"{self.path.name}: a {compression} chunk cannot be decompressed whole ({error}); "
                            f"{'its first ' + str(len(records)) + ' bytes read' if records else 'skipped'}")
        try:
            for inner, inner_body in _records(records, 0, len(records)):
                yield from self._record(inner, inner_body, wanted)
        except RecordDamage as damage:
            findings.append(f"{self.path.name}: a chunk damaged at {damage}; the rest of the chunk skipped")

    def _record(self, fields: dict[str, bytes], body: bytes, wanted: set[int] | None) -> Iterator[tuple[int, int, bytes]]:
        op = fields.get("op", b"")
        if op == bytes([OP_CONNECTION]) and "conn" in fields:
            details = _fields(body, 0, len(body))
            key, msgtype = _u32(fields, "conn"), normalize_msgtype(details.get("type", b"").decode())
            topic = normalize(fields.get("topic", b"").decode(errors="replace"))
            self._channels.setdefault(key, RecoveredConnection(key, topic, msgtype))
            self._definitions.setdefault(msgtype, details.get("message_definition", b"").decode(errors="replace"))
        elif op == bytes([OP_MESSAGE]) and "conn" in fields and "time" in fields:
            key = _u32(fields, "conn")
            if wanted is None or key in wanted:
                seconds, nanoseconds = struct.unpack("<II", fields["time"])
                yield key, seconds * 1_000_000_000 + nanoseconds, body
