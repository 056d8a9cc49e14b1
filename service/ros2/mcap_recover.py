"""Read what is there of a truncated MCAP file (a recording cut off before its summary).

rosbags' MCAP reader needs the footer and summary at the end of the file, so
a recording that was killed (power loss, a full disk) does not open. The
records before the cut are intact, though: this module reads them in file
order — schemas, channels, messages, and chunks (uncompressed, zstd or lz4)
— and stops with :class:`TruncatedMcapError` at the first incomplete one.

:class:`RecoveredMcap` offers the small part of ``AnyReader``'s interface
that :class:`service.ros2.bag.Bag` uses (``connections``, ``messages``,
``deserialize``, ``start_time``, ``end_time``, ``close``).
"""

from __future__ import annotations

import io
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO, Final

from service.ros2.recovered import RecoveredConnection, RecoveredRecording, TruncatedRecordingError

__all__ = ["MAGIC", "RecoveredMcap", "TruncatedMcapError"]

MAGIC: Final = b"\x89MCAP0\r\n"
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_FOOTER = 0x03, 0x04, 0x05, 0x06, 0x02
_MAX_RECORD: Final = 1 << 34  # 16 GiB: a larger length is a corrupt header, not a record


class TruncatedMcapError(TruncatedRecordingError):
    """The file ends (or breaks) inside a record: ``offset`` is where the bad record starts."""


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    end = pos + 4 + n
    if end > len(buf):
        raise struct.error("string runs past its record")
    return buf[pos + 4 : end].decode("utf-8"), end


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        try:
            from compression import zstd  # type: ignore[import-not-found]  # Python >= 3.14
        except ImportError:
            from backports import zstd  # rosbags' dependency before 3.14
        out: bytes = zstd.decompress(data)
        return out
    if compression == "lz4":
        import lz4.frame  # type: ignore[import-untyped]

        out2: bytes = lz4.frame.decompress(data)
        return out2
    msg = f"unknown chunk compression {compression!r}"
    raise ValueError(msg)


def _records(f: BinaryIO, base: int = 0) -> Iterator[tuple[int, int, bytes]]:
    """(offset, opcode, content) of each complete record; TruncatedMcapError at a cut."""
    while True:
        pos = base + f.tell()
        head = f.read(9)
        if not head:
            return
        if len(head) < 9:
            raise TruncatedMcapError(pos, "the file ends inside a record header")
        op, n = head[0], struct.unpack_from("<Q", head, 1)[0]
        if n > _MAX_RECORD:
            raise TruncatedMcapError(pos, f"a record claims {n} bytes (corrupt header)")
        body = f.read(n)
        if len(body) < n:
            raise TruncatedMcapError(
                pos, f"the file ends inside a record ({len(body)} of {n} bytes)"
            )
        yield pos, op, body
        if op == _OP_FOOTER:
            return


class RecoveredMcap(RecoveredRecording):
    """The complete records of a (truncated) MCAP file, read in file order."""

    def __init__(self, path: Path) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self.connections: list[RecoveredConnection] = []
        self._by_id: dict[int, RecoveredConnection] = {}
        self._schemas: dict[int, tuple[str, str, str]] = {}
        self.start_time = 0
        self.end_time = 0
        self.truncation: str | None = None
        self.messages_before_cut = 0
        with path.open("rb") as f:
            if f.read(8) != MAGIC:
                msg = "not an MCAP file (bad magic)"
                raise ValueError(msg)
        self._scan()

    def _schema(self, body: bytes) -> None:
        (sid,) = struct.unpack_from("<H", body, 0)
        name, pos = _string(body, 2)
        encoding, pos = _string(body, pos)
        (n,) = struct.unpack_from("<I", body, pos)
        data = body[pos + 4 : pos + 4 + n].decode("utf-8", "replace")
        self._schemas[sid] = (name, encoding, data)
        if encoding == "ros2msg" and name not in self.typestore.fielddefs:
            self._register(name, data)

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

    def _channel(self, body: bytes) -> None:
        cid, sid = struct.unpack_from("<HH", body, 0)
        topic, _pos = _string(body, 4)
        name = self._schemas.get(sid, ("", "", ""))[0]
        if "/msg/" not in name and name.count("/") == 1:
            name = name.replace("/", "/msg/")
        if cid not in self._by_id:
            conn = RecoveredConnection(id=cid, topic=topic, msgtype=name)
            self._by_id[cid] = conn
            self.connections.append(conn)

    def _stream(
        self, wanted: set[int] | None, *, count: bool = False
    ) -> Iterator[tuple[RecoveredConnection, int, bytes]]:
        with self.path.open("rb") as f:
            f.seek(8)
            for _pos, op, body in _records(f):
                if op == _OP_SCHEMA:
                    self._schema(body)
                elif op == _OP_CHANNEL:
                    self._channel(body)
                elif op == _OP_MESSAGE:
                    yield from self._message(body, wanted, count=count)
                elif op == _OP_CHUNK:
                    _start, _end, size, _crc = struct.unpack_from("<QQQI", body, 0)
                    compression, pos = _string(body, 28)
                    (n,) = struct.unpack_from("<Q", body, pos)
                    inner = _decompress(compression, body[pos + 8 : pos + 8 + n], size)
                    for _p, op2, body2 in _records(io.BytesIO(inner)):
                        if op2 == _OP_SCHEMA:
                            self._schema(body2)
                        elif op2 == _OP_CHANNEL:
                            self._channel(body2)
                        elif op2 == _OP_MESSAGE:
                            yield from self._message(body2, wanted, count=count)

    def _message(
        self, body: bytes, wanted: set[int] | None, *, count: bool
    ) -> Iterator[tuple[RecoveredConnection, int, bytes]]:
        cid, _seq, log_time, _pub = struct.unpack_from("<HIQQ", body, 0)
        conn = self._by_id.get(cid)
        if conn is None:
            return
        if count:
            conn.msgcount += 1
        if wanted is None or cid in wanted:
            yield conn, log_time, body[22:]

    def deserialize(self, raw: bytes | memoryview, msgtype: str) -> object:
        return self.typestore.deserialize_cdr(raw, msgtype)
