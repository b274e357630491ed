"""Reading and writing bags through rosbags: rosbag2 directories (sqlite3 or mcap) and ROS 1 .bag files.

Messages are deserialised with the bag's embedded definitions, falling back to the ROS 2 Jazzy
typestore. Point clouds are reported with their *header* stamps (the pipeline's time), bag
receive times only where stated. A damaged rosbag2 bag (cut short, overwritten) is read as far as
it can be by :mod:`msg_tools.recovery`; what was skipped goes to a :class:`ReadReport`. Every
other failure to open, read or write a bag raises :class:`BagError`.
"""

from __future__ import annotations

import sqlite3
import struct
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from itertools import islice
from pathlib import Path
from types import TracebackType
from typing import Any

import apsw
import yaml
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag1 import ReaderError as Rosbag1ReaderError
from rosbags.rosbag2 import ReaderError as Rosbag2ReaderError
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
from rosbags.serde import SerdeError
from rosbags.typesys.base import TypesysError

from msg_tools.bag_finish import name_storage_file, write_chunk_crcs
from msg_tools.errors import InputError
from msg_tools.messages import jazzy_typestore, stamp_ns_of
from msg_tools.pointcloud2 import DecodedCloud, PointCloud2Error, decode_pointcloud2
from msg_tools.recovery import RecoveryReader, storage_files
from msg_tools.recovery.damage import BagDamageError, ReadReport

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
BAG_VERSION = 9
STORAGE_PLUGINS = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
ON_ERROR_CHOICES = ("raise", "report")
_READ_ERRORS = (
    AnyReaderError,
    Rosbag1ReaderError,
    Rosbag2ReaderError,
    SerdeError,
    TypesysError,
    sqlite3.Error,
    apsw.Error,
    struct.error,
    OSError,
    EOFError,
    KeyError,
    ValueError,
    IndexError,
)
_NEVER = QosTime(0x7FFFFFFF, 0xFFFFFFFF)
TRANSIENT_LOCAL_QOS = Qos(
    history=QosHistory.KEEP_LAST,
    depth=1,
    reliability=QosReliability.RELIABLE,
    durability=QosDurability.TRANSIENT_LOCAL,
    deadline=_NEVER,
    lifespan=_NEVER,
    liveliness=QosLiveliness.AUTOMATIC,
    liveliness_lease_duration=_NEVER,
    avoid_ros_namespace_conventions=False,
)


class BagError(InputError):
    """A bag that cannot be opened, read or written, or a topic that cannot be chosen."""


@dataclass
class BagCloud:
    """One decoded PointCloud2 of a bag: its topic, header stamp (ns), frame and points."""

    topic: str
    stamp_ns: int
    frame_id: str
    cloud: DecodedCloud


@dataclass(frozen=True)
class MalformedCloud:
    """A PointCloud2 of a bag that cannot be decoded: its topic, message index, header stamp (ns),
    frame and the decoding error, yielded by ``iter_pointclouds(..., on_error="report")``."""

    topic: str
    index: int
    stamp_ns: int
    frame_id: str
    error: str


@contextmanager
def _open_reader(path: Path | str, report: ReadReport) -> Iterator[AnyReader | RecoveryReader]:
    """rosbags' reader of the bag, or a :class:`RecoveryReader` of its readable part when rosbags
    cannot open a damaged rosbag2 bag (the reason goes to ``report``)."""
    path = Path(path)
    if not path.exists():
        raise BagError(f"bag not found: {path}")
    try:
        reader = AnyReader([path], default_typestore=jazzy_typestore())
        reader.open()
    except _READ_ERRORS as err:
        reader = _recovery_reader(path, report, f"rosbags cannot open it ({type(err).__name__}: {err})")
    try:
        yield reader
    finally:
        reader.close()


def _recovery_reader(path: Path, report: ReadReport, why: str) -> RecoveryReader:
    if not storage_files(path):
        raise BagError(f"cannot read bag {path}: {why}")
    report.note(f"{path}: damaged, {why}; reading the intact messages")
    try:
        return RecoveryReader(path, report)
    except BagDamageError as err:
        raise BagError(f"cannot read bag {path}: {why}; {err}") from err


def _messages(
    reader: AnyReader | RecoveryReader, path: Path | str, connections: list[Any], report: ReadReport
) -> Iterator[tuple[Any, int, bytes]]:
    """(connection, bag stamp ns, CDR bytes) of ``connections``; when rosbags fails in the middle of
    a damaged bag, the rest comes from a RecoveryReader, after the messages already yielded."""
    yielded = 0
    try:
        for message in reader.messages(connections=connections):
            yield message
            yielded += 1
        expected = sum(getattr(connection, "msgcount", 0) for connection in connections)
        if yielded < expected:
            report.note(f"{path}: {yielded} of the {expected} messages in its index were readable", expected - yielded)
        return
    except _READ_ERRORS as err:
        if isinstance(reader, RecoveryReader):
            raise BagError(f"cannot read bag {path}: {type(err).__name__}: {err}") from err
        why = f"rosbags failed after {yielded} messages ({type(err).__name__}: {err})"
    recovery = _recovery_reader(Path(path), report, why)
    topics = {connection.topic for connection in connections}
    rest = [connection for connection in recovery.connections if connection.topic in topics]
    try:
        yield from islice(recovery.messages(rest), yielded, None)
    finally:
        recovery.close()


def _deserialize(reader: AnyReader | RecoveryReader, rawdata: bytes, msgtype: str) -> Any:
    """The message, or a :class:`BagError` saying why its bytes are not a ``msgtype``."""
    try:
        return reader.deserialize(rawdata, msgtype)
    except _READ_ERRORS as err:
        raise BagError(f"cannot deserialise a {msgtype}: {type(err).__name__}: {err}") from err


def _topic_types(reader: AnyReader) -> dict[str, str | None]:
    return {topic: info.msgtype for topic, info in reader.topics.items()}


def pointcloud_topics(path: Path | str) -> list[str]:
    """Sorted names of the topics of type sensor_msgs/PointCloud2 in the bag at ``path``."""
    with _open_reader(path, ReadReport()) as reader:
        return sorted(topic for topic, msgtype in _topic_types(reader).items() if msgtype == POINTCLOUD2)


def _choose_pointcloud_topic(reader: AnyReader, path: Path | str, topic: str | None) -> str:
    types = _topic_types(reader)
    listing = ", ".join(f"{name} [{msgtype}]" for name, msgtype in sorted(types.items()))
    if topic is not None:
        if types.get(topic) != POINTCLOUD2:
            raise BagError(f"{path}: topic {topic!r} is not a PointCloud2 topic; topics: {listing}")
        return topic
    candidates = sorted(name for name, msgtype in types.items() if msgtype == POINTCLOUD2)
    if len(candidates) != 1:
        raise BagError(
            f"{path}: {len(candidates)} PointCloud2 topics ({', '.join(candidates) or 'none'}), pass one as topic; "
            f"topics: {listing}"
        )
    return candidates[0]


def iter_pointclouds(
    path: Path | str,
    topic: str | None = None,
    start: int | None = None,
    end: int | None = None,
    every: int = 1,
    on_error: str = "raise",
    report: ReadReport | None = None,
) -> Iterator[BagCloud | MalformedCloud]:
    """Decoded PointCloud2 messages of ``topic`` in bag order, from message index ``start`` to ``end``
    (exclusive), every ``every``-th one.

    With ``topic=None`` the bag's only PointCloud2 topic is used; a BagError lists the topics when
    there is none or more than one. A message that cannot be deserialised or decoded raises BagError
    naming its index (``on_error="raise"``), or is yielded as a :class:`MalformedCloud` and reading
    goes on (``on_error="report"``; stamp and frame are then the bag's receive time and "" when the
    header itself is unreadable). A damaged bag is read as far as it can be (:mod:`msg_tools.recovery`):
    the messages lost to the damage, and why, are added to ``report``, and the indices count the
    readable messages.
    """
    if on_error not in ON_ERROR_CHOICES:
        raise BagError(f"on_error is {on_error!r}; expected one of {list(ON_ERROR_CHOICES)}")
    if every < 1 or (start is not None and start < 0) or (end is not None and end < 0):
        raise BagError(f"invalid selection start={start}, end={end}, every={every} (indices >= 0, every >= 1)")
    report = ReadReport() if report is None else report
    with _open_reader(path, report) as reader:
        chosen = _choose_pointcloud_topic(reader, path, topic)
        connections = [c for c in reader.connections if c.topic == chosen]
        selected = islice(enumerate(_messages(reader, path, connections, report)), start, end, every)
        for index, (connection, bag_stamp_ns, rawdata) in selected:
            stamp_ns, frame_id = bag_stamp_ns, ""
            try:
                msg = _deserialize(reader, rawdata, connection.msgtype)
                stamp_ns, frame_id = stamp_ns_of(msg.header), msg.header.frame_id
                cloud = decode_pointcloud2(msg)
            except (BagError, PointCloud2Error) as err:
                if on_error == "raise":
                    raise BagError(f"{path}: message {index} on {chosen}: {err}") from err
                yield MalformedCloud(topic=chosen, index=index, stamp_ns=stamp_ns, frame_id=frame_id, error=str(err))
                continue
            yield BagCloud(topic=chosen, stamp_ns=stamp_ns, frame_id=frame_id, cloud=cloud)


def topic_types(path: Path | str) -> dict[str, str | None]:
    """The message type of each topic of the bag at ``path`` (of a damaged bag: its readable part)."""
    with _open_reader(path, ReadReport()) as reader:
        return _topic_types(reader)


def count_messages(path: Path | str, topic: str) -> int:
    """Number of messages on ``topic`` in the bag (of a damaged bag: the readable ones); BagError
    listing the topics when it is absent."""
    with _open_reader(path, ReadReport()) as reader:
        topics = reader.topics
        if topic not in topics:
            raise BagError(f"{path}: no topic {topic!r}; topics: {', '.join(sorted(topics))}")
        return int(topics[topic].msgcount)


def iter_messages(
    path: Path | str, topics: Iterable[str] | None = None, report: ReadReport | None = None
) -> Iterator[tuple[str, str, int, Any]]:
    """(topic, msgtype, bag receive stamp in ns, deserialised message) of every message, in bag time order.

    ``topics`` restricts the topics read; a topic not in the bag raises BagError. Of a damaged bag
    the intact messages are read, in file order; those lost or not deserialisable are skipped and
    counted in ``report`` with the reasons.
    """
    report = ReadReport() if report is None else report
    with _open_reader(path, report) as reader:
        connections = reader.connections
        if topics is not None:
            wanted = set(topics)
            if missing := wanted - set(reader.topics):
                raise BagError(f"{path}: no topic(s) {sorted(missing)}; topics: {', '.join(sorted(reader.topics))}")
            connections = [c for c in connections if c.topic in wanted]
        if not connections:
            return
        for connection, stamp_ns, rawdata in _messages(reader, path, connections, report):
            try:
                msg = _deserialize(reader, rawdata, connection.msgtype)
            except BagError as err:
                report.note(f"{connection.topic} at {stamp_ns} ns: {err}; skipped", skipped=1)
                continue
            yield connection.topic, connection.msgtype, stamp_ns, msg


class BagWriter:
    """Writes rosbags (Jazzy typestore) messages to a new rosbag2 bag (version 9, mcap or sqlite3).

    Use as a context manager. A topic's connection is created on its first write from the
    message's ``__msgtype__``; topics named in ``transient_local_topics`` (default /tf_static) are
    offered with transient-local durability so that a replay latches them. The finished bag is as
    ros2 bag writes it (:mod:`msg_tools.bag_finish`): an mcap file has chunk CRCs, and the storage
    file is named ``NAME_0.mcap`` / ``NAME_0.db3``, NAME being ``name`` (default: the folder's name;
    a bag written under a temporary name passes its final one).
    """

    def __init__(
        self,
        path: Path | str,
        storage: str = "mcap",
        transient_local_topics: Iterable[str] = ("/tf_static",),
        name: str | None = None,
    ) -> None:
        if storage not in STORAGE_PLUGINS:
            raise BagError(f"unknown storage {storage!r}; use one of {sorted(STORAGE_PLUGINS)}")
        self.path = Path(path)
        self.storage = storage
        self.name = self.path.name if name is None else name
        self.typestore = jazzy_typestore()
        self._transient_local_topics = frozenset(transient_local_topics)
        self._writer: Writer | None = None
        self._connections: dict[str, Any] = {}

    def __enter__(self) -> BagWriter:
        if self.path.exists():
            raise BagError(f"output bag already exists: {self.path}")
        writer = Writer(self.path, version=BAG_VERSION, storage_plugin=STORAGE_PLUGINS[self.storage])
        try:
            writer.open()
        except (WriterError, OSError) as err:
            raise BagError(f"cannot create bag {self.path}: {err}") from err
        self._writer = writer
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc_val: BaseException | None,
        exc_tb: TracebackType | None,
    ) -> None:
        writer, self._writer = self._writer, None
        if writer is not None:
            try:
                writer.close()
                stored = name_storage_file(self.path, self.name)
                if self.storage == "mcap":
                    write_chunk_crcs(stored)
            except (WriterError, OSError, ValueError, KeyError, yaml.YAMLError) as err:
                raise BagError(f"cannot finish bag {self.path}: {err}") from err

    def write(self, topic: str, msg: Any, stamp_ns: int) -> None:
        """Serialise ``msg`` (a rosbags Jazzy message) onto ``topic`` at bag time ``stamp_ns`` (ns)."""
        if self._writer is None:
            raise BagError(f"bag {self.path} is not open; use BagWriter as a context manager")
        msgtype = getattr(msg, "__msgtype__", None)
        if msgtype is None:
            raise BagError(f"{type(msg).__name__} is not a rosbags message (no __msgtype__)")
        connection = self._connections.get(topic)
        if connection is None:
            qos = (TRANSIENT_LOCAL_QOS,) if topic in self._transient_local_topics else ()
            connection = self._writer.add_connection(
                topic, msgtype, typestore=self.typestore, offered_qos_profiles=qos
            )
            self._connections[topic] = connection
        elif connection.msgtype != msgtype:
            raise BagError(f"topic {topic} carries {connection.msgtype}, cannot write a {msgtype}")
        try:
            data = self.typestore.serialize_cdr(msg, msgtype)
        except (SerdeError, TypeError, ValueError, AttributeError, struct.error) as err:
            raise BagError(f"cannot serialise {msgtype} for {topic}: {err}") from err
        self._writer.write(connection, int(stamp_ns), data)
