"""Read what is there of an unindexed ROS 1 bag (``rosbag record`` killed: ``.bag.active``).

A ROS 1 bag keeps its index (connections, chunk infos) at the end, written on
close; a recording that was cut off has none, and rosbags refuses it
("reindex before reading"). Its records are intact up to the cut, though:
this module reads them in file order — connection records (with their
message definitions, from which the types are built), chunks (none, bz2 or
lz4) and the messages inside — and stops with
:class:`TruncatedRos1Error` at the first incomplete record.

:class:`RecoveredRos1` offers the part of ``AnyReader``'s interface that
:class:`service.ros2.bag.Bag` uses, as :mod:`service.ros2.mcap_recover` does
for MCAP.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

from service.ros2.recovered import RecoveredConnection, RecoveredRecording, TruncatedRecordingError

__all__ = ["RecoveredRos1", "TruncatedRos1Error"]

_MSGDATA, _CHUNK, _CONNECTION = 2, 5, 7


class TruncatedRos1Error(TruncatedRecordingError):
    """The file ends (or breaks) inside a record: ``offset`` is where it starts."""


class RecoveredRos1(RecoveredRecording):
    """The complete records of an unindexed (or cut) ROS 1 bag, in file order."""

    def __init__(self, path: Path) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        self.typestore = get_typestore(Stores.EMPTY)
        self.connections: list[RecoveredConnection] = []
        self._by_id: dict[int, RecoveredConnection] = {}
        self.truncation: str | None = None
        self.messages_before_cut = 0
        with path.open("rb") as f:
            if not f.readline().startswith(b"#ROSBAG V2.0"):
                msg = "not a ROS 1 bag (bad magic line)"
                raise ValueError(msg)
        self._scan()

    def _records(self, f: BinaryIO, base: int) -> Iterator[tuple[int, Any, bytes]]:
        from rosbags.rosbag1.reader import Header, ReaderError, read_bytes, read_uint32

        while True:
            pos = base + f.tell()
            probe = f.read(1)
            if not probe:
                return
            f.seek(-1, io.SEEK_CUR)
            try:
                header = Header.read(f)
                data = read_bytes(f, read_uint32(f))
            except ReaderError as exc:
                raise TruncatedRos1Error(pos, f"an incomplete record ({exc})") from None
            yield pos, header, data

    def _connection(self, header: Any, data: bytes) -> None:
        from rosbags.rosbag1.reader import Header, normalize
        from rosbags.typesys import get_types_from_msg
        from rosbags.typesys.msg import normalize_msgtype

        cid = header.get_uint32("conn")
        if cid in self._by_id:
            return
        info = Header.read(io.BytesIO(len(data).to_bytes(4, "little") + data))
        msgtype = normalize_msgtype(info.get_string("type"))
        try:
            self.typestore.register(
                get_types_from_msg(info.get_string("message_definition"), msgtype)
            )
        except Exception:  # an unparsable definition only means its messages are skipped
            return
        conn = RecoveredConnection(
            id=cid, topic=normalize(header.get_string("topic")), msgtype=msgtype
        )
        self._by_id[cid] = conn
        self.connections.append(conn)

    def _stream(
        self, wanted: set[int] | None, *, count: bool = False
    ) -> Iterator[tuple[RecoveredConnection, int, bytes]]:
        from rosbags.rosbag1.reader import decompressors

        with self.path.open("rb") as f:
            f.readline()
            first = True
            for _pos, header, data in self._records(f, 0):
                if first:  # the bag header record (index_pos 0 when cut off)
                    first = False
                    continue
                op = header.get_uint8("op")
                if op == _CONNECTION:
                    self._connection(header, data)
                elif op == _MSGDATA:
                    yield from self._message(header, data, wanted, count=count)
                elif op == _CHUNK:
                    inner = decompressors[header.get_string("compression")](data)
                    for _p, h2, d2 in self._records(io.BytesIO(inner), 0):
                        op2 = h2.get_uint8("op")
                        if op2 == _CONNECTION:
                            self._connection(h2, d2)
                        elif op2 == _MSGDATA:
                            yield from self._message(h2, d2, wanted, count=count)

    def _message(
        self, header: Any, data: bytes, wanted: set[int] | None, *, count: bool
    ) -> Iterator[tuple[RecoveredConnection, int, bytes]]:
        conn = self._by_id.get(header.get_uint32("conn"))
        if conn is None:
            return
        if count:
            conn.msgcount += 1
        if wanted is None or conn.id in wanted:
            yield conn, header.get_time("time"), data

    def deserialize(self, raw: bytes | memoryview, msgtype: str) -> object:
        return self.typestore.deserialize_ros1(raw, msgtype)
