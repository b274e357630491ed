"""A rosbag2 sqlite3 file read row by row, whatever its damage (see :mod:`msg_tools.recovery`).

SQLite refuses a file shorter than its header says ("database disk image is malformed"), so the
file is opened through an apsw VFS that reads zeros past the cut: the pages that were lost then
read as damaged pages, and every row before them stays readable.
"""

from __future__ import annotations

import itertools
import struct
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import apsw

from msg_tools.recovery.damage import BagDamageError, ReadReport, RecoveredConnection

SQLITE_HEADER = 100
SQLITE_PROBE_LIMIT = 48  # ids past a damaged page are probed at L + 2**k, k < this
_VFS_NAMES = itertools.count()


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


class SqliteFile:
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
            self._vfs.unregister()
            raise BagDamageError(f"{path}: its topics table cannot be read ({error})") from error
        if path.stat().st_size < self._vfs.size:
            self.findings.append(f"{path.name}: cut short ({path.stat().st_size} of {self._vfs.size} bytes)")
        self.connections = [RecoveredConnection(key, name, msgtype) for key, name, msgtype in rows]
        self._rows = sorted(self._list_rows())  # (timestamp, id, topic id)
        names = {connection.id: connection.topic for connection in self.connections}
        self.counts = Counter(names.get(topic_id, "") for _, _, topic_id in self._rows)

    def close(self) -> None:
        """Close the database and unregister its VFS."""
        self._db.close()
        self._vfs.unregister()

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
