"""The transform listener: ``tf`` and ``tf_static`` into the pose buffer."""

from __future__ import annotations

import logging
from typing import Any

from schemas.messages import Transform
from service.pipelines.context import Runtime, loop_time
from service.runtime.poses import ImplausiblePoseError

__all__ = ["TfListener"]

log = logging.getLogger(__name__)


class TfListener:
    """Feeds :class:`service.runtime.poses.PoseBuffer` and wakes pose waits."""

    def __init__(self, rt: Runtime) -> None:
        self.rt = rt

    def handle(self, msg: Transform, *, static: bool) -> None:
        """Add one transform; a bad one is counted and skipped.

        A jump back in time (the pose buffer clears itself, as tf2) is counted in
        ``clock_jumps``. An implausible pose (an absurd coordinate, a jump beyond
        ``[service] pose_max_jump_m``; :class:`service.runtime.poses.PoseBuffer`) is refused,
        counted in ``poses_refused`` and logged (rate-limited); health reports
        ``pose_refused`` while they rise. A relocalisation that the buffer takes
        is counted in ``pose_relocalised`` and logged.
        """
        rt = self.rt
        jumps, relocalised = rt.poses.jumps, rt.poses.relocalised
        try:
            rt.poses.add(msg.parent, msg.child, msg.stamp_ns, msg.matrix, static=static)
        except ImplausiblePoseError as exc:
            # Never reaches the map: the resident window stays where the robot is.
            rt.stats["poses_refused"] += 1
            rt.warn.warning("tf", "implausible", f"implausible pose: {exc}")
            return
        except ValueError as exc:
            rt.skip("tf", f"transform {msg.parent} -> {msg.child}", exc)
            return
        rt.stats["clock_jumps"] += rt.poses.jumps - jumps
        if rt.poses.relocalised != relocalised:
            rt.stats["pose_relocalised"] += 1
            log.warning(
                "tf %s -> %s: %d poses in a row agree on a new place; taken as a relocalisation",
                msg.parent, msg.child, rt.poses.confirm_n,
            )  # fmt: skip
        if not static:
            rt.last_pose_mono = loop_time()
        rt.pose_arrived.set()

    async def run(self, sub: Any, *, static: bool) -> None:
        async for sample in sub:
            msg = self.rt.decode(sample, Transform)
            if msg is not None:
                self.handle(msg, static=static)
