"""Our grids as ROS 2 messages: OccupancyGrid, OccupancyGridUpdate, GridMap, in CDR.

``nav_msgs/OccupancyGrid`` is row-major from the origin cell, rows along +y
and columns along +x, with the origin the lower-left corner of cell (0, 0):
exactly :class:`schemas.grid.GridSpec`'s layout, so no cell is moved. The
map's occupancy layer is already in the OccupancyGrid convention (-1
unknown, 0 free .. 100 lethal: ``O_trav``, METHOD.md eq. 15).

The other layers are scaled to 0..100 to travel as OccupancyGrids (for
RViz / Foxglove and planners that want them), -1 where unknown:

* slope: ``round(alpha / 90 deg * 100)``, i.e. 0.9 degrees per unit
  (0 = flat, 100 = vertical), so ``value * 0.9`` reads back degrees;
* friction: ``round(min(mu, 1) * 100)``, i.e. mu in hundredths (0 = ice-free
  nothing, 65 = dry asphalt); mu >= 1 saturates at 100. High is *good*
  here: it is a value grid, not a cost.

The CDR encoders for the two Nav2 messages are written by hand (struct
headers + the int8 buffer, one copy): they are on the update path and need
no message objects. Measured for 400x400 (``travmap bench ros2``, 2 cores):
0.009 ms, against 0.017 ms for rosbags' ``serialize_cdr`` (message object
built included) and 7-14 ms for a pure-Python encode; the bytes are the
same as rosbags' (tested). GridMap goes through rosbags (optional,
multi-layer).
"""

from __future__ import annotations

import math
import struct
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec
from service.ros2.msgdefs import GRID_MAP, typestore

__all__ = [
    "SLOPE_DEG_PER_UNIT",
    "friction_to_occupancy",
    "grid_map_cdr",
    "occupancy_grid_cdr",
    "occupancy_update_cdr",
    "slope_to_occupancy",
]

#: Degrees of slope per OccupancyGrid unit on ``/traversability/slope``.
SLOPE_DEG_PER_UNIT: Final = 0.9
_UNKNOWN: Final = np.int8(-1)

# Little-endian CDR (ROS 2's XCDR1): encapsulation 0x0001, options 0.
_ENCAPSULATION: Final = b"\x00\x01\x00\x00"
_TIME: Final = struct.Struct("<iI")
_U32: Final = struct.Struct("<I")
# map_load_time (sec, nsec), resolution f32, width, height
_META: Final = struct.Struct("<iIfII")
# origin pose: position xyz, orientation xyzw (float64)
_POSE: Final = struct.Struct("<7d")
_UPDATE: Final = struct.Struct("<iiII")


def _split_stamp(stamp_ns: int) -> tuple[int, int]:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    if not -(2**31) <= sec < 2**31:
        # builtin_interfaces/Time.sec is an int32 (it ends in January 2038).
        msg = f"stamp {stamp_ns} ns does not fit a ROS 2 Time (int32 seconds)"
        raise ValueError(msg)
    return sec, nsec


def _header(stamp_ns: int, frame: str) -> bytearray:
    """Encapsulation + std_msgs/Header; ends unaligned (after the frame string)."""
    sec, nsec = _split_stamp(stamp_ns)
    fid = frame.encode()
    buf = bytearray(_ENCAPSULATION)
    buf += _TIME.pack(sec, nsec)
    buf += _U32.pack(len(fid) + 1)
    buf += fid
    buf += b"\x00"
    return buf


def _align(buf: bytearray, n: int) -> None:
    # CDR alignment counts from the end of the 4-byte encapsulation header.
    pad = -(len(buf) - 4) % n
    if pad:
        buf += b"\x00" * pad


def _int8_cells(values: npt.NDArray[Any], what: str) -> npt.NDArray[np.int8]:
    if values.dtype != np.int8 or values.ndim != 2:
        msg = f"{what}: expected a 2-D int8 array, got {values.dtype} {values.shape}"
        raise ValueError(msg)
    out: npt.NDArray[np.int8] = values
    return out


def occupancy_grid_cdr(
    values: npt.NDArray[np.int8], spec: GridSpec, *, stamp_ns: int, frame: str | None = None
) -> bytes:
    """A ``nav_msgs/msg/OccupancyGrid`` (CDR) of ``values`` (H, W) int8 over ``spec``.

    frame: the header's frame id (default ``spec.frame``). The origin is
    ``(origin_x, origin_y, 0)`` with identity orientation; ``map_load_time``
    is the stamp.
    """
    v = _int8_cells(values, "OccupancyGrid")
    if v.shape != spec.shape:
        msg = f"OccupancyGrid: values {v.shape} do not match the spec {spec.shape}"
        raise ValueError(msg)
    sec, nsec = _split_stamp(stamp_ns)
    buf = _header(stamp_ns, frame or spec.frame)
    _align(buf, 4)
    buf += _META.pack(sec, nsec, spec.resolution, spec.width, spec.height)
    _align(buf, 8)
    buf += _POSE.pack(spec.origin_x, spec.origin_y, 0.0, 0.0, 0.0, 0.0, 1.0)
    buf += _U32.pack(v.size)
    buf += np.ascontiguousarray(v).data
    return bytes(buf)


def occupancy_update_cdr(
    values: npt.NDArray[np.int8], *, x: int, y: int, stamp_ns: int, frame: str
) -> bytes:
    """A ``map_msgs/msg/OccupancyGridUpdate`` (CDR): ``values`` (h, w) at column x, row y.

    Nav2's StaticLayer pastes it into the grid it has, cell ``(y + r, x + c)``
    taking ``values[r, c]``.
    """
    v = _int8_cells(values, "OccupancyGridUpdate")
    h, w = v.shape
    buf = _header(stamp_ns, frame)
    _align(buf, 4)
    buf += _UPDATE.pack(x, y, w, h)
    buf += _U32.pack(v.size)
    buf += np.ascontiguousarray(v).data
    return bytes(buf)


def slope_to_occupancy(alpha_rad: npt.NDArray[np.floating[Any]]) -> npt.NDArray[np.int8]:
    """Slope (radians, NaN unknown) as 0..100 at :data:`SLOPE_DEG_PER_UNIT`, -1 unknown."""
    a = np.asarray(alpha_rad, dtype=np.float32)
    scaled = np.abs(a) * np.float32(100.0 / (math.pi / 2))
    out = np.rint(np.clip(np.nan_to_num(scaled, nan=0.0), 0.0, 100.0)).astype(np.int8)
    out[np.isnan(a)] = _UNKNOWN
    return out


def friction_to_occupancy(mu: npt.NDArray[np.floating[Any]]) -> npt.NDArray[np.int8]:
    """Friction coefficient (NaN unknown) in hundredths, 0..100 (mu >= 1 -> 100), -1 unknown."""
    m = np.asarray(mu, dtype=np.float32)
    scaled = np.clip(np.nan_to_num(m, nan=0.0), 0.0, 1.0) * np.float32(100.0)
    out: npt.NDArray[np.int8] = np.rint(scaled).astype(np.int8)
    out[np.isnan(m)] = _UNKNOWN
    return out


def grid_map_cdr(
    layers: dict[str, npt.NDArray[Any]], spec: GridSpec, *, stamp_ns: int, frame: str | None = None
) -> bytes:
    """A ``grid_map_msgs/msg/GridMap`` (CDR) with every layer as float32 (NaN unknown).

    grid_map's matrices are column-major with row index along -x and column
    index along -y from the map's top-left corner, so each layer goes out as
    ``layer[::-1, ::-1]`` in C order with layout
    ``[column_index: height, row_index: width]``; ``info.pose`` is the grid
    centre. Booleans and integers are cast to float32.
    """
    store = typestore()
    t = store.types
    sec, nsec = _split_stamp(stamp_ns)
    header = t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame or spec.frame
    )
    lx, ly = spec.size_m
    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](
            x=spec.origin_x + lx / 2, y=spec.origin_y + ly / 2, z=0.0
        ),
        orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
    )
    info = t["grid_map_msgs/msg/GridMapInfo"](
        resolution=spec.resolution, length_x=lx, length_y=ly, pose=pose
    )
    dim = t["std_msgs/msg/MultiArrayDimension"]
    h, w = spec.shape
    data = []
    for name, arr in layers.items():
        if arr.shape != spec.shape:
            msg = f"GridMap layer {name!r}: {arr.shape} does not match the spec {spec.shape}"
            raise ValueError(msg)
        flat = np.ascontiguousarray(arr[::-1, ::-1], dtype=np.float32).reshape(-1)
        layout = t["std_msgs/msg/MultiArrayLayout"](
            dim=[
                dim(label="column_index", size=h, stride=h * w),
                dim(label="row_index", size=w, stride=w),
            ],
            data_offset=0,
        )
        data.append(t["std_msgs/msg/Float32MultiArray"](layout=layout, data=flat))
    msg_ = t[GRID_MAP](
        header=header,
        info=info,
        layers=list(layers),
        basic_layers=[],
        data=data,
        outer_start_index=0,
        inner_start_index=0,
    )
    out: bytes = bytes(store.serialize_cdr(msg_, GRID_MAP))
    return out
