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
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec

# OccupancyGrid and OccupancyGridUpdate go through rosbags' CDR serializer (issue 19
# §9: fewer hand-written encoders); tests/test_grid_cdr.py holds them byte for byte to
# the hand encoders they replaced.
from service.ros2.grid_cdr import occupancy_grid_cdr, occupancy_update_cdr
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


def _split_stamp(stamp_ns: int) -> tuple[int, int]:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    if not -(2**31) <= sec < 2**31:
        # builtin_interfaces/Time.sec is an int32 (it ends in January 2038).
        msg = f"stamp {stamp_ns} ns does not fit a ROS 2 Time (int32 seconds)"
        raise ValueError(msg)
    return sec, nsec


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
