"""Our grids as ROS 2 CDR: byte-for-byte what rosbags writes, decodable by rosbags."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.grid import GridSpec
from service.ros2.msgdefs import GRID_MAP, OCCUPANCY_GRID, OCCUPANCY_GRID_UPDATE, typestore
from service.ros2.occupancy import (
    SLOPE_DEG_PER_UNIT,
    friction_to_occupancy,
    grid_map_cdr,
    occupancy_grid_cdr,
    occupancy_update_cdr,
    slope_to_occupancy,
)

STORE = typestore()


@settings(max_examples=40, deadline=None)
@given(
    h=st.integers(0, 7),
    w=st.integers(0, 7),
    frame=st.text("abcdefgh_/", min_size=1, max_size=9),
    stamp=st.integers(0, 2**31 * 10**9 - 1),
    ox=st.floats(-1e4, 1e4),
    res=st.floats(0.01, 2.0),
)
def test_occupancy_grid_is_rosbags_bytes(
    *, h: int, w: int, frame: str, stamp: int, ox: float, res: float
) -> None:
    spec = GridSpec(origin_x=ox, origin_y=-ox / 3, resolution=res, width=w, height=h, frame=frame)
    v = np.random.default_rng(h * 8 + w).integers(-1, 101, (h, w)).astype(np.int8)
    cdr = occupancy_grid_cdr(v, spec, stamp_ns=stamp)
    msg = STORE.deserialize_cdr(cdr, OCCUPANCY_GRID)
    assert bytes(STORE.serialize_cdr(msg, OCCUPANCY_GRID)) == cdr
    assert msg.header.frame_id == frame
    assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == stamp
    assert (msg.info.width, msg.info.height) == (w, h)
    assert msg.info.origin.position.x == ox
    assert math.isclose(msg.info.resolution, res, rel_tol=1e-6)  # float32 on the wire
    np.testing.assert_array_equal(msg.data.reshape(h, w), v)


@settings(max_examples=40, deadline=None)
@given(h=st.integers(0, 6), w=st.integers(0, 6), x=st.integers(0, 500), y=st.integers(0, 500))
def test_occupancy_update_is_rosbags_bytes(h: int, w: int, x: int, y: int) -> None:
    v = np.arange(h * w, dtype=np.int16).reshape(h, w).clip(-1, 100).astype(np.int8)
    cdr = occupancy_update_cdr(v, x=x, y=y, stamp_ns=123, frame="map")
    msg = STORE.deserialize_cdr(cdr, OCCUPANCY_GRID_UPDATE)
    assert bytes(STORE.serialize_cdr(msg, OCCUPANCY_GRID_UPDATE)) == cdr
    assert (msg.x, msg.y, msg.width, msg.height) == (x, y, w, h)
    np.testing.assert_array_equal(msg.data.reshape(h, w), v)


def test_row_major_from_the_origin_as_nav_msgs_says() -> None:
    spec = GridSpec(origin_x=10.0, origin_y=20.0, resolution=0.5, width=3, height=2)
    v = np.array([[0, 1, 2], [10, 20, 30]], np.int8)  # row 0 is y in [20, 20.5)
    msg = STORE.deserialize_cdr(occupancy_grid_cdr(v, spec, stamp_ns=0), OCCUPANCY_GRID)
    # cell (x=11.2, y=20.7): column 2, row 1 -> data[1 * width + 2]
    i, j = spec.world_to_cell([11.2, 20.7])
    assert msg.data[int(i) * msg.info.width + int(j)] == 30


def test_bad_values_are_refused() -> None:
    spec = GridSpec(origin_x=0.0, origin_y=0.0, resolution=1.0, width=2, height=2)
    for bad in (np.zeros((2, 2), np.float32), np.zeros((3, 2), np.int8), np.zeros(4, np.int8)):
        with pytest.raises(ValueError, match="OccupancyGrid"):
            occupancy_grid_cdr(bad, spec, stamp_ns=0)  # type: ignore[arg-type]


def test_a_stamp_beyond_2038_is_refused_clearly() -> None:
    spec = GridSpec(origin_x=0.0, origin_y=0.0, resolution=1.0, width=1, height=1)
    with pytest.raises(ValueError, match="int32 seconds"):
        occupancy_grid_cdr(np.zeros((1, 1), np.int8), spec, stamp_ns=2**31 * 10**9)


def test_slope_and_friction_scaling() -> None:
    alpha = np.radians(np.array([[0.0, 9.0, 45.0, 90.0, np.nan, -9.0]], np.float32))
    assert slope_to_occupancy(alpha).tolist() == [[0, 10, 50, 100, -1, 10]]
    assert SLOPE_DEG_PER_UNIT * 50 == 45.0
    mu = np.array([[0.0, 0.35, 0.654, 1.0, 1.7, np.nan]], np.float32)
    assert friction_to_occupancy(mu).tolist() == [[0, 35, 65, 100, 100, -1]]


def test_grid_map_carries_every_layer_in_grid_map_order() -> None:
    spec = GridSpec(origin_x=-1.0, origin_y=2.0, resolution=0.5, width=4, height=3)
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    a[0, 0] = np.nan
    mask = np.zeros((3, 4), bool)
    mask[2, 3] = True
    msg = STORE.deserialize_cdr(grid_map_cdr({"a": a, "m": mask}, spec, stamp_ns=5), GRID_MAP)
    assert msg.layers == ["a", "m"]
    assert (msg.info.length_x, msg.info.length_y) == (2.0, 1.5)
    assert (msg.info.pose.position.x, msg.info.pose.position.y) == (0.0, 2.75)
    d = msg.data[0]
    assert [x.label for x in d.layout.dim] == ["column_index", "row_index"]
    # Column-major (rows = x cells, cols = y cells), index (0, 0) at +x +y.
    m = d.data.reshape(d.layout.dim[0].size, d.layout.dim[1].size).T  # (x, y) matrix
    assert m.shape == (4, 3)
    assert m[0, 0] == a[2, 3]  # max x, max y
    assert np.isnan(m[3, 2])  # min x, min y: our cell (0, 0)
    assert msg.data[1].data.reshape(3, 4).T[0, 0] == 1.0
