"""The operator's goal on the live views: planned from the robot, shown on the page and in Foxglove.

A goal comes from the web page (``GET /api/plan?x=&y=``: a shift-click) or
from Foxglove (its 3D panel's publish tool: a ``geometry_msgs/PoseStamped``
or ``PointStamped`` in JSON, service.web.foxglove_bridge). Either way
:meth:`GoalPlanner.set` asks the service's ``map/plan`` (through the
monitor's :data:`PlanFn`) for the path from the robot's newest pose, and
keeps the reply in the :class:`~service.web.live.LiveMap`, where every page
and the Foxglove bridge read it. While a goal is set, the path is planned
again each time the robot has moved ``replan_move_m`` from the plan's start,
so the drawn path keeps starting at the robot.

Units: metres in the map frame; seconds.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
from collections.abc import Awaitable, Callable
from typing import Any, Final

from service.web.live import LiveMap, pose_xy_yaw

__all__ = [
    "REPLAN_MOVE_M",
    "REPLAN_PERIOD_S",
    "GoalPlanner",
    "PlanFn",
    "PlanLookupError",
    "goal_from_message",
]

log = logging.getLogger(__name__)

#: Plans from the robot's pose to the goal ``(x, y)`` (metres, map frame): the
#: service's ``map/plan`` reply (service.cli.monitor makes one over the bus).
PlanFn = Callable[[float, float], Awaitable[dict[str, Any]]]

#: A goal is planned again from the robot once it moved this far from the plan's start, m.
REPLAN_MOVE_M: Final = 0.25
#: How often the robot's progress towards a goal is checked, s (at most one plan per check).
REPLAN_PERIOD_S: Final = 1.0


class PlanLookupError(Exception):
    """No plan could be asked for (no pose yet, no service); ``status``: the HTTP status."""

    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status


def goal_from_message(schema_name: str, data: bytes, frame: str) -> tuple[float, float]:
    """The goal (x, y) of a JSON ``geometry_msgs/PoseStamped`` or ``PointStamped`` (ROS 1 or
    ROS 2 names, as Foxglove's 3D panel publishes them) in ``frame``; ValueError naming what
    is wrong (another type, unreadable, another frame: it is not transformed)."""
    kind = schema_name.rsplit("/", 1)[-1]
    if kind not in ("PoseStamped", "PointStamped"):
        msg = f"a goal is a geometry_msgs PoseStamped or PointStamped, not {schema_name!r}"
        raise ValueError(msg)
    try:
        m = json.loads(data)
        got = m.get("header", {}).get("frame_id", "")
        p = m["pose"]["position"] if kind == "PoseStamped" else m["point"]
        x, y = float(p["x"]), float(p["y"])
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        msg = f"unreadable {schema_name} goal ({exc!r}): expected JSON with header and position"
        raise ValueError(msg) from None
    if not (math.isfinite(x) and math.isfinite(y)):
        msg = f"the goal ({x}, {y}) is not finite"
        raise ValueError(msg)
    if got and got.lstrip("/") != frame:
        msg = f"the goal is in frame {got!r}; travmap plans in {frame!r} (Foxglove's fixed frame)"
        raise ValueError(msg)
    return x, y


class GoalPlanner:
    """The goal (:attr:`goal`), its plan in ``live.plan``, and replanning as the robot drives.

    plan: asks the service; replan_move_m: plan again once the robot moved this far from
    the plan's start (0 or less: one plan per goal), checked every replan_period_s.
    """

    def __init__(
        self,
        live: LiveMap,
        plan: PlanFn,
        *,
        replan_move_m: float = REPLAN_MOVE_M,
        replan_period_s: float = REPLAN_PERIOD_S,
    ) -> None:
        self.live = live
        self.plan = plan
        self.replan_move_m, self.replan_period_s = replan_move_m, replan_period_s
        #: the goal set last, (x, y) metres, map frame; None: none (or cleared)
        self.goal: tuple[float, float] | None = None
        self.replans = 0
        self._task: asyncio.Task[None] | None = None

    async def set(self, x: float, y: float) -> dict[str, Any]:
        """Plan from the robot to (x, y) and show it; the reply (found or not).
        PlanLookupError when the service could not be asked (the goal is then not kept)."""
        reply = await self.plan(x, y)
        self.goal = (x, y)
        self.live.on_plan(reply)  # every page and Foxglove show it, not only the asker
        return reply

    def clear(self) -> None:
        """Forget the goal and its plan (the views draw none)."""
        self.goal = None
        self.live.on_plan(None)

    async def start(self) -> None:
        if self.replan_move_m > 0 and self._task is None:
            self._task = asyncio.create_task(self._follow())

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    async def __aenter__(self) -> GoalPlanner:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def _follow(self) -> None:
        """Plan the goal again whenever the robot moved ``replan_move_m`` since the plan's
        start: the drawn path keeps starting at the robot as it drives."""
        while True:
            await asyncio.sleep(self.replan_period_s)
            goal, shown, pose = self.goal, self.live.plan, self.live.pose
            if goal is None or shown is None or pose is None:
                continue
            x, y, _ = pose_xy_yaw(pose)
            start = shown.get("start") or [x, y]
            if math.dist((x, y), (float(start[0]), float(start[1]))) < self.replan_move_m:
                continue
            try:
                reply = await self.plan(*goal)
            except PlanLookupError as exc:
                log.debug("replanning to %s failed: %s", goal, exc)  # the last plan stays
                continue
            if self.goal == goal:  # not cleared or replaced meanwhile
                self.replans += 1
                self.live.on_plan(reply)
