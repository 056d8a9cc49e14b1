"""Health and explanations: the service's own state, on ``health/<node>`` and ``map/explain``.

The status is derived from the counters, not asserted: ``degraded`` when

* no dynamic pose arrived for ``service.health_pose_timeout_s`` (after one did,
  or since start-up once that long has passed): every sensor frame is dropped;
* segmentation or VLM failures rose within ``service.health_window_s``;
* LiDAR or tf drops (queues full), bad messages or bad frames rose within
  that window (camera drops are by design: only the newest frame is used);
* the map is at its extent cap (``grid.max_extent_m``): it cannot grow;
* ``friction_stale``: camera frames arrive but the segmenter (or recognizer)
  is a worker pool with no live worker, so the map gets geometry only until
  one returns (the gauge ``friction_stale`` says so with or without frames)
  (:func:`service.perception.client.pool_report`; its counters, e.g.
  ``seg_requests[<worker>]`` and ``seg_retries``, are in the message too).

The reasons go in the log (once per change) and, as 1/0 gauges
``degraded_<reason>``, in the message, so a monitor can show why.

Gauges for soaks and dashboards: ``queue_<key>`` (samples buffered now per
subscription: how far a consumer is behind) and ``loop_lag_ms_p99`` /
``loop_lag_ms_max`` (event-loop lag over the health window, from
:class:`LoopLagProbe`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import deque
from typing import Any

import numpy as np

from schemas.codec import decode, encode
from schemas.errors import SchemaError
from schemas.messages import CellExplanationMsg, CellQuery, Health
from service.perception.client import pool_report
from service.pipelines.context import Runtime
from service.pipelines.publish import MapPublisher
from service.pipelines.vlm import VlmScheduler

__all__ = ["Explainer", "HealthReporter", "LoopLagProbe"]

log = logging.getLogger(__name__)

#: Counters whose rise within the window degrades health (reason, counters).
RISING: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("segmentation_failing", ("seg_failures",)),
    ("vlm_failing", ("vlm_failures",)),
    ("input_rejected", ("bad_messages", "bad_frames")),
)


class LoopLagProbe:
    """Event-loop lag: how late a periodic ``asyncio.sleep(period_s)`` wakes up.

    A callback that holds the loop (a long kernel call, a big decode) delays
    every other task by as much; the oversleep measures it. Samples older than
    ``window_s`` are forgotten. Lags in ms.
    """

    def __init__(self, period_s: float = 0.05, window_s: float = 10.0) -> None:
        self.period_s = period_s
        self.window_s = window_s
        self._samples: deque[tuple[float, float]] = deque()  # (monotonic s, lag ms)

    def record(self, now: float, lag_ms: float) -> None:
        self._samples.append((now, lag_ms))
        while self._samples and self._samples[0][0] < now - self.window_s:
            self._samples.popleft()

    def gauges(self) -> dict[str, float]:
        if not self._samples:
            return {}
        lags = np.fromiter((lag for _, lag in self._samples), dtype=np.float64)
        return {
            "loop_lag_ms_p99": float(np.percentile(lags, 99)),
            "loop_lag_ms_max": float(lags.max()),
        }

    async def run(self) -> None:
        while True:
            t = time.monotonic()
            await asyncio.sleep(self.period_s)
            now = time.monotonic()
            self.record(now, max(0.0, (now - t - self.period_s) * 1e3))


class HealthReporter:
    """Publishes the counters and gauges every ``service.health_period_s``."""

    def __init__(
        self,
        rt: Runtime,
        node: str,
        publisher: MapPublisher,
        vlm: VlmScheduler,
        *,
        segmenter: object = None,
        recognizer: object = None,
    ) -> None:
        self.rt = rt
        self.segmenter = segmenter
        self.recognizer = recognizer
        self.node = node
        self.publisher = publisher
        self.vlm = vlm
        self._pub = rt.bus.publisher(rt.keys.health(node), congestion="drop")
        self._started = time.monotonic()
        # (monotonic time, counters) snapshots covering the last health_window_s.
        self._history: deque[tuple[float, dict[str, int]]] = deque()
        self._last_reasons: tuple[str, ...] = ()
        self.lag = LoopLagProbe(window_s=rt.cfg.service.health_window_s)

    def at_extent_cap(self) -> bool:
        """True when the map cannot grow any more along one axis (grid.max_extent_m)."""
        spec = self.rt.map.spec
        if spec is None:
            return False
        p = self.rt.map.params
        tile_m = p.tile_cells * p.resolution
        max_tiles = max(1, math.floor(p.max_extent_m / tile_m + 1e-9))
        return max(spec.height, spec.width) // p.tile_cells >= max_tiles

    def reasons(self, counters: dict[str, int], now: float) -> list[str]:
        """Why the service is degraded now (empty: ok). ``now``: ``time.monotonic()``, s."""
        sv = self.rt.cfg.service
        out: list[str] = []
        last_pose = self.rt.last_pose_mono
        since = now - (self._started if last_pose is None else last_pose)
        if since > sv.health_pose_timeout_s:
            out.append("no_pose")
        self._history.append((now, counters))
        while self._history and self._history[0][0] < now - sv.health_window_s:
            self._history.popleft()
        old = self._history[0][1]

        def rose(names: tuple[str, ...]) -> bool:
            return any(counters.get(n, 0) > old.get(n, 0) for n in names)

        out += [reason for reason, names in RISING if rose(names)]
        # LiDAR scans and transforms must not be dropped; camera frames are by design
        # (only the newest is segmented), so they do not count here.
        k = self.rt.keys
        drops = tuple(f"bus_{key}:dropped" for key in (k.lidar, k.tf, k.tf_static))
        if rose(drops):
            out.append("dropping")
        if self.at_extent_cap():
            out.append("map_at_extent_cap")
        return out

    def message(self) -> Health:
        rt = self.rt
        counters = dict(rt.stats)
        counters.update({f"bus_{k}": v for k, v in rt.bus.stats().items() if isinstance(v, int)})
        pool_counters, pool_gauges, stale = pool_report(self.segmenter, self.recognizer)
        counters.update(pool_counters)
        reasons = self.reasons(counters, time.monotonic())
        if stale and rt.stats["frames_camera"] > 0:
            # Frames arrive but no worker can segment them: the map is geometry only.
            # (A service with no camera yet is not degraded for want of a worker.)
            reasons.append("friction_stale")
        if tuple(reasons) != self._last_reasons:
            if reasons:
                log.warning("health degraded: %s", ", ".join(reasons))
            else:
                log.info("health ok again")
            self._last_reasons = tuple(reasons)
        return Health(
            node=self.node,
            stamp_ns=time.time_ns(),
            status="degraded" if reasons else "ok",
            counters=counters,
            gauges={
                "unexplained": self.vlm.unexplained,
                "materials": float(len(rt.cache)),
                **self.publisher.latency_gauges(),
                **pool_gauges,
                **self.lag.gauges(),
                **{f"queue_{k}": float(d) for k, d in rt.bus.queue_depths().items()},
                **{f"degraded_{r}": 1.0 for r in reasons},
            },
        )

    async def run(self) -> None:
        probe = asyncio.create_task(self.lag.run(), name="loop-lag")
        try:
            while True:
                await asyncio.sleep(self.rt.cfg.service.health_period_s)
                self._pub.put(encode(self.message()))
                self.rt.warn.flush()
        finally:
            probe.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await probe


class Explainer:
    """Answers ``map/explain``: why a cell costs what it costs."""

    def __init__(self, rt: Runtime) -> None:
        self.rt = rt

    async def __call__(self, query: Any) -> bytes | None:
        rt = self.rt
        rt.stats["explain_queries"] += 1
        try:
            q = decode(query.payload, CellQuery)
            ex = rt.map.explain(q.x, q.y, rt.clock(), rt.cache.names())
        except (SchemaError, ValueError) as exc:
            msg = f"cannot explain: {exc}"
            raise ValueError(msg) from None
        return encode(CellExplanationMsg(fields=ex.to_dict()))
