"""What a read of a damaged bag lost, and the names the recovery readers share."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from msg_tools.errors import InputError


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


class RecordDamage(Exception):
    """Internal to the storage readers: a record that cannot be parsed, at a byte ``offset`` of the
    data being scanned (a file, or a chunk's records)."""

    def __init__(self, offset: int, why: str) -> None:
        super().__init__(f"offset {offset}: {why}")
        self.offset = offset


@dataclass(frozen=True)
class RecoveredConnection:
    """A topic of a damaged bag: storage id (channel or topic id), name and message type."""

    id: int
    topic: str
    msgtype: str
