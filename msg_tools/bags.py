"""Reading and writing bags through rosbags: rosbag2 directories (sqlite3 or mcap) and ROS 1 .bag files.

Messages are deserialised with the bag's embedded definitions, falling back to the ROS 2 Jazzy
typestore. Point clouds are reported with their *header* stamps (the pipeline's time), bag
receive times only where stated. Every failure to open, read or write a bag raises :class:`BagError`.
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

from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag1 import ReaderError as Rosbag1ReaderError
from rosbags.rosbag2 import ReaderError as Rosbag2ReaderError
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
from rosbags.serde import SerdeError
from rosbags.typesys.base import TypesysError

from dbenet_core.errors import InputError
from msg_tools.messages import jazzy_typestore, stamp_ns_of
from msg_tools.pointcloud2 import DecodedCloud, PointCloud2Error, decode_pointcloud2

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
def _open_reader(path: Path | str) -> Iterator[AnyReader]:
    path = Path(path)
    if not path.exists():
        raise BagError(f"bag not found: {path}")
    try:
        with AnyReader([path], default_typestore=jazzy_typestore()) as reader:
            yield reader
    except BagError:
        raise
    except _READ_ERRORS as err:
        raise BagError(f"cannot read bag {path}: {type(err).__name__}: {err}") from err


def _topic_types(reader: AnyReader) -> dict[str, str | None]:
    return {topic: info.msgtype for topic, info in reader.topics.items()}


def pointcloud_topics(path: Path | str) -> list[str]:
    """Sorted names of the topics of type sensor_msgs/PointCloud2 in the bag at ``path``."""
    with _open_reader(path) as reader:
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
) -> Iterator[BagCloud | MalformedCloud]:
    """Decoded PointCloud2 messages of ``topic`` in bag order, from message index ``start`` to ``end``
    (exclusive), every ``every``-th one.

    With ``topic=None`` the bag's only PointCloud2 topic is used; a BagError lists the topics when
    there is none or more than one. A malformed cloud raises BagError naming its index
    (``on_error="raise"``), or is yielded as a :class:`MalformedCloud` and reading goes on
    (``on_error="report"``).
    """
    if on_error not in ON_ERROR_CHOICES:
        raise BagError(f"on_error is {on_error!r}; expected one of {list(ON_ERROR_CHOICES)}")
    if every < 1 or (start is not None and start < 0) or (end is not None and end < 0):
        raise BagError(f"invalid selection start={start}, end={end}, every={every} (indices >= 0, every >= 1)")
    with _open_reader(path) as reader:
        chosen = _choose_pointcloud_topic(reader, path, topic)
        connections = [c for c in reader.connections if c.topic == chosen]
        selected = islice(enumerate(reader.messages(connections=connections)), start, end, every)
        for index, (connection, _, rawdata) in selected:
            msg = reader.deserialize(rawdata, connection.msgtype)
            stamp_ns, frame_id = stamp_ns_of(msg.header), msg.header.frame_id
            try:
                cloud = decode_pointcloud2(msg)
            except PointCloud2Error as err:
                if on_error == "raise":
                    raise BagError(f"{path}: message {index} on {chosen}: {err}") from err
                yield MalformedCloud(topic=chosen, index=index, stamp_ns=stamp_ns, frame_id=frame_id, error=str(err))
                continue
            yield BagCloud(topic=chosen, stamp_ns=stamp_ns, frame_id=frame_id, cloud=cloud)


def count_messages(path: Path | str, topic: str) -> int:
    """Number of messages on ``topic`` in the bag; BagError listing the topics when it is absent."""
    with _open_reader(path) as reader:
        topics = reader.topics
        if topic not in topics:
            raise BagError(f"{path}: no topic {topic!r}; topics: {', '.join(sorted(topics))}")
        return int(topics[topic].msgcount)


def iter_messages(path: Path | str, topics: Iterable[str] | None = None) -> Iterator[tuple[str, str, int, Any]]:
    """(topic, msgtype, bag receive stamp in ns, deserialised message) of every message, in bag time order.

    ``topics`` restricts the topics read; a topic not in the bag raises BagError.
    """
    with _open_reader(path) as reader:
        connections = reader.connections
        if topics is not None:
            wanted = set(topics)
            if missing := wanted - set(reader.topics):
                raise BagError(f"{path}: no topic(s) {sorted(missing)}; topics: {', '.join(sorted(reader.topics))}")
            connections = [c for c in connections if c.topic in wanted]
        if not connections:
            return
        for connection, stamp_ns, rawdata in reader.messages(connections=connections):
            yield connection.topic, connection.msgtype, stamp_ns, reader.deserialize(rawdata, connection.msgtype)


class BagWriter:
    """Writes rosbags (Jazzy typestore) messages to a new rosbag2 bag (version 9, mcap or sqlite3).

    Use as a context manager. A topic's connection is created on its first write from the
    message's ``__msgtype__``; topics named in ``transient_local_topics`` (default /tf_static) are
    offered with transient-local durability so that a replay latches them.
    """

    def __init__(
        self,
        path: Path | str,
        storage: str = "mcap",
        transient_local_topics: Iterable[str] = ("/tf_static",),
    ) -> None:
        if storage not in STORAGE_PLUGINS:
            raise BagError(f"unknown storage {storage!r}; use one of {sorted(STORAGE_PLUGINS)}")
        self.path = Path(path)
        self.storage = storage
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
            except (WriterError, OSError) as err:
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
