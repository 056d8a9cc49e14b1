"""Read what is there of a truncated MCAP file (a recording cut off before its summary).

rosbags' MCAP reader needs the footer and summary at the end of the file, so
a recording that was killed (power loss, a full disk) does not open. The
records before the cut are intact, though: the official ``mcap`` package's
:class:`~mcap.reader.NonSeekingReader` reads them in file order (schemas,
channels, messages, and chunks: uncompressed, zstd or lz4; nothing is
sorted, ``log_time_order=False``), and this module stops with
:class:`TruncatedMcapError` at the first incomplete record, naming the byte
where that record starts.

The ``mcap`` reader does not see a cut by itself: a short read at the end
of the file comes back as a short message or chunk body. So the file is
read through :class:`_CutAware`, which raises at the first read that the
file cannot fill and knows where the record being read began.

:class:`RecoveredMcap` offers the small part of ``AnyReader``'s interface
that :class:`service.ros2.bag.Bag` uses (``connections``, ``messages``,
``deserialize``, ``start_time``, ``end_time``, ``close``).
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO, Final

from service.ros2.recovered import RecoveredConnection, RecoveredRecording, TruncatedRecordingError

__all__ = ["MAGIC", "RecoveredMcap", "TruncatedMcapError"]

MAGIC: Final = b"\x89MCAP0\r\n"
_MAX_RECORD: Final = 1 << 34  # 16 GiB: a larger length is a corrupt header, not a record


class TruncatedMcapError(TruncatedRecordingError):
    """The file ends (or breaks) inside a record: ``offset`` is where the bad record starts."""


class _CutAware:
    """A read-only binary file that raises :class:`TruncatedMcapError` on a short read.

    ``record_start`` is where the record being read begins. The ``mcap``
    stream reader reads each top-level record as a one-byte opcode, an
    eight-byte length, then the body (chunk contents are parsed from memory,
    not from here); the one-byte read at the offset where the previous
    record's length says the next begins is an opcode.
    """

    def __init__(self, f: BinaryIO) -> None:
        self._f = f
        self._size = os.fstat(f.fileno()).st_size
        self.pos = 0
        self.record_start = 0
        self.ended_cleanly = False
        self._next = len(MAGIC)  # where the next record begins
        self._in_header = False

    def read(self, n: int = -1) -> bytes:
        at_opcode = n == 1 and self.pos == self._next
        if at_opcode:
            self.record_start = self.pos
        # Never more than the file holds: a damaged length must not allocate gigabytes.
        data = self._f.read(min(n, max(0, self._size - self.pos)) if n > 0 else n)
        if n > 0 and len(data) < n:
            if not data and at_opcode:
                self.ended_cleanly = True  # at a record boundary: the mcap reader's EndOfFile
                return data
            got = self.pos + len(data) - self.record_start
            raise TruncatedMcapError(
                self.record_start, f"the file ends inside a record ({got} bytes of it)"
            )
        self.pos += len(data)
        if self._in_header and n == 8:
            self._next = self.pos + int.from_bytes(data, "little")
        self._in_header = at_opcode
        return data


def _zstd_errors() -> tuple[type[Exception], ...]:
    try:
        import zstandard  # the mcap package's zstd
    except ImportError:  # pragma: no cover
        return ()
    return (zstandard.ZstdError,)


class RecoveredMcap(RecoveredRecording):
    """The complete messages of a (truncated) MCAP file, read in file order.

    ``connections`` holds the channels that have a message before the cut.
    """

    def __init__(self, path: Path) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self.connections: list[RecoveredConnection] = []
        self._by_id: dict[int, RecoveredConnection] = {}
        self._schemas_seen: set[int] = set()
        self.start_time = 0
        self.end_time = 0
        self.truncation: str | None = None
        self.messages_before_cut = 0
        with path.open("rb") as f:
            if f.read(8) != MAGIC:
                msg = "not an MCAP file (bad magic)"
                raise ValueError(msg)
        self._scan()

    def _register(self, name: str, text: str) -> None:
        """Types the default store lacks, from the schema's own definitions (best effort)."""
        from rosbags.typesys import get_types_from_msg

        sep = "=" * 80
        types: dict[str, Any] = {}
        parts = text.split(sep)
        try:
            types.update(get_types_from_msg(parts[0], name))
            for part in parts[1:]:
                head, _, body = part.strip().partition("\n")
                if head.startswith("MSG: "):
                    types.update(get_types_from_msg(body, head[5:].strip()))
            self.typestore.register(types)
        except Exception:  # an unparsable schema only means its messages are skipped
            return

    def _connection(self, schema: Any, channel: Any) -> RecoveredConnection:
        conn = self._by_id.get(channel.id)
        if conn is not None:
            return conn
        name = schema.name if schema is not None else ""
        if schema is not None and schema.id not in self._schemas_seen:
            self._schemas_seen.add(schema.id)
            if schema.encoding == "ros2msg" and name not in self.typestore.fielddefs:
                self._register(name, schema.data.decode("utf-8", "replace"))
        if "/msg/" not in name and name.count("/") == 1:
            name = name.replace("/", "/msg/")
        conn = RecoveredConnection(id=channel.id, topic=channel.topic, msgtype=name)
        self._by_id[channel.id] = conn
        self.connections.append(conn)
        return conn

    def _stream(
        self, wanted: set[int] | None, *, count: bool = False
    ) -> Iterator[tuple[RecoveredConnection, int, bytes]]:
        from mcap.exceptions import EndOfFile, McapError, RecordLengthLimitExceeded
        from mcap.reader import NonSeekingReader

        broken: tuple[type[BaseException], ...] = (
            McapError, ValueError, struct.error, RuntimeError, *_zstd_errors(),
        )  # fmt: skip
        with self.path.open("rb") as raw:
            f: Any = _CutAware(raw)  # a file to the reader: it only calls read()
            # CRCs checked: a damaged chunk ends the reading there, not as garbage messages.
            reader = NonSeekingReader(f, validate_crcs=True, record_size_limit=_MAX_RECORD)
            try:
                for schema, channel, message in reader.iter_messages(log_time_order=False):
                    conn = self._connection(schema, channel)
                    if count:
                        conn.msgcount += 1
                    if wanted is None or conn.id in wanted:
                        yield conn, message.log_time, message.data
            except EndOfFile:
                if not f.ended_cleanly:
                    msg = "the file ends inside a record"
                    raise TruncatedMcapError(f.record_start, msg) from None
                return  # cut at a record boundary: everything before it is whole
            except RecordLengthLimitExceeded:
                raise TruncatedMcapError(
                    f.record_start, "a record claims more than 16 GiB (corrupt header)"
                ) from None
            except broken as exc:
                # A damaged record: bad CRC, string, schema reference or compressed frame
                # (lz4 raises RuntimeError, zstandard its ZstdError).
                why = f"{type(exc).__name__}: {exc}"
                raise TruncatedMcapError(f.record_start, f"a broken record ({why})") from None

    def deserialize(self, raw: bytes | memoryview, msgtype: str) -> object:
        return self.typestore.deserialize_cdr(raw, msgtype)
