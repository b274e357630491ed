"""Approximate-time pairing of two message streams (source, target) by header stamp.

Each stream is assumed to arrive in stamp order. A new item is paired at once with the queued
item of the other stream whose stamp is closest, when that one is within ``slop_s``; queued items
older than a paired one, items that no future item can match (older than the newest stamp of the
other stream minus the slop) and items pushed out of a full queue are dropped and counted. A stamp
that goes back in time (a bag replay restarting) clears both queues.
"""

from __future__ import annotations

from collections import deque
from typing import Any

from msg_tools.messages import NANOSECONDS_PER_SECOND, MessageError


class _Stream:
    def __init__(self, queue_size: int) -> None:
        self.queue: deque[tuple[int, Any]] = deque()
        self.queue_size = queue_size
        self.latest_ns: int | None = None


class ApproxTimePairer:
    """Pairs source and target items whose stamps (ns) differ by at most ``slop_s`` seconds."""

    def __init__(self, slop_s: float, queue_size: int = 5) -> None:
        if not slop_s >= 0:
            raise MessageError(f"slop_s must be non-negative, got {slop_s}")
        if queue_size < 1:
            raise MessageError(f"queue_size must be at least 1, got {queue_size}")
        self.slop_ns = round(slop_s * NANOSECONDS_PER_SECOND)
        self._source = _Stream(queue_size)
        self._target = _Stream(queue_size)
        self.dropped = 0

    def reset(self) -> None:
        """Forget every queued item (not counted as dropped) and the stamp history."""
        for stream in (self._source, self._target):
            stream.queue.clear()
            stream.latest_ns = None

    def push_source(self, stamp_ns: int, item: Any) -> tuple[Any, Any] | None:
        """Offer a source item; returns (source_item, target_item) when it completes a pair."""
        return self._push(self._source, self._target, int(stamp_ns), item)

    def push_target(self, stamp_ns: int, item: Any) -> tuple[Any, Any] | None:
        """Offer a target item; returns (source_item, target_item) when it completes a pair."""
        pair = self._push(self._target, self._source, int(stamp_ns), item)
        return None if pair is None else (pair[1], pair[0])

    def _push(self, own: _Stream, other: _Stream, stamp_ns: int, item: Any) -> tuple[Any, Any] | None:
        if own.latest_ns is not None and stamp_ns < own.latest_ns:
            self.reset()
        own.latest_ns = stamp_ns
        self._drop_while(other, lambda queued_ns: queued_ns < stamp_ns - self.slop_ns)
        best = min(other.queue, key=lambda entry: abs(entry[0] - stamp_ns), default=None)
        if best is not None and abs(best[0] - stamp_ns) <= self.slop_ns:
            self._drop_while(other, lambda queued_ns: queued_ns < best[0])
            other.queue.popleft()
            self._drop_while(own, lambda queued_ns: queued_ns <= stamp_ns)
            return item, best[1]
        own.queue.append((stamp_ns, item))
        if len(own.queue) > own.queue_size:
            own.queue.popleft()
            self.dropped += 1
        return None

    def _drop_while(self, stream: _Stream, is_stale: Any) -> None:
        while stream.queue and is_stale(stream.queue[0][0]):
            stream.queue.popleft()
            self.dropped += 1
