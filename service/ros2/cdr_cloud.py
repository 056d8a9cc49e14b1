"""A ``sensor_msgs/msg/PointCloud2`` read straight from its CDR bytes: the points stay a view.

rosbags' deserialiser builds the whole message object (header, ``PointField``
objects, the ``data`` array) through generated Python code; for a 6 MB scan
that is cheap next to the points, but it is still a pass of Python per
message that a bag reader pays 10 times a second. A PointCloud2 has a fixed
shape: this module parses the few header fields by hand (``struct`` at the
CDR alignment) and leaves ``data`` as a ``uint8`` view of the bag's buffer at
its offset, no copy. The result has the attributes
:func:`service.ros2.convert.cloud_from_ros` reads (``header.stamp.sec``,
``fields[k].offset``, ``point_step``, ``data``, ...), so the conversion that
follows is the same code either way.

The wire format (OMG XCDR1, plain CDR, as rmw and rosbag2 write it): a 4-byte
encapsulation header (``00 01`` little-endian, ``00 00`` big-endian, then two
option bytes), after which every primitive is aligned to its size relative to
the end of that header. PointCloud2 is::

    std_msgs/Header header     int32 sec, uint32 nanosec, string frame_id
    uint32 height, uint32 width
    sensor_msgs/PointField[] fields    uint32 n; n x (string name, uint32 offset,
                                       uint8 datatype, uint32 count)
    bool is_bigendian, uint32 point_step, uint32 row_step
    uint8[] data                        uint32 n; n bytes
    bool is_dense

A string is a uint32 length that counts its terminating NUL, then the bytes.
Anything that does not fit (a length past the end, a missing NUL, not CDR)
raises :class:`~service.ros2.errors.ConversionError`; the bag reader then
falls back to rosbags, which reports the message as undecodable as before.
Only rosbag2's CDR is parsed here; a ROS 1 bag's wire format goes through
rosbags.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from service.ros2.errors import ConversionError

__all__ = ["CdrHeader", "CdrPointCloud2", "CdrPointField", "CdrStamp", "pointcloud2_from_cdr"]

_LE: Final = (struct.Struct("<I"), struct.Struct("<iI"), struct.Struct("<II"))
_BE: Final = (struct.Struct(">I"), struct.Struct(">iI"), struct.Struct(">II"))


@dataclass(frozen=True, slots=True)
class CdrStamp:
    """``builtin_interfaces/Time``: seconds and nanoseconds."""

    sec: int
    nanosec: int


@dataclass(frozen=True, slots=True)
class CdrHeader:
    """``std_msgs/Header``."""

    stamp: CdrStamp
    frame_id: str


@dataclass(frozen=True, slots=True)
class CdrPointField:
    """``sensor_msgs/PointField``: name, byte offset in a point, datatype code, count."""

    name: str
    offset: int
    datatype: int
    count: int


@dataclass(frozen=True, slots=True)
class CdrPointCloud2:
    """A PointCloud2 with the attributes of rosbags' message; ``data`` a uint8 view of the
    buffer it was read from (read-only where the buffer is)."""

    header: CdrHeader
    height: int
    width: int
    fields: tuple[CdrPointField, ...]
    is_bigendian: bool
    point_step: int
    row_step: int
    data: npt.NDArray[np.uint8]
    is_dense: bool


def _short(what: str, at: int, need: int, size: int) -> ConversionError:
    return ConversionError(
        f"PointCloud2 CDR: {what} needs bytes {at}..{at + need}, the message has {size}"
    )


def _align4(p: int) -> int:
    """``p`` rounded up to a multiple of 4 from the end of the encapsulation header."""
    return p + (-p & 3)  # the header is 4 bytes: aligned to 4 from 0 is aligned from 4


class _Reader:
    """A cursor over CDR bytes (the slow path: a fields list not seen before)."""

    __slots__ = ("buf", "pos", "size", "u32")

    def __init__(self, buf: memoryview, pos: int, u32: struct.Struct) -> None:
        self.buf, self.pos, self.size, self.u32 = buf, pos, buf.nbytes, u32

    def uint(self, what: str) -> int:
        pos = _align4(self.pos)
        if pos + 4 > self.size:
            raise _short(what, pos, 4, self.size)
        (v,) = self.u32.unpack_from(self.buf, pos)
        self.pos = pos + 4
        return int(v)

    def byte(self, what: str) -> int:
        if self.pos + 1 > self.size:
            raise _short(what, self.pos, 1, self.size)
        v = self.buf[self.pos]
        self.pos += 1
        return int(v)

    def string(self, what: str) -> str:
        n = self.uint(f"{what}'s length")
        pos = self.pos
        if n == 0 or pos + n > self.size:
            raise _short(what, pos, max(n, 1), self.size)
        if self.buf[pos + n - 1] != 0:
            msg = f"PointCloud2 CDR: {what} is not NUL-terminated"
            raise ConversionError(msg)
        try:
            s = bytes(self.buf[pos : pos + n - 1]).decode()
        except UnicodeDecodeError as exc:
            raise ConversionError(f"PointCloud2 CDR: {what} is not UTF-8: {exc}") from None
        self.pos = pos + n
        return s


# The last fields list parsed, by its bytes: a topic's clouds all share one, so the
# usual message costs a comparison of ~200 bytes instead of ~40 parsing steps.
_fields_cache: dict[tuple[bool, bytes], tuple[tuple[CdrPointField, ...], int]] = {}
_FIELDS_CACHE_MAX: Final = 64


def _parse_fields(r: _Reader, little: bool) -> tuple[tuple[CdrPointField, ...], int]:
    """The fields list at ``r.pos`` (its count aligned to 4), and its byte length."""
    start = _align4(r.pos)
    n_fields = r.uint("fields' length")
    if n_fields > (r.size - r.pos) // 13:  # each field takes at least 13 bytes
        msg = f"PointCloud2 CDR: {n_fields} fields cannot fit in {r.size} bytes"
        raise ConversionError(msg)
    fields = []
    for k in range(n_fields):
        name = r.string(f"fields[{k}].name")
        offset = r.uint(f"fields[{k}].offset")
        datatype = r.byte(f"fields[{k}].datatype")
        count = r.uint(f"fields[{k}].count")
        fields.append(CdrPointField(name, offset, datatype, count))
    return tuple(fields), r.pos - start


def pointcloud2_from_cdr(raw: Any) -> CdrPointCloud2:
    """Parse one serialised PointCloud2 (bytes, bytearray, memoryview or a uint8 array).

    ``data`` is a view of ``raw`` (which must stay alive and unchanged while it is
    used); everything else is copied out. Raises ConversionError for bytes that are
    not a whole CDR PointCloud2.
    """
    buf = memoryview(raw)
    if buf.ndim != 1 or buf.itemsize != 1:
        buf = buf.cast("B")
    size = buf.nbytes
    if size < 4 or buf[0] != 0 or buf[1] not in (0, 1):
        head = bytes(buf[:4]).hex(" ")
        msg = f"PointCloud2 CDR: not a plain CDR encapsulation (first bytes {head or 'none'})"
        raise ConversionError(msg)
    # Offsets are from the start of the buffer; CDR aligns from the end of the
    # 4-byte encapsulation header, which for 4-byte alignment is the same.
    little = buf[1] == 1
    u32, i32u32, u32u32 = _LE if little else _BE
    r = _Reader(buf, 4, u32)
    if size < 12:
        raise _short("header.stamp", 4, 8, size)
    sec, nanosec = i32u32.unpack_from(buf, 4)
    r.pos = 12
    frame = r.string("header.frame_id")
    pos = _align4(r.pos)
    if pos + 8 > size:
        raise _short("height, width", pos, 8, size)
    height, width = u32u32.unpack_from(buf, pos)
    pos += 8  # aligned: the fields' count starts here
    fields: tuple[CdrPointField, ...] | None = None
    for (endian, block), (known, length) in _fields_cache.items():
        if endian == little and buf[pos : pos + length] == block:
            fields, r.pos = known, pos + length
            break
    if fields is None:
        r.pos = pos
        fields, length = _parse_fields(r, little)
        if len(_fields_cache) >= _FIELDS_CACHE_MAX:
            _fields_cache.clear()
        _fields_cache[little, bytes(buf[pos : pos + length])] = (fields, length)
    bigendian = r.byte("is_bigendian")
    point_step = r.uint("point_step")
    row_step = r.uint("row_step")
    n_data = r.uint("data's length")
    pos = r.pos
    if pos + n_data > size:
        raise _short("data", pos, n_data, size)
    data = np.frombuffer(buf, dtype=np.uint8, count=n_data, offset=pos)
    r.pos = pos + n_data
    dense = r.byte("is_dense")
    return CdrPointCloud2(
        header=CdrHeader(CdrStamp(int(sec), int(nanosec)), frame),
        height=int(height), width=int(width), fields=fields,
        is_bigendian=bool(bigendian), point_step=point_step, row_step=row_step,
        data=data, is_dense=bool(dense),
    )  # fmt: skip
