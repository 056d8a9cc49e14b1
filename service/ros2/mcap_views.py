"""A rosbag2 MCAP bag's messages as views of the mapped file, in rosbags' order.

``rosbags``' MCAP reader (``rosbags/rosbag2/storage_mcap.py``, ``msgsrc``)
reads each chunk into a new ``bytes``, then copies every record out of it with
``BytesIO.read`` twice: three copies of a 6 MB scan, two of them holding the
GIL. ``travmap bench bag`` measured its ``read`` stage at 4.1-4.6 CPU ms a
128 x 1024 scan, the largest of the reader thread's, and the copies under the
GIL stalled the mapping thread beside it.

:func:`view_messages` yields the same messages as ``AnyReader.messages`` (the
same connections, log times, order and bytes) with each payload a
``memoryview`` of an ``mmap`` of the file: no copy of an uncompressed chunk at
all. It follows ``msgsrc`` step by step: the chunks that can hold a wanted
message in time order, each read only when the merge reaches its start time;
within a chunk the wanted messages sorted by log time; across chunks a merge
on (log time, chunk offset); the chunk's CRC-32 checked when it has one
(``zlib.crc32`` releases the GIL); compressed chunks decompressed by rosbags'
own ``decompress``. A rosbag2 directory reads its files one after the other
and maps connections by topic, type and serialisation, as rosbags'
``DirectoryReader.messages`` does.

Only what it can read exactly: one rosbag2 bag whose every file is an indexed
MCAP file (chunks listed in its summary) and whose messages are not
compressed one by one. Anything else (SQLite, ROS 1, unindexed MCAP,
per-message compression) returns None and rosbags reads it as before.
A malformed chunk raises rosbags' ``ReaderError`` with rosbags' words, so the
caller's translation to ``BagError`` is unchanged.
"""

from __future__ import annotations

import heapq
import mmap
import struct
import zlib
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import Any

__all__ = ["view_messages"]

_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")
_MSG_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_OP_MESSAGE = 0x05
# A chunk record: opcode (1) + length (8), then start, end and uncompressed size
# (3 x 8), the uncompressed CRC (4), the compression string (4 + n) and the
# records' length (8): rosbags reads the CRC at +9+24 and the records at +9+40+n.
_CRC_AT = 9 + 24
_RECORDS_AT = 9 + 40


def view_messages(
    reader: Any, connections: Collection[Any], start: int | None, stop: int | None
) -> Iterator[tuple[Any, int, memoryview]] | None:
    """``reader.messages(connections=..., start=..., stop=...)`` of a rosbags
    ``AnyReader`` with views for payloads, or None where only rosbags can read it."""
    from rosbags.rosbag2 import Reader as Reader2
    from rosbags.rosbag2.storage_mcap import McapReader

    readers = getattr(reader, "readers", None)
    if not readers or len(readers) != 1 or not isinstance(readers[0], Reader2):
        return None
    bag = readers[0]
    outer = bag.storage
    if isinstance(outer, McapReader):
        # A bare .mcap file: its connections are the storage's own (ids = channel ids).
        plan = [(outer, {c.id: c for c in connections})]
    else:
        if getattr(bag, "compression_mode", "") == "message" or not hasattr(outer, "storages"):
            return None
        plan = [(st, _connmap(st, connections)) for st in outer.storages]
    if not all(isinstance(st, McapReader) and st.chunks for st, _ in plan):
        return None
    return _chain(plan, start, stop)


def _connmap(storage: Any, connections: Collection[Any]) -> dict[int, Any]:
    """rosbags' ``DirectoryReader.messages`` mapping: storage connection id -> the
    caller's connection of the same topic, type and serialisation (digest if both)."""
    out: dict[int, Any] = {}
    for x in storage.connections:
        for y in connections:
            if (
                y.topic == x.topic
                and y.msgtype == x.msgtype
                and y.ext == x.ext
                and (not x.digest or not y.digest or y.digest == x.digest)
            ):
                out[x.id] = y
                break
    return out


def _chain(
    plan: list[tuple[Any, dict[int, Any]]], start: int | None, stop: int | None
) -> Iterator[tuple[Any, int, memoryview]]:
    for storage, connmap in plan:
        if connmap:
            yield from _storage_views(storage, connmap, start, stop)


def _storage_views(
    storage: Any, channels: dict[int, Any], start: int | None, stop: int | None
) -> Iterator[tuple[Any, int, memoryview]]:
    """One MCAP file's wanted messages (``McapReader.messages``' chunked path)."""
    with Path(storage.path).open("rb") as f:
        # The map outlives the file object; the views keep it alive, not a close.
        data = memoryview(mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ))
    sources = [
        _chunk_source(data, ch, channels, *_limits(ch, start, stop))
        for ch in storage.chunks
        if (start is None or start < ch.message_end_time + 1)
        and (stop is None or ch.message_start_time < stop)
        and any(ch.channel_count.get(cid, 0) for cid in channels)
    ]
    for t, offset, conn, payload in heapq.merge(*sources, key=lambda m: (m[0], m[1])):
        if offset and payload is not None:  # not a chunk's start marker
            yield conn, t, payload


def _limits(chunk: Any, start: int | None, stop: int | None) -> tuple[int, int]:
    """The log-time window [start, stop) (ns) a chunk's messages are kept in (msgsrc's)."""
    lo = chunk.message_start_time if start is None else start
    return lo, chunk.message_end_time + 1 if stop is None else stop


def _chunk_source(
    data: memoryview, chunk: Any, channels: dict[int, Any], start: int, stop: int
) -> Iterator[tuple[int, int, Any, memoryview | None]]:
    """A chunk's wanted messages sorted by log time, after a marker at its start time
    (the merge opens the chunk only when it gets there, as ``msgsrc`` does)."""
    from rosbags.rosbag2.errors import ReaderError
    from rosbags.rosbag2.storage_mcap import decompress

    yield chunk.message_start_time, 0, None, None
    at = chunk.chunk_start_offset
    body = at + _RECORDS_AT + len(chunk.compression)
    if body + chunk.compressed_size > len(data):
        msg = (
            f"Truncated record at offset {body}: expected {chunk.compressed_size} bytes, "
            f"got {max(len(data) - body, 0)}."
        )
        raise ReaderError(msg)
    (crc,) = _U32.unpack_from(data, at + _CRC_AT)
    raw = data[body : body + chunk.compressed_size]
    if chunk.compression:
        raw = memoryview(decompress(bytes(raw), chunk.compression, chunk.uncompressed_size, crc))
    else:
        if len(raw) != chunk.uncompressed_size:
            msg = f"Chunk size mismatch: expected {chunk.uncompressed_size} bytes, got {len(raw)}."
            raise ReaderError(msg)
        if crc and zlib.crc32(raw) != crc:
            msg = "Chunk checksum mismatch."
            raise ReaderError(msg)
    found: list[tuple[int, int, Any, memoryview]] = []
    pos, end = 0, len(raw)
    while pos < end:
        if pos + 9 > end:
            msg = f"Truncated record at offset {pos}: expected 9 bytes, got {end - pos}."
            raise ReaderError(msg)
        op = raw[pos]
        (size,) = _U64.unpack_from(raw, pos + 1)
        rec = pos + 9
        pos = rec + size
        if pos > end:
            msg = f"Truncated record at offset {rec}: expected {size} bytes, got {end - rec}."
            raise ReaderError(msg)
        if op != _OP_MESSAGE:
            continue
        if size < _MSG_HEAD.size:
            msg = f"Truncated record at offset {rec}: expected {_MSG_HEAD.size} bytes, got {size}."
            raise ReaderError(msg)
        channel, _, log_time, _ = _MSG_HEAD.unpack_from(raw, rec)
        if start <= log_time < stop and channel in channels:
            found.append(
                (log_time, chunk.chunk_start_offset, channels[channel], raw[rec + 22 : pos])
            )
    found.sort(key=lambda m: m[0])  # stable, as msgsrc's sorted()
    yield from found
