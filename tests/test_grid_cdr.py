"""service/ros2/grid_cdr.py: OccupancyGrid/Update through rosbags' CDR, byte for byte today's.

Today's bytes are those of the hand-written encoders in service/ros2/occupancy.py
(which the bridge and the recorder use), frozen here as ``todays_*`` (a copy of
them, so the check keeps its meaning once occupancy.py imports grid_cdr's); the
rosbags-built messages must equal them for any size, origin, resolution, frame
and stamp, and refuse the same input.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.grid import GridSpec
from service.ros2 import grid_cdr, occupancy
from service.ros2.msgdefs import OCCUPANCY_GRID, OCCUPANCY_GRID_UPDATE, typestore


def _todays_header(stamp_ns: int, frame: str) -> bytearray:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    fid = frame.encode()
    return bytearray(
        b"\x00\x01\x00\x00" + struct.pack("<iII", sec, nsec, len(fid) + 1) + fid + b"\0"
    )


def _todays_align(buf: bytearray, n: int) -> None:
    buf += b"\x00" * (-(len(buf) - 4) % n)


def todays_grid_cdr(
    v: np.ndarray, spec: GridSpec, *, stamp_ns: int, frame: str | None = None
) -> bytes:
    """occupancy.py's hand encoder as of this commit (struct headers + the int8 cells)."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    buf = _todays_header(stamp_ns, frame or spec.frame)
    _todays_align(buf, 4)
    buf += struct.pack("<iIfII", sec, nsec, spec.resolution, spec.width, spec.height)
    _todays_align(buf, 8)
    buf += struct.pack("<7d", spec.origin_x, spec.origin_y, 0.0, 0.0, 0.0, 0.0, 1.0)
    buf += struct.pack("<I", v.size) + np.ascontiguousarray(v).tobytes()
    return bytes(buf)


def todays_update_cdr(v: np.ndarray, *, x: int, y: int, stamp_ns: int, frame: str) -> bytes:
    """occupancy.py's hand update encoder as of this commit."""
    h, w = v.shape
    buf = _todays_header(stamp_ns, frame)
    _todays_align(buf, 4)
    buf += struct.pack("<iiII", x, y, w, h) + struct.pack("<I", v.size)
    return bytes(buf + np.ascontiguousarray(v).tobytes())


@settings(max_examples=60, deadline=None)
@given(
    h=st.integers(0, 9),
    w=st.integers(0, 9),
    frame=st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), min_size=0, max_size=9),
    stamp=st.integers(-(2**31) * 10**9, 2**31 * 10**9 - 1),
    ox=st.floats(-1e6, 1e6, allow_nan=False),
    oy=st.floats(-1e6, 1e6, allow_nan=False),
    res=st.floats(1e-3, 10.0),
    strided=st.booleans(),
)
def test_grid_bytes_equal_todays(
    *, h: int, w: int, frame: str, stamp: int, ox: float, oy: float, res: float, strided: bool
) -> None:
    frame = frame.replace("\x00", "") or "map"
    spec = GridSpec(origin_x=ox, origin_y=oy, resolution=res, width=w, height=h, frame=frame)
    full = np.random.default_rng(h * 10 + w).integers(-1, 101, (h, 2 * w)).astype(np.int8)
    v = full[:, ::2] if strided else np.ascontiguousarray(full[:, :w])  # a view works too
    new = grid_cdr.occupancy_grid_cdr(v, spec, stamp_ns=stamp)
    assert new == todays_grid_cdr(v, spec, stamp_ns=stamp)
    assert new == occupancy.occupancy_grid_cdr(v, spec, stamp_ns=stamp)
    assert grid_cdr.occupancy_grid_cdr(v, spec, stamp_ns=stamp, frame="odom") == (
        todays_grid_cdr(v, spec, stamp_ns=stamp, frame="odom")
    )
    msg = typestore().deserialize_cdr(new, OCCUPANCY_GRID)
    np.testing.assert_array_equal(msg.data.reshape(h, w), v)


@settings(max_examples=60, deadline=None)
@given(
    h=st.integers(0, 9),
    w=st.integers(0, 9),
    x=st.integers(-(2**31), 2**31 - 1),
    y=st.integers(-(2**31), 2**31 - 1),
    stamp=st.integers(0, 2**31 * 10**9 - 1),
    frame=st.sampled_from(["map", "", "a/b", "odom_frame_long_name"]),
)
def test_update_bytes_equal_todays(
    *, h: int, w: int, x: int, y: int, stamp: int, frame: str
) -> None:
    v = np.arange(h * w, dtype=np.int16).reshape(h, w).clip(-1, 100).astype(np.int8)
    new = grid_cdr.occupancy_update_cdr(v, x=x, y=y, stamp_ns=stamp, frame=frame)
    assert new == todays_update_cdr(v, x=x, y=y, stamp_ns=stamp, frame=frame)
    assert new == occupancy.occupancy_update_cdr(v, x=x, y=y, stamp_ns=stamp, frame=frame)
    msg = typestore().deserialize_cdr(new, OCCUPANCY_GRID_UPDATE)
    assert (msg.x, msg.y, msg.width, msg.height) == (x, y, w, h)


def test_a_400x400_grid_as_the_service_sends_it() -> None:
    spec = GridSpec(origin_x=-20.0, origin_y=-20.0, resolution=0.1, width=400, height=400)
    v = np.random.default_rng(1).integers(-1, 101, (400, 400)).astype(np.int8)
    new = grid_cdr.occupancy_grid_cdr(v, spec, stamp_ns=1_700_000_000_123_456_789)
    assert new == todays_grid_cdr(v, spec, stamp_ns=1_700_000_000_123_456_789)
    # The cells after a 104-byte head for frame "map": encapsulation 4, stamp 8, frame 4 + 4,
    # map_load_time 8, resolution 4, width 4, height 4, 4 bytes of padding to align the pose's
    # float64s, pose 56, the sequence's length 4.
    assert len(new) == 104 + 160_000


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (np.zeros((2, 2), np.float32), "2-D int8"),
        (np.zeros(4, np.int8), "2-D int8"),
        (np.zeros((3, 2), np.int8), "do not match the spec"),
    ],
)
def test_bad_values_are_refused_as_today(bad: np.ndarray, match: str) -> None:
    spec = GridSpec(origin_x=0.0, origin_y=0.0, resolution=1.0, width=2, height=2)
    for encode in (grid_cdr.occupancy_grid_cdr, occupancy.occupancy_grid_cdr):
        with pytest.raises(ValueError, match=match):
            encode(bad, spec, stamp_ns=0)
    with pytest.raises(ValueError, match="int32 seconds"):
        grid_cdr.occupancy_update_cdr(
            np.zeros((1, 1), np.int8), x=0, y=0, stamp_ns=2**31 * 10**9, frame="map"
        )
