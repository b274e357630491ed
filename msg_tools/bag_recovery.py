"""Reading what can be read from a damaged rosbag2 bag: mcap or sqlite3 files cut short or overwritten.

rosbags refuses a whole bag for one damaged byte ("File end magic is invalid", "database disk image
is malformed"). :class:`RecoveryReader` reads the storage files directly, record by record, and
keeps every message that is intact:

- **mcap**: the data section is scanned record by record (no summary section needed). A chunk whose
  inside is damaged keeps the messages before the damage, and the chunk's message index (written
  after it) locates the messages after it; a record whose length is damaged ends the scan, unless
  the summary section's chunk index gives the next chunk to resume at. A file cut short keeps every
  message before the cut (of an uncompressed chunk: message by message).
- **sqlite3**: the message ids are listed without their data, skipping past a damaged table page;
  each message's data is then read on its own, and a row that cannot be read is skipped.

Messages come in file order (a healthy bag's order for a bag recorded in time order); types come
from the ROS 2 Jazzy typestore. What was skipped and why is added to a :class:`ReadReport`, with
the count that ``metadata.yaml`` promised when the bag has one.
"""

from __future__ import annotations

import itertools
import mmap
import struct
from collections import Counter
from collections.abc import Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import apsw
import yaml
from rosbags.rosbag2.storage_mcap import DECOMPRESSORS

from dbenet_core.errors import InputError
from msg_tools.messages import jazzy_typestore

MCAP_MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX, OP_CHUNK_INDEX = 1, 2, 3, 4, 5, 6, 7, 8
OP_DATA_END = 0x0F
FOOTER_SIZE = 37  # op, length, summary start, summary offset start, crc, magic
RECORD_HEADER = 9  # op (1 byte) + length (uint64)
MESSAGE_HEADER = 22  # channel id u16, sequence u32, log time u64, publish time u64
CHUNK_HEADER = 40  # start and end time, uncompressed size, crc, empty compression string, records length
STORAGE_SUFFIXES = (".mcap", ".db3")
SQLITE_HEADER = 100
SQLITE_PROBE_LIMIT = 48  # ids past a damaged page are probed at L + 2**k, k < this


_VFS_NAMES = itertools.count()


class BagDamageError(InputError):
    """A storage file too damaged to read anything from (no header, no topics)."""


@dataclass
class ReadReport:
    """What a read of a bag skipped and why: ``skipped`` counts the messages of the topics read that
    were lost to damage (where the bag tells how many), ``notes`` says where and why."""

    skipped: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def damaged(self) -> bool:
        """Whether anything in the bag could not be read."""
        return bool(self.notes)

    def note(self, text: str, skipped: int = 0) -> None:
        """Record one finding, and ``skipped`` messages lost with it."""
        self.notes.append(text)
        self.skipped += skipped

    def to_dict(self) -> dict[str, Any]:
        """``{"skipped": int, "notes": [str]}`` for reports."""
        return {"skipped": self.skipped, "notes": list(self.notes)}


@dataclass(frozen=True)
class RecoveredConnection:
    """A topic of a damaged bag: storage id (channel or topic id), name and message type."""

    id: int
    topic: str
    msgtype: str


@dataclass(frozen=True)
class RecoveredTopic:
    """Message type and the number of messages readable for one topic."""

    msgtype: str
    msgcount: int


def storage_files(path: Path) -> list[Path]:
    """The mcap / sqlite3 files of a rosbag2 folder (or the file itself); empty for anything else."""
    if path.is_file():
        return [path] if path.suffix in STORAGE_SUFFIXES else []
    if path.is_dir():
        return sorted(child for child in path.iterdir() if child.suffix in STORAGE_SUFFIXES)
    return []


def promised_counts(path: Path) -> dict[str, int]:
    """Messages per topic that the bag's metadata.yaml lists; empty without a readable one."""
    try:
        info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        return {item["topic_metadata"]["name"]: int(item["message_count"]) for item in info["topics_with_message_count"]}
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError):
        return {}


class RecoveryReader:
    """The readable part of a damaged rosbag2 bag, with the reading interface of rosbags' AnyReader
    that msg_tools.bags uses (``topics``, ``connections``, ``messages``, ``deserialize``)."""

    def __init__(self, path: Path | str, report: ReadReport) -> None:
        self.path = Path(path)
        self.report = report
        self.files = storage_files(self.path)
        if not self.files:
            raise BagDamageError(f"{self.path}: no .mcap or .db3 storage file to recover messages from")
        self.typestore = jazzy_typestore()
        self._stores = [(_McapFile if file.suffix == ".mcap" else _SqliteFile)(file) for file in self.files]
        self.connections: list[RecoveredConnection] = []
        counts: Counter[str] = Counter()
        for store in self._stores:
            self.connections.extend(store.connections)
            counts.update(store.counts)
            report.notes.extend(store.findings)
        types = {connection.topic: connection.msgtype for connection in self.connections}
        self.topics = {topic: RecoveredTopic(msgtype, counts[topic]) for topic, msgtype in types.items()}

    def messages(self, connections: Collection[RecoveredConnection]) -> Iterator[tuple[RecoveredConnection, int, bytes]]:
        """(connection, log time in ns, CDR bytes) of every intact message of ``connections``, in file order.

        Messages known to be lost (a damaged message, a row that cannot be read), or missing against
        the count in metadata.yaml, are added to the report once the iteration ends."""
        read: Counter[str] = Counter()
        lost: Counter[str] = Counter()
        for store in self._stores:
            mine = {connection.id: connection for connection in store.connections if connection in connections}
            for connection_id, stamp_ns, data in store.messages(set(mine), self.report):
                read[mine[connection_id].topic] += 1
                yield mine[connection_id], stamp_ns, data
            lost.update({mine[key].topic: count for key, count in store.lost.items() if key in mine})
        promised = promised_counts(self.path) if self.path.is_dir() else {}
        for topic in sorted({connection.topic for connection in connections}):
            missing = max(lost[topic], promised.get(topic, 0) - read[topic])
            if missing > 0:
                listed = f" of the {promised[topic]} in metadata.yaml" if topic in promised else ""
                self.report.note(f"{topic}: {read[topic]} messages read{listed}, {missing} lost to damage", skipped=missing)

    def deserialize(self, rawdata: bytes, msgtype: str) -> Any:
        """Deserialise CDR ``rawdata`` of ``msgtype`` with the Jazzy typestore."""
        return self.typestore.deserialize_cdr(rawdata, msgtype)


class _Damage(Exception):
    """Internal: a record that cannot be parsed, at a byte offset."""

    def __init__(self, offset: int, why: str) -> None:
        super().__init__(f"offset {offset}: {why}")
        self.offset = offset


def _u16(data: Any, at: int) -> int:
    return struct.unpack_from("<H", data, at)[0]


def _u64(data: Any, at: int) -> int:
    return struct.unpack_from("<Q", data, at)[0]


def _string(data: Any, at: int) -> str:
    size = struct.unpack_from("<I", data, at)[0]
    return bytes(data[at + 4 : at + 4 + size]).decode()


def _records(data: Any, start: int, end: int) -> Iterator[tuple[int, int, int]]:
    """(op, body start, body end) of the mcap records in ``data[start:end]``; _Damage where one does not fit."""
    position = start
    while position < end:
        if end - position < RECORD_HEADER:
            raise _Damage(position, f"{end - position} bytes left, a record needs {RECORD_HEADER}")
        op, length = data[position], _u64(data, position + 1)
        body = position + RECORD_HEADER
        if op == 0 or length > end - body:
            raise _Damage(position, f"record op 0x{op:02x} of {length} bytes, {end - body} left")
        yield op, body, body + length
        position = body + length


class _McapFile:
    """One mcap file scanned record by record (see the module docstring)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.findings: list[str] = []
        self.lost: Counter[int] = Counter()
        self._schemas: dict[int, str] = {}
        self._channels: dict[int, RecoveredConnection] = {}
        with path.open("rb") as handle:
            size = path.stat().st_size
            self._data = memoryview(mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ) if size else b"")
        if bytes(self._data[:8]) != MCAP_MAGIC:
            raise BagDamageError(f"{path}: not an mcap file (no start magic)")
        self._resume_at = self._chunk_offsets()
        counts = Counter(channel for channel, _, _ in self._scan(None, self.findings))
        self.counts = Counter({self._channels[key].topic: n for key, n in counts.items() if key in self._channels})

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
        except _Damage:
            return []

    def _scan(self, wanted: set[int] | None, findings: list[str]) -> Iterator[tuple[int, int, memoryview]]:
        """(channel id, log time, CDR payload) of each intact message of ``wanted`` (None: all);
        schemas and channels are learnt on the way; what is skipped goes to ``findings``."""
        data, position, end = self._data, 8, len(self._data)
        damaged_chunk: tuple[memoryview, int] | None = None  # records of a damaged chunk, damage offset in them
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
            except _Damage as damage:
                if data[damage.offset] == OP_CHUNK and end - damage.offset > RECORD_HEADER + CHUNK_HEADER:
                    yield from self._chunk(data[damage.offset + RECORD_HEADER : end], damage.offset, wanted, findings)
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

    def _chunk(self, body: memoryview, offset: int, wanted: set[int] | None, findings: list[str]
               ) -> Iterator[tuple[int, int, memoryview]]:
        """The messages of one chunk record (at file ``offset``); returns (records, damage offset in
        them) when its inside is damaged, for the message index that follows, else None."""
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
        try:
            for op, inner, inner_end in _records(records, 0, len(records)):
                yield from self._record(op, records[inner:inner_end], wanted)
        except _Damage as damage:
            findings.append(f"{self.path.name}: chunk at offset {offset} damaged at {damage}; the messages after it "
                            "are read from its message index")
            return records, damage.offset
        return None

    def _indexed_after_damage(self, index: memoryview, records: memoryview, damage: int, wanted: set[int] | None
                              ) -> Iterator[tuple[int, int, memoryview]]:
        """Messages of a damaged chunk at or after the damage, located one by one by a message index
        record (channel id, then (log time, offset) pairs); the ones that do not parse are lost."""
        channel = _u16(index, 0)
        if wanted is not None and channel not in wanted:
            return
        for entry in range(6, len(index) - 15, 16):
            at = _u64(index, entry + 8)
            if at < damage:
                continue
            try:
                op, body, body_end = next(_records(records, at, len(records)))
                message = list(self._record(op, records[body:body_end], {channel})) if op == OP_MESSAGE else []
            except (_Damage, StopIteration):
                message = []
            if message:
                yield message[0]
            else:
                self.lost[channel] += 1


class _PaddedFile:
    """An apsw VFS file of a cut sqlite3 file: read-only, zeros past the cut up to the size in its header
    (SQLite refuses a file shorter than its header says; the zero pages read as damaged pages)."""

    def __init__(self, path: Path, size: int) -> None:
        self.handle, self.size = path.open("rb"), size

    def xRead(self, amount: int, offset: int) -> bytes:  # noqa: N802 - apsw's VFS method names
        self.handle.seek(offset)
        data = self.handle.read(amount)
        return data + bytes(amount - len(data))

    def xFileSize(self) -> int:  # noqa: N802
        return self.size

    def xClose(self) -> None:  # noqa: N802
        self.handle.close()

    def xDeviceCharacteristics(self) -> int:  # noqa: N802
        return 0

    def xSectorSize(self) -> int:  # noqa: N802
        return 0

    def xFileControl(self, op: int, pointer: int) -> bool:  # noqa: N802
        return False

    def xLock(self, level: int) -> None:  # noqa: N802
        """No locks: the file is opened immutable."""

    def xUnlock(self, level: int) -> None:  # noqa: N802
        """No locks: the file is opened immutable."""

    def xCheckReservedLock(self) -> bool:  # noqa: N802
        return False


class _PaddedVFS(apsw.VFS):
    """A VFS that opens one file as a :class:`_PaddedFile`."""

    def __init__(self, name: str, path: Path, size: int) -> None:
        self.name, self.path, self.size = name, path, size
        super().__init__(name, "")

    def xOpen(self, name: Any, flags: list[int]) -> _PaddedFile:  # noqa: N802
        return _PaddedFile(self.path, self.size)


def _sqlite_size(path: Path) -> int:
    """The file size that a sqlite3 file's header gives (page size x page count), or its real size."""
    with path.open("rb") as handle:
        header = handle.read(SQLITE_HEADER)
    if len(header) < SQLITE_HEADER:
        raise BagDamageError(f"{path}: {len(header)} bytes, not a sqlite3 file")
    page_size = struct.unpack_from(">H", header, 16)[0]
    page_size = 65536 if page_size == 1 else page_size
    return max(path.stat().st_size, page_size * struct.unpack_from(">I", header, 28)[0])


class _SqliteFile:
    """One rosbag2 sqlite3 file read row by row (see the module docstring)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.findings: list[str] = []
        self.lost: Counter[int] = Counter()
        self._vfs = _PaddedVFS(f"dbenet-recovery-{next(_VFS_NAMES)}", path, _sqlite_size(path))
        try:
            self._db = apsw.Connection(f"file:{path}?immutable=1", flags=apsw.SQLITE_OPEN_READONLY | apsw.SQLITE_OPEN_URI,
                                       vfs=self._vfs.name)
            rows = self._db.execute("SELECT id, name, type FROM topics").fetchall()
        except apsw.Error as error:
            raise BagDamageError(f"{path}: its topics table cannot be read ({error})") from error
        if path.stat().st_size < self._vfs.size:
            self.findings.append(f"{path.name}: cut short ({path.stat().st_size} of {self._vfs.size} bytes)")
        self.connections = [RecoveredConnection(key, name, msgtype) for key, name, msgtype in rows]
        self._rows = sorted(self._list_rows())  # (timestamp, id, topic id)
        names = {connection.id: connection.topic for connection in self.connections}
        self.counts = Counter(names.get(topic_id, "") for _, _, topic_id in self._rows)

    def _list_rows(self) -> Iterator[tuple[int, int, int]]:
        """Every listable row, without its data; past a damaged table page the ids are probed at
        growing distances, and each gap is a finding."""
        query = "SELECT timestamp, id, topic_id FROM messages WHERE id > ? ORDER BY id"
        last, probe = 0, 0
        while probe < SQLITE_PROBE_LIMIT:
            after = last + (2**probe - 1 if probe else 0)
            try:
                for row in self._db.execute(query, (after,)):
                    if probe:
                        self.findings.append(f"{self.path.name}: message ids {last + 1}..{row[1] - 1} unreadable "
                                             "(damaged table page); the rows after them read")
                        probe = 0
                    last = row[1]
                    yield row
                return
            except apsw.Error as error:
                if not probe:
                    reason = str(error)
                probe += 1
        self.findings.append(f"{self.path.name}: no message readable after id {last} ({reason})")

    def messages(self, topic_ids: set[int], report: ReadReport) -> Iterator[tuple[int, int, bytes]]:
        """(topic id, timestamp ns, CDR bytes) of the listed rows of ``topic_ids`` in time order; a row
        whose data cannot be read is a finding, counted in ``lost``."""
        self.lost.clear()
        for stamp_ns, key, topic_id in self._rows:
            if topic_id not in topic_ids:
                continue
            try:
                (data,) = self._db.execute("SELECT data FROM messages WHERE id = ?", (key,)).fetchone()
            except (apsw.Error, TypeError) as error:
                report.note(f"{self.path.name}: message id {key} unreadable ({error}); skipped")
                self.lost[topic_id] += 1
                continue
            yield topic_id, stamp_ns, data
