"""A ROS 2 goal in, a ``nav_msgs/Path`` out: RViz's "2D Goal Pose" answered from the map.

RViz's "2D Goal Pose" tool (``rviz_default_plugins``' ``GoalTool``) publishes
a ``geometry_msgs/msg/PoseStamped`` on ``/goal_pose``, in RViz's fixed frame
(usually ``map``). The bridge (:class:`~service.ros2.bridge.Ros2Bridge`)
answers each one with a ``nav_msgs/msg/Path`` from the robot's current pose
to the goal, planned by the service's ``map/plan`` queryable
(:mod:`service.pipelines.planning`: one planner, the service's).

This module holds the parts that are not plumbing:

* :func:`goal_from_ros`: the goal's frame, stamp, position and heading (a
  non-finite or zero quaternion is refused, as tf2 refuses it);
* :class:`TfTree`: the newest transform of every frame, from travmap's own
  ``tf`` and ``tf_static`` keys (what the bridge's ``/tf`` ingest or the
  simulator publishes), chained to give ``T_map_base`` (the robot) or
  ``T_map_<goal frame>`` (a goal given in ``odom``) as tf2's
  ``lookupTransform(target, source, TimePointZero)`` does: the latest of each edge;
* :func:`path_poses`: waypoints to poses (x, y, yaw) with the headings along
  the path, the first at the robot and the last at the goal with its heading;
* :func:`path_cdr`: the ``nav_msgs/msg/Path`` in CDR (rosbags' serializer).

Frames: the path is in the map frame (the grid's ``GridSpec.frame``,
``map`` by default), metres, yaw in radians from +x towards +y (REP 103).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from schemas.messages import Transform
from service.ros2.convert import frame_id, stamp_ns
from service.ros2.errors import ConversionError
from service.ros2.msgdefs import typestore

__all__ = [
    "PATH",
    "POSE_STAMPED",
    "Goal",
    "TfTree",
    "goal_from_ros",
    "path_cdr",
    "path_poses",
    "yaw_of",
    "yaw_quaternion",
]

POSE_STAMPED: Final = "geometry_msgs/msg/PoseStamped"
PATH: Final = "nav_msgs/msg/Path"

F64 = npt.NDArray[np.float64]

#: A transform this much older than the held one of its frame is a clock jump back
#: (a bag looped, a simulator restarted), not a late sample: it replaces the held one.
JUMP_BACK_NS: Final = 1_000_000_000
#: Edges a lookup follows at most (map -> odom -> base_link is two).
MAX_DEPTH: Final = 16


@dataclass(frozen=True, slots=True)
class Goal:
    """A goal pose: ``frame`` (may be empty), stamp ns, position m, yaw rad (REP 103)."""

    frame: str
    stamp_ns: int
    x: float
    y: float
    yaw: float


def goal_from_ros(msg: Any) -> Goal:
    """A ``geometry_msgs/msg/PoseStamped`` as a :class:`Goal`; ConversionError if unusable.

    The heading is the yaw of the orientation (its roll and pitch, which a 2-D
    goal does not have, are ignored). A NaN or infinite coordinate, or a
    quaternion of (near) zero length, is refused.
    """
    p, q = msg.pose.position, msg.pose.orientation
    xyz = (float(p.x), float(p.y), float(p.z))
    quat = (float(q.x), float(q.y), float(q.z), float(q.w))
    if not all(math.isfinite(v) for v in (*xyz, *quat)):
        bad = f"position {xyz}, orientation {quat}"
        raise ConversionError(f"PoseStamped: the goal must be finite, got {bad}")
    norm = math.sqrt(sum(v * v for v in quat))
    if norm < 1e-6:
        raise ConversionError(f"PoseStamped: the goal's orientation {quat} is not a rotation")
    qx, qy, qz, qw = (v / norm for v in quat)
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return Goal(frame_id(str(msg.header.frame_id)), stamp_ns(msg), xyz[0], xyz[1], yaw)


@dataclass(slots=True)
class TfTree:
    """The newest transform of each child frame (``tf`` and ``tf_static``), chained on lookup.

    A frame has one parent (tf2's tree); a newer transform of a frame
    replaces the held one, an older one is a late sample and ignored unless
    it is more than :data:`JUMP_BACK_NS` older (time went back: it replaces).
    """

    _edges: dict[str, Transform] = field(default_factory=dict)
    _static: set[str] = field(default_factory=set)

    def add(self, t: Transform, *, static: bool = False) -> None:
        held = self._edges.get(t.child)
        if (
            not static
            and held is not None
            and t.child not in self._static
            and held.stamp_ns - JUMP_BACK_NS < t.stamp_ns < held.stamp_ns
        ):
            return  # a late sample
        self._edges[t.child] = t
        if static:
            self._static.add(t.child)
        else:
            self._static.discard(t.child)

    def __len__(self) -> int:
        return len(self._edges)

    def _to_root(self, frame: str) -> tuple[str, F64, int | None]:
        """(root frame, T_root_frame, oldest dynamic stamp on the way or None)."""
        T = np.eye(4)
        oldest: int | None = None
        for _ in range(MAX_DEPTH):
            t = self._edges.get(frame)
            if t is None:
                return frame, T, oldest
            T = t.matrix @ T
            if t.child not in self._static:
                oldest = t.stamp_ns if oldest is None else min(oldest, t.stamp_ns)
            frame = t.parent
        msg = f"tf: more than {MAX_DEPTH} frames above {frame!r} (a loop in the tree?)"
        raise LookupError(msg)

    def lookup(self, target: str, source: str) -> tuple[F64, int | None]:
        """(``T_target_source``, the oldest dynamic stamp used or None if all static).

        Raises LookupError naming the frames when they are not connected.
        """
        if target == source:
            return np.eye(4), None
        root_s, T_rs, st_s = self._to_root(source)
        root_t, T_rt, st_t = self._to_root(target)
        if root_s != root_t:
            known = ", ".join(sorted(f"{t.parent}->{c}" for c, t in self._edges.items())) or "none"
            msg = (
                f"no transform {target} -> {source} on tf ({source} leads to {root_s!r}, "
                f"{target} to {root_t!r}; transforms held: {known})"
            )
            raise LookupError(msg)
        stamps = [s for s in (st_s, st_t) if s is not None]
        return np.linalg.inv(T_rt) @ T_rs, min(stamps) if stamps else None


def yaw_of(T: F64) -> float:
    """The heading (rad, from +x towards +y) of a transform's x axis."""
    return math.atan2(float(T[1, 0]), float(T[0, 0]))


def path_poses(
    waypoints: Sequence[Sequence[float]] | npt.ArrayLike,
    start_xy: tuple[float, float],
    goal_xy: tuple[float, float],
    goal_yaw: float,
) -> F64:
    """(N, 3) poses x, y (m), yaw (rad) along a planned path; N >= 2 when there is a path.

    ``waypoints`` are the planner's cell centres from the start cell to the
    goal cell. The first pose is put at the robot's own position and the
    last at the goal's (each lies in its end cell, within half a cell
    diagonal of that centre), so the path starts at the robot and ends at
    the goal. Each pose faces the next one; the last takes the goal's
    heading, as Nav2's planners end on the goal's orientation. An empty
    ``waypoints`` gives (0, 3).
    """
    w = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
    if len(w) == 0:
        return np.zeros((0, 3))
    xy = np.vstack([start_xy, w[1:-1], goal_xy]) if len(w) >= 2 else np.array([start_xy, goal_xy])
    # Two poses at one spot (the robot already on the goal) have no heading between them.
    d = np.diff(xy, axis=0)
    yaw = np.empty(len(xy))
    yaw[:-1] = np.arctan2(d[:, 1], d[:, 0])
    yaw[-1] = goal_yaw
    still = np.hypot(d[:, 0], d[:, 1]) < 1e-9
    yaw[:-1][still] = goal_yaw
    return np.column_stack([xy, yaw])


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` rad about +z."""
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


def path_cdr(poses: F64, *, frame: str, stamp_ns: int) -> bytes:
    """A ``nav_msgs/msg/Path`` (CDR) of (N, 3) ``poses`` (x, y, yaw) in ``frame``.

    Every PoseStamped carries the path's header (frame and stamp), as Nav2's
    planner server writes them; z = 0 (a ground path). N = 0 is the empty
    path (no plan).
    """
    store = typestore()
    t = store.types
    if not math.isfinite(stamp_ns) or stamp_ns < 0:
        msg = f"Path: stamp must be >= 0 ns, got {stamp_ns}"
        raise ValueError(msg)
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    header = t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame
    )
    point, quat = t["geometry_msgs/msg/Point"], t["geometry_msgs/msg/Quaternion"]
    pose_cls, stamped = t["geometry_msgs/msg/Pose"], t[POSE_STAMPED]
    items = []
    for x, y, yaw in np.asarray(poses, dtype=np.float64).reshape(-1, 3):
        qx, qy, qz, qw = yaw_quaternion(float(yaw))
        items.append(
            stamped(
                header=header,
                pose=pose_cls(
                    position=point(x=float(x), y=float(y), z=0.0),
                    orientation=quat(x=qx, y=qy, z=qz, w=qw),
                ),
            )
        )
    return bytes(store.serialize_cdr(t[PATH](header=header, poses=items), PATH))
