"""Reading what can be read from a damaged bag: rosbag2 mcap or sqlite3 files, or ROS 1 bags, cut short or overwritten.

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
- **ROS 1** (.bag): the records are scanned from the start without the index at the end
  (:mod:`msg_tools.recovery.rosbag1`), chunk by chunk.

Messages come in file order (a healthy bag's order for a bag recorded in time order); types come
from the ROS 2 Jazzy typestore. What was skipped and why is added to a :class:`ReadReport`, with
the count that ``metadata.yaml`` promised when the bag has one.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from msg_tools.messages import jazzy_typestore
from msg_tools.recovery.damage import BagDamageError, ReadReport, RecoveredConnection
from msg_tools.recovery.mcap import McapFile
from msg_tools.recovery.rosbag1 import Ros1File
from msg_tools.recovery.sqlite import SqliteFile

STORES = {".mcap": McapFile, ".db3": SqliteFile, ".bag": Ros1File}


@dataclass(frozen=True)
class RecoveredTopic:
    """Message type and the number of messages readable for one topic."""

    msgtype: str
    msgcount: int


def storage_files(path: Path) -> list[Path]:
    """The mcap / sqlite3 files of a rosbag2 folder, or a ROS 1 .bag / mcap / sqlite3 file itself;
    empty for anything else."""
    if path.is_file():
        return [path] if path.suffix in STORES else []
    if path.is_dir():
        return sorted(child for child in path.iterdir() if child.suffix in STORES and child.suffix != ".bag")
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
        self._stores = [STORES[file.suffix](file) for file in self.files]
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

    def close(self) -> None:
        """Release the storage files."""
        for store in self._stores:
            store.close()

    def deserialize(self, rawdata: bytes, msgtype: str) -> Any:
        """Deserialise ``rawdata`` of ``msgtype``: ROS 1 bytes with the bag's own definitions, CDR with
        the Jazzy typestore."""
        if isinstance(self._stores[0], Ros1File):
            return self._stores[0].deserialize(rawdata, msgtype)
        return self.typestore.deserialize_cdr(rawdata, msgtype)
