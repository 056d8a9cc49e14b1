"""The ROS 2 message types travmap speaks, in one rosbags typestore.

rosbags' ``ROS2_JAZZY`` store has the standard types (``nav_msgs``,
``sensor_msgs``, ``tf2_msgs``, ...) but not ``map_msgs`` or
``grid_map_msgs``; those are registered here from their ``.msg`` text, as
ROS ships it, so their CDR layout and RIHS01 type hash are what a ROS 2
node computes from the same definitions.
"""

from __future__ import annotations

import functools
from typing import Any, Final

__all__ = [
    "GRID_MAP",
    "OCCUPANCY_GRID",
    "OCCUPANCY_GRID_UPDATE",
    "type_hash",
    "typestore",
]

OCCUPANCY_GRID: Final = "nav_msgs/msg/OccupancyGrid"
OCCUPANCY_GRID_UPDATE: Final = "map_msgs/msg/OccupancyGridUpdate"
GRID_MAP: Final = "grid_map_msgs/msg/GridMap"

# ros-planning/navigation_msgs (ros2 branch), map_msgs/msg/OccupancyGridUpdate.msg
_OCCUPANCY_GRID_UPDATE_MSG: Final = """\
std_msgs/Header header
int32 x
int32 y
uint32 width
uint32 height
int8[] data
"""

# ANYbotics/grid_map (ros2 branch), grid_map_msgs/msg/GridMapInfo.msg and GridMap.msg
_GRID_MAP_INFO_MSG: Final = """\
float64 resolution
float64 length_x
float64 length_y
geometry_msgs/Pose pose
"""
_GRID_MAP_MSG: Final = """\
std_msgs/Header header
grid_map_msgs/GridMapInfo info
string[] layers
string[] basic_layers
std_msgs/Float32MultiArray[] data
uint16 outer_start_index
uint16 inner_start_index
"""


@functools.cache
def typestore() -> Any:
    """ROS 2 Jazzy's types plus ``map_msgs/OccupancyGridUpdate`` and ``grid_map_msgs/GridMap``."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    extra: dict[str, Any] = {}
    extra.update(get_types_from_msg(_OCCUPANCY_GRID_UPDATE_MSG, OCCUPANCY_GRID_UPDATE))
    extra.update(get_types_from_msg(_GRID_MAP_INFO_MSG, "grid_map_msgs/msg/GridMapInfo"))
    extra.update(get_types_from_msg(_GRID_MAP_MSG, GRID_MAP))
    store.register(extra)
    return store


@functools.cache
def type_hash(msgtype: str) -> str:
    """The RIHS01 type hash of ``msgtype`` (``RIHS01_<64 hex>``), as rmw_zenoh puts in keys."""
    h: str = typestore().hash_rihs01(msgtype)
    return h
