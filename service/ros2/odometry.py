"""ROS 2 odometry and velocity commands in: ``nav_msgs/Odometry``, ``geometry_msgs/Twist``
and ``TwistStamped`` as travmap :class:`~schemas.messages.Twist` (base frame).

* ``/odom`` (``nav_msgs/msg/Odometry``): its ``twist`` is in ``child_frame_id``
  (REP 105, the message's own comment), the base; that is what the wheels
  say. The pose part is the odometry's dead reckoning and is not used: the
  localised pose comes from tf.
* ``/cmd_vel``: ``geometry_msgs/msg/Twist`` carries no header, so it takes
  the receive time and ``base_frame``; ``TwistStamped`` (Nav2 on Jazzy with
  ``enable_stamped_cmd_vel``) carries both.
"""

from __future__ import annotations

from typing import Any, Final

import numpy as np

from schemas.messages import Twist
from service.ros2.convert import _header_frame, frame_id, stamp_ns
from service.ros2.errors import ConversionError

__all__ = ["ODOMETRY", "TWIST", "TWIST_STAMPED", "twist_from_odometry", "twist_from_ros"]

ODOMETRY: Final = "nav_msgs/msg/Odometry"
TWIST: Final = "geometry_msgs/msg/Twist"
TWIST_STAMPED: Final = "geometry_msgs/msg/TwistStamped"


def _vec(v: Any, what: str) -> np.ndarray:
    out = np.array([float(v.x), float(v.y), float(v.z)], dtype=np.float64)
    if not np.isfinite(out).all():
        msg = f"{what}: must be finite, got {out.tolist()}"
        raise ConversionError(msg)
    return out


def _twist(stamp: int, frame: str, tw: Any, what: str) -> Twist:
    return Twist(
        stamp_ns=stamp,
        frame=frame,
        linear=_vec(tw.linear, f"{what}.linear"),
        angular=_vec(tw.angular, f"{what}.angular"),
    )


def twist_from_odometry(msg: Any) -> Twist:
    """The wheel odometry's twist, in the base frame (``child_frame_id``)."""
    child = frame_id(str(msg.child_frame_id))
    if not child:
        msg_ = "Odometry: child_frame_id is empty (the twist's frame, the base)"
        raise ConversionError(msg_)
    _header_frame(msg, "Odometry")
    return _twist(stamp_ns(msg), child, msg.twist.twist, "Odometry.twist.twist")


def twist_from_ros(msg: Any, msgtype: str, *, now_ns: int, base_frame: str = "base_link") -> Twist:
    """A velocity command: ``TwistStamped`` with its header, ``Twist`` at ``now_ns``."""
    if msgtype == TWIST_STAMPED:
        return _twist(stamp_ns(msg), _header_frame(msg, "TwistStamped"), msg.twist, "TwistStamped")
    if msgtype == TWIST:
        return _twist(now_ns, base_frame, msg, "Twist")
    msg_ = f"no velocity conversion for {msgtype}"
    raise ConversionError(msg_)
