"""The geometry pipeline: LiDAR scan + pose -> moments, refit -> slope window.

Never awaits perception: a scan is decoded, posed (waiting briefly for its
transform, as a tf2 message filter does), accumulated into the per-cell
moments and refitted over the cells it touched; the changed window is fused
and its traversability published in the same map-lock hold (or, with a
fusion rate cap, wakes the fusion pipeline), and the slope layers are
published (rate capped). The stages are timed (service/pipelines/latency.py).
"""

from __future__ import annotations

import asyncio
import functools
import time
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.codec import read_publish_time
from schemas.messages import PointCloud
from service.pipelines.context import Runtime
from service.pipelines.fusion import FusionPipeline
from service.pipelines.latency import ScanTrace
from service.pipelines.publish import MapPublisher
from workers.grid import Window

__all__ = ["GeometryPipeline"]


class GeometryPipeline:
    """Owns ``sensors/lidar``; writes the slope layers of the map."""

    def __init__(
        self, rt: Runtime, publisher: MapPublisher, fusion: FusionPipeline | None = None
    ) -> None:
        """``fusion``: fuse and publish traversability in the scan's own lock hold
        (the orchestrator passes it when fusion publishes on every change); None:
        wake the fusion pipeline instead."""
        self.rt = rt
        self.publisher = publisher
        self.fusion = fusion

    async def process(
        self,
        msg: PointCloud,
        sent_ns: int,
        *,
        finite: bool = False,
        trace: ScanTrace | None = None,
        pose: npt.NDArray[np.float64] | None = None,
    ) -> Window | None:
        """Integrate one scan; None when it was skipped (no pose, bad points).

        ``sent_ns``: when the scan left the robot (or arrived), for latency.
        ``finite``: the caller already dropped non-finite points (the bag
        reader's converter does), so the check is skipped (~0.3 ms a scan).
        ``trace``: the scan's stage marks so far (service/pipelines/latency.py);
        None starts one at ``sent_ns``.
        ``pose``: the scan's pose (4x4, sensor -> map) where the caller already
        looked it up as ``wait_pose`` would (the bag mapper's drain); None: wait
        for it here.
        """
        rt = self.rt
        g = rt.cfg.geometry
        tr = ScanTrace(sent_ns) if trace is None else trace
        T = pose if pose is not None else await rt.wait_pose(msg.frame, msg.stamp_ns)
        tr.mark("pose")
        if T is None:
            rt.stats["no_pose"] += 1
            return None
        fusion = self.fusion if isinstance(self.publisher, MapPublisher) else None
        stamp_s = msg.stamp_ns * 1e-9
        lo, hi = g.min_range_m, g.max_range_m
        dropped = 0

        def scan_path() -> Window:
            """In a scan-path thread, holding the map lock: the non-finite filter (numpy,
            off the event loop), the geometry kernel and, with ``fusion``, traversability
            and its publication in the same hold (no hop back to the loop and no second
            wait for the lock between a scan and its grid)."""
            nonlocal dropped
            xyz = msg.xyz
            if not finite:
                ok = np.isfinite(xyz).all(axis=1)
                if not ok.all():
                    # Organised clouds mark "no return" with NaN: drop and count them.
                    dropped = int((~ok).sum())
                    xyz = xyz[ok]
            tr.mark("filter")
            window: Window = rt.map.integrate_scan(xyz, T, stamp_s, min_range=lo, max_range=hi)
            t = tr.mark("geometry")
            if fusion is not None and not window.empty:
                self.publisher.scan_arrived(sent_ns, msg.stamp_ns)
                self.publisher.trace_scan(tr)
                tr.mark("handoff", t)  # none: fusion runs here
                fusion.fuse_locked(locked_ns=t)
            return window

        # The scan path goes before waiting camera/slope/health work at the map lock.
        window = await rt.apply(
            f"scan {msg.stamp_ns}",
            scan_path,
            who="geometry",
            priority=True,
            on_lock=functools.partial(tr.mark, "lock_wait"),
        )
        if dropped:
            rt.stats["nonfinite_points"] += dropped
        if window is None:
            return None
        if window.empty:
            # Every point out of range or off the map: nothing changed (counted apart,
            # so a sensor pointed at the sky is visible in health).
            rt.stats["scans_empty"] += 1
            return window
        rt.stats["scans"] += 1
        if fusion is not None:
            rt.stats["trav_updates"] += 1  # fused in the scan's own hold
            return window
        tr.mark("handoff")
        self.publisher.scan_arrived(sent_ns, msg.stamp_ns)
        if isinstance(self.publisher, MapPublisher):  # the bag mapper's has no latency
            self.publisher.trace_scan(tr)
        rt.fusion_wake.set()
        return window

    async def run(self, sub: Any) -> None:
        async for sample in sub:
            taken = time.time_ns()
            sent = read_publish_time(sample.attachment)
            sent_ns = sent if sent is not None else sample.recv_ns
            trace = ScanTrace(sent_ns)
            trace.mark("transport", max(sample.recv_ns, sent_ns))
            trace.mark("queue", taken)
            msg = self.rt.decode(sample, PointCloud)
            if msg is None:
                continue
            trace.mark("decode")
            window = await self.process(msg, sent_ns, trace=trace)
            if window is None or window.empty:
                continue
            # Let the fusion pipeline publish traversability first; slope is not
            # on the latency path.
            await asyncio.sleep(0)
            await self.rt.in_map(functools.partial(self._after, window), who="slope")

    def _after(self, window: Window) -> None:
        """Off the scan path, holding the lock: slope, and friction/confidence if fused."""
        self.publisher.slope(window)
        if isinstance(self.publisher, MapPublisher):
            self.publisher.secondary()
