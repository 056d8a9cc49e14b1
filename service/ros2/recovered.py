"""What the recovering readers of cut-off recordings share (MCAP and ROS 1).

A recording cut off before its end (no summary, no index) is read record by
record in file order up to the cut. Both readers stand in for the part of
rosbags' ``AnyReader`` that :class:`service.ros2.bag.Bag` uses: connections
with message counts, ``messages(connections, start, stop)`` and
``deserialize``.
"""

from __future__ import annotations

import abc
from collections.abc import Collection, Iterator
from dataclasses import dataclass
from typing import Any

__all__ = ["RecoveredConnection", "RecoveredRecording", "TruncatedRecordingError"]


class TruncatedRecordingError(Exception):
    """The file ends (or breaks) inside a record: ``offset`` is where that record starts."""

    def __init__(self, offset: int, reason: str) -> None:
        super().__init__(f"{reason} at byte {offset}")
        self.offset = offset


@dataclass(slots=True)
class RecoveredConnection:
    """Stands in for rosbags' Connection: the fields Bag reads."""

    id: int
    topic: str
    msgtype: str
    msgcount: int = 0


class RecoveredRecording(abc.ABC):
    """Messages of a recording read in file order, as ``(connection, log time ns, raw)``."""

    @abc.abstractmethod
    def _stream(
        self, wanted: set[int] | None, *, count: bool = False
    ) -> Iterator[tuple[RecoveredConnection, int, bytes]]:
        """Every complete message of the connections ``wanted`` (None: all), in file order."""

    @abc.abstractmethod
    def deserialize(self, raw: bytes | memoryview, msgtype: str) -> object: ...

    def _scan(self) -> None:
        """Read the file once: count each connection's messages, find the time span and
        where the recording was cut (``truncation``, None when it is whole)."""
        first: int | None = None
        last: int | None = None
        self.truncation: str | None = None
        self.messages_before_cut = 0
        try:
            for _conn, t, _data in self._stream(None, count=True):
                first = t if first is None else min(first, t)
                last = t if last is None else max(last, t)
                self.messages_before_cut += 1
        except TruncatedRecordingError as exc:
            self.truncation = str(exc)
        self.start_time = first or 0
        self.end_time = (last or 0) + 1

    # -- the AnyReader subset ---------------------------------------------------------------
    def messages(
        self,
        connections: Collection[Any] = (),
        start: int | None = None,
        stop: int | None = None,
    ) -> Iterator[tuple[RecoveredConnection, int, bytes]]:
        wanted = {c.id for c in connections} if connections else None
        for conn, t, data in self._stream(wanted):
            if stop is not None and t >= stop:
                if t >= stop + 1_000_000_000:
                    return  # file order is (nearly) log-time order: nothing earlier follows
                continue
            if start is not None and t < start:
                continue
            yield conn, t, data

    def close(self) -> None:  # noqa: B027 -- a no-op on purpose, not for subclasses to fill
        """Nothing stays open between reads."""
