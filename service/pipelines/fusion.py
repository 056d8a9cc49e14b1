"""The fusion pipeline: dirty windows -> traversability + interpolation -> publish.

Wakes on any change of the map, recomputes eqs. 11-18 over the changed
window only, and hands it to the publisher, at most every
``trav.publish_min_interval_s``.
"""

from __future__ import annotations

import asyncio
import logging
import time

from service.pipelines.context import Runtime, loop_time
from service.pipelines.publish import MapPublisher
from workers.grid import Window

__all__ = ["FusionPipeline"]

log = logging.getLogger(__name__)


class FusionPipeline:
    """Writes the traversability layers of the map."""

    def __init__(self, rt: Runtime, publisher: MapPublisher) -> None:
        self.rt = rt
        self.publisher = publisher

    def fuse_locked(self, *, locked_ns: int | None = None) -> Window | None:
        """In a worker thread, holding the map lock: fuse, then encode and publish
        (the grid is read while no other pipeline can move or write the map).

        Called by :meth:`update`, and by the geometry pipeline in a scan's own
        hold. ``locked_ns``: when the lock was taken (wall clock, ns; now if None).
        """
        rt = self.rt
        locked_ns = time.time_ns() if locked_ns is None else locked_ns
        window = rt.map.take_dirty()
        if window.empty:
            return None
        changed = rt.map.update_traversability(window)
        self.publisher.traversability(changed, locked_ns=locked_ns)
        return changed

    def _update_locked(self) -> Window | None:
        return self.fuse_locked()

    async def update(self) -> Window | None:
        """Fuse and publish what changed since the last call; the window, or None."""
        rt = self.rt
        try:
            # On the scan path: before waiting camera, slope and health work.
            changed: Window | None = await rt.in_map(
                self._update_locked, who="fusion", priority=True
            )
        except Exception:
            rt.stats["errors"] += 1
            log.exception("fusion failed")
            return None
        if changed is None:
            return None
        rt.stats["trav_updates"] += 1
        # Friction and confidence in a normal hold: a scan waiting goes first.
        await rt.in_map(self.publisher.secondary, who="secondary")
        return changed

    async def run(self) -> None:
        min_dt = self.rt.cfg.trav.publish_min_interval_s
        wake = self.rt.fusion_wake
        last = 0.0
        while True:
            await wake.wait()
            wake.clear()
            wait = last + min_dt - loop_time()
            if wait > 0:
                await asyncio.sleep(wait)
                wake.clear()
            last = loop_time()
            await self.update()
