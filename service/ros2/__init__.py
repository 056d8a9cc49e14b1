"""ROS 2 (and ROS 1) at the edge of travmap, with no ROS installed.

* :mod:`service.ros2.convert`: ROS messages (as rosbags deserialises them,
  from any typestore) <-> travmap's :mod:`schemas.messages`; pure array math.
* :mod:`service.ros2.bag`: rosbag2 (sqlite3, MCAP) and ROS 1 bags in, topics
  chosen by type.
* :mod:`service.ros2.msgdefs`: one rosbags typestore (Jazzy + ``map_msgs``,
  ``grid_map_msgs``) and RIHS01 type hashes.
* :mod:`service.ros2.rmw_zenoh`: rmw_zenoh's keys, attachments, liveliness
  tokens and QoS strings; :class:`~service.ros2.rmw_zenoh.Ros2Node`.
* :mod:`service.ros2.occupancy`: our grids as OccupancyGrid /
  OccupancyGridUpdate / GridMap CDR.
* :mod:`service.ros2.bridge`: the ROS 2 bridge (map out for Nav2, sensors in).
* :mod:`service.ros2.record`: ``--record`` (rosbag2 MCAP + Foxglove MCAP).
* :mod:`service.ros2.cli`: the ``--ros2`` options shared by the commands.
* :mod:`service.ros2.errors`: :class:`~service.ros2.errors.Ros2Error` and kin.
"""
