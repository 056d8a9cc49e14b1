"""OccupancyGrid and OccupancyGridUpdate in CDR through rosbags' serializer (no hand-written CDR).

``nav_msgs/msg/OccupancyGrid`` and ``map_msgs/msg/OccupancyGridUpdate``
(:mod:`service.ros2.msgdefs`) are built as rosbags message objects and
serialised by ``Typestore.serialize_cdr`` (little-endian XCDR1, as rmw_zenoh
and rosbag2 carry them), so the wire layout (alignment, string and sequence
prefixes) is rosbags' and not ours. The cell buffer goes in as an int8 view
of the caller's array (no copy before the serializer's own).

The bytes equal those of the hand-written encoders in
:mod:`service.ros2.occupancy` (``tests/test_grid_cdr.py``); the signatures
are the same, so either serves the bridge and the recorder.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec
from service.ros2.msgdefs import OCCUPANCY_GRID, OCCUPANCY_GRID_UPDATE, typestore

__all__ = ["occupancy_grid_cdr", "occupancy_update_cdr"]


def _stamp(stamp_ns: int) -> Any:
    """``builtin_interfaces/msg/Time`` of ``stamp_ns`` (ns since the epoch)."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    if not -(2**31) <= sec < 2**31:
        # builtin_interfaces/Time.sec is an int32 (it ends in January 2038).
        msg = f"stamp {stamp_ns} ns does not fit a ROS 2 Time (int32 seconds)"
        raise ValueError(msg)
    return typestore().types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)


def _int8_cells(values: npt.NDArray[Any], what: str) -> npt.NDArray[np.int8]:
    if values.dtype != np.int8 or values.ndim != 2:
        msg = f"{what}: expected a 2-D int8 array, got {values.dtype} {values.shape}"
        raise ValueError(msg)
    flat: npt.NDArray[np.int8] = np.ascontiguousarray(values).reshape(-1)
    return flat


def occupancy_grid_cdr(
    values: npt.NDArray[np.int8], spec: GridSpec, *, stamp_ns: int, frame: str | None = None
) -> bytes:
    """A ``nav_msgs/msg/OccupancyGrid`` (CDR) of ``values`` (H, W) int8 over ``spec``.

    Row-major from the origin cell, rows along +y. frame: the header's frame
    id (default ``spec.frame``). The origin is ``(origin_x, origin_y, 0)``
    with identity orientation; ``map_load_time`` is the stamp.

    Raises:
        ValueError: values not 2-D int8 or not ``spec.shape``; a stamp past 2038.
    """
    cells = _int8_cells(values, "OccupancyGrid")
    if values.shape != spec.shape:
        msg = f"OccupancyGrid: values {values.shape} do not match the spec {spec.shape}"
        raise ValueError(msg)
    store = typestore()
    t = store.types
    stamp = _stamp(stamp_ns)
    corner = t["geometry_msgs/msg/Point"](x=float(spec.origin_x), y=float(spec.origin_y), z=0.0)
    origin = t["geometry_msgs/msg/Pose"](
        position=corner,
        orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
    )
    info = t["nav_msgs/msg/MapMetaData"](
        map_load_time=stamp,
        resolution=float(spec.resolution),
        width=spec.width,
        height=spec.height,
        origin=origin,
    )
    header = t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame or spec.frame)
    grid = t[OCCUPANCY_GRID](header=header, info=info, data=cells)
    return bytes(store.serialize_cdr(grid, OCCUPANCY_GRID))


def occupancy_update_cdr(
    values: npt.NDArray[np.int8], *, x: int, y: int, stamp_ns: int, frame: str
) -> bytes:
    """A ``map_msgs/msg/OccupancyGridUpdate`` (CDR): ``values`` (h, w) at column x, row y.

    Nav2's StaticLayer pastes it into the grid it has, cell ``(y + r, x + c)``
    taking ``values[r, c]``.

    Raises:
        ValueError: values not 2-D int8; a stamp past 2038.
    """
    cells = _int8_cells(values, "OccupancyGridUpdate")
    h, w = values.shape
    store = typestore()
    header = store.types["std_msgs/msg/Header"](stamp=_stamp(stamp_ns), frame_id=frame)
    update = store.types[OCCUPANCY_GRID_UPDATE](
        header=header, x=int(x), y=int(y), width=w, height=h, data=cells
    )
    return bytes(store.serialize_cdr(update, OCCUPANCY_GRID_UPDATE))
