"""An mcap file read record by record, whatever its damage (see :mod:`msg_tools.recovery`).

Record layout (mcap spec): magic, then records of op (1 byte), length (uint64 LE) and body; the
data section holds schemas, channels, messages and chunks (whose records may be compressed), each
chunk followed by one message index per channel ((log time, offset in the chunk's records) pairs);
a summary section with chunk indexes, the footer and the magic close a finished file. A chunk
whose records do not match its CRC (when it has one, non-zero) is damaged where it cannot be told:
none of its messages is read, its message index counts them lost.
"""

from __future__ import annotations

import mmap
import struct
from binascii import crc32
from collections import Counter
from collections.abc import Iterator
from contextlib import suppress
from pathlib import Path
from typing import Any

from rosbags.rosbag2.storage_mcap import DECOMPRESSORS

from msg_tools.recovery.damage import BagDamageError, ReadReport, RecordDamage, RecoveredConnection

MCAP_MAGIC = b"\x89MCAP0\r\n"
OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX, OP_CHUNK_INDEX = 2, 3, 4, 5, 6, 7, 8
OP_DATA_END = 0x0F
FOOTER_SIZE = 37  # op, length, summary start, summary offset start, crc, magic
RECORD_HEADER = 9  # op (1 byte) + length (uint64)
MESSAGE_HEADER = 22  # channel id u16, sequence u32, log time u64, publish time u64
CHUNK_HEADER = 40  # start and end time, uncompressed size, crc, empty compression string, records length


def _u16(data: Any, at: int) -> int:
    return struct.unpack_from("<H", data, at)[0]


def _u64(data: Any, at: int) -> int:
    return struct.unpack_from("<Q", data, at)[0]


def _string(data: Any, at: int) -> str:
    size = struct.unpack_from("<I", data, at)[0]
    return bytes(data[at + 4 : at + 4 + size]).decode()


def _records(data: Any, start: int, end: int) -> Iterator[tuple[int, int, int]]:
    """(op, body start, body end) of the mcap records in ``data[start:end]``; RecordDamage where one does not fit."""
    position = start
    while position < end:
        if end - position < RECORD_HEADER:
            raise RecordDamage(position, f"{end - position} bytes left, a record needs {RECORD_HEADER}")
        op, length = data[position], _u64(data, position + 1)
        body = position + RECORD_HEADER
        if op == 0 or length > end - body:
            raise RecordDamage(position, f"record op 0x{op:02x} of {length} bytes, {end - body} left")
        yield op, body, body + length
        position = body + length


class McapFile:
    """One mcap file scanned record by record (see the module docstring)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.findings: list[str] = []
        self.lost: Counter[int] = Counter()
        self._schemas: dict[int, str] = {}
        self._channels: dict[int, RecoveredConnection] = {}
        with path.open("rb") as handle:
            self._map = mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ) if path.stat().st_size else None
        self._data = memoryview(self._map if self._map is not None else b"")
        if bytes(self._data[:8]) != MCAP_MAGIC:
            raise BagDamageError(f"{path}: not an mcap file (no start magic)")
        self._resume_at = self._chunk_offsets()
        counts = Counter(channel for channel, _, _ in self._scan(None, self.findings))
        self.counts = Counter({self._channels[key].topic: n for key, n in counts.items() if key in self._channels})

    def close(self) -> None:
        """Unmap the file (every payload handed out was copied); left to the garbage collector while
        a suspended scan still holds a view of it."""
        with suppress(BufferError):
            self._data.release()
            if self._map is not None:
                self._map.close()

    @property
    def connections(self) -> list[RecoveredConnection]:
        return list(self._channels.values())

    def messages(self, channel_ids: set[int], report: ReadReport) -> Iterator[tuple[int, int, bytes]]:
        """(channel id, log time ns, CDR bytes) of the intact messages of ``channel_ids``; the damage
        was reported when the file was opened (the same scan), the lost messages are counted in ``lost``."""
        self.lost.clear()
        for channel, stamp_ns, payload in self._scan(channel_ids, []):
            yield channel, stamp_ns, bytes(payload)

    def _chunk_offsets(self) -> list[int]:
        """Chunk start offsets from an intact summary section (resume points past damage); [] without one."""
        data = self._data
        if len(data) < 8 + FOOTER_SIZE or bytes(data[-8:]) != MCAP_MAGIC:
            self.findings.append(f"{self.path.name}: cut short or unfinished (no mcap footer); read record by record")
            return []
        footer = len(data) - FOOTER_SIZE
        summary = _u64(data, footer + RECORD_HEADER)
        if not 8 < summary <= footer:
            return []
        try:
            return sorted(_u64(data, body + 16) for op, body, _ in _records(data, summary, footer) if op == OP_CHUNK_INDEX)
        except RecordDamage:
            return []

    def _scan(self, wanted: set[int] | None, findings: list[str]) -> Iterator[tuple[int, int, memoryview]]:
        """(channel id, log time, CDR payload) of each intact message of ``wanted`` (None: all);
        schemas and channels are learnt on the way; what is skipped goes to ``findings``."""
        data, position, end = self._data, 8, len(self._data)
        damaged_chunk: tuple[memoryview, int | None] | None = None  # a damaged chunk's records, damage offset (None: all)
        while position < end:
            try:
                for op, body, body_end in _records(data, position, end):
                    position = body_end
                    if op in (OP_DATA_END, OP_FOOTER):
                        return
                    if op == OP_CHUNK:
                        damaged_chunk = yield from self._chunk(data[body:body_end], body - RECORD_HEADER, wanted, findings)
                    elif op == OP_MESSAGE_INDEX and damaged_chunk is not None:
                        yield from self._indexed_after_damage(data[body:body_end], *damaged_chunk, wanted)
                    else:
                        yield from self._record(op, data[body:body_end], wanted)
                return
            except RecordDamage as damage:
                if data[damage.offset] == OP_CHUNK and end - damage.offset > RECORD_HEADER + CHUNK_HEADER:
                    yield from self._chunk(data[damage.offset + RECORD_HEADER : end], damage.offset, wanted, findings,
                                           cut=True)
                resume = next((offset for offset in self._resume_at if offset > damage.offset), None)
                skipped = (resume or end) - damage.offset
                findings.append(f"{self.path.name}: unreadable record at {damage}; {skipped} bytes skipped"
                                + (f", resumed at the next chunk (offset {resume})" if resume else " (the rest of the file)"))
                if resume is None:
                    return
                position, damaged_chunk = resume, None

    def _record(self, op: int, body: memoryview, wanted: set[int] | None) -> Iterator[tuple[int, int, memoryview]]:
        if op == OP_SCHEMA:
            self._schemas[_u16(body, 0)] = _string(body, 2)
        elif op == OP_CHANNEL:
            key = _u16(body, 0)
            self._channels.setdefault(key, RecoveredConnection(key, _string(body, 4), self._schemas.get(_u16(body, 2), "")))
        elif op == OP_MESSAGE and len(body) >= MESSAGE_HEADER and (wanted is None or _u16(body, 0) in wanted):
            yield _u16(body, 0), _u64(body, 6), body[MESSAGE_HEADER:]

    def _chunk(self, body: memoryview, offset: int, wanted: set[int] | None, findings: list[str], cut: bool = False
               ) -> Iterator[tuple[int, int, memoryview]]:
        """The messages of one chunk record (at file ``offset``; ``cut``: the file ends inside it);
        returns (records, damage offset in them, None for a checksum mismatch) when its inside is
        damaged, for the message index that follows, else None."""
        compression = _string(body, 28)
        at = 32 + len(compression.encode())
        size, records = _u64(body, 16), body[at + 8 : at + 8 + _u64(body, at)]
        if compression:
            try:
                records = memoryview(DECOMPRESSORS[compression](bytes(records), size))
            except Exception as error:  # noqa: BLE001 - a decompressor's failure loses this chunk only
                findings.append(f"{self.path.name}: chunk at offset {offset} cannot be decompressed "
                                f"({type(error).__name__}: {error}); skipped")
                return None
        crc = struct.unpack_from("<I", body, 24)[0]
        if crc and not cut and crc32(records) != crc:
            findings.append(f"{self.path.name}: chunk at offset {offset}: checksum mismatch (its records are "
                            "damaged); its messages skipped, counted lost by its message index")
            return records, None
        try:
            for op, inner, inner_end in _records(records, 0, len(records)):
                yield from self._record(op, records[inner:inner_end], wanted)
        except RecordDamage as damage:
            findings.append(f"{self.path.name}: chunk at offset {offset} " + (
                f"cut at {damage}; the messages before the cut read" if cut else
                f"damaged at {damage}; the messages after the damage looked up in its message index"))
            return records, damage.offset
        return None

    def _indexed_after_damage(self, index: memoryview, records: memoryview, damage: int | None,
                              wanted: set[int] | None) -> Iterator[tuple[int, int, memoryview]]:
        """Messages of a damaged chunk at or after the damage, located one by one by a message index
        record (channel id, then (log time, offset) pairs); the ones that do not parse are lost, and
        all of them where the damage is not located (``damage`` None: a checksum mismatch)."""
        channel = _u16(index, 0)
        if wanted is not None and channel not in wanted:
            return
        if damage is None:
            self.lost[channel] += len(range(6, len(index) - 15, 16))
            return
        for entry in range(6, len(index) - 15, 16):
            at = _u64(index, entry + 8)
            if at < damage:
                continue
            try:
                op, body, body_end = next(_records(records, at, len(records)))
                message = list(self._record(op, records[body:body_end], {channel})) if op == OP_MESSAGE else []
            except (RecordDamage, StopIteration):
                message = []
            if message:
                yield message[0]
            else:
                self.lost[channel] += 1
