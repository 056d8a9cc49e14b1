"""The transform listener: ``tf`` and ``tf_static`` into the pose buffer."""

from __future__ import annotations

import logging
from typing import Any

from schemas.messages import Transform
from service.pipelines.context import Runtime, loop_time

__all__ = ["TfListener"]

log = logging.getLogger(__name__)


class TfListener:
    """Feeds :class:`service.poses.PoseBuffer` and wakes pose waits."""

    def __init__(self, rt: Runtime) -> None:
        self.rt = rt

    def handle(self, msg: Transform, *, static: bool) -> None:
        """Add one transform; a bad one is counted and skipped.

        A jump back in time (the pose buffer clears itself, as tf2) is counted in
        ``clock_jumps``.
        """
        rt = self.rt
        jumps = rt.poses.jumps
        try:
            rt.poses.add(msg.parent, msg.child, msg.stamp_ns, msg.matrix, static=static)
        except ValueError as exc:
            rt.skip("tf", f"transform {msg.parent} -> {msg.child}", exc)
            return
        rt.stats["clock_jumps"] += rt.poses.jumps - jumps
        if not static:
            rt.last_pose_mono = loop_time()
        rt.pose_arrived.set()

    async def run(self, sub: Any, *, static: bool) -> None:
        async for sample in sub:
            msg = self.rt.decode(sample, Transform)
            if msg is not None:
                self.handle(msg, static=static)
