"""ROS 2 (and ROS 1) at the edge of travmap, with no ROS installed.

* :mod:`service.ros2.convert`: ROS messages (as rosbags deserialises them,
  from any typestore) <-> travmap's :mod:`schemas.messages`; pure array math.
* :mod:`service.ros2.bag`: rosbag2 (sqlite3, MCAP) and ROS 1 bags in, topics
  chosen by type.
* :mod:`service.ros2.errors`: :class:`~service.ros2.errors.Ros2Error` and kin.
"""
