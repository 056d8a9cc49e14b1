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

``queue_<key>`` gauges: samples buffered now per subscription, i.e. how far
that consumer is behind (``travmap soak`` samples them).

``stage_<name>_ms_p50`` / ``_p99`` gauges: where the scan-to-grid latency
goes, per stage, and how long each map-lock holder holds it
(``lock_hold_<who>``), from the last 500 (service/pipelines/latency.py).
"""

from __future__ import annotations

import asyncio
import functools
import logging
import time
from collections import deque
from typing import Any

from schemas.codec import decode, encode
from schemas.errors import SchemaError
from schemas.messages import CellExplanationMsg, CellQuery, Health
from service.perception.client import pool_report
from service.pipelines.context import Runtime, loop_time
from service.pipelines.publish import MapPublisher
from service.pipelines.vlm import VlmScheduler

__all__ = ["Explainer", "HealthReporter"]

log = logging.getLogger(__name__)

#: Counters whose rise within the window degrades health (reason, counters).
RISING: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("segmentation_failing", ("seg_failures",)),
    ("vlm_failing", ("vlm_failures",)),
    ("input_rejected", ("bad_messages", "bad_frames")),
    # A transform refused as implausible (service.runtime.poses): the map keeps its place.
    ("pose_refused", ("poses_refused",)),
    # A scan (or a camera's reach) wider than the resident window: the window
    # covers its centre and the points beyond are dropped (grid.max_extent_m or
    # grid.max_resident_mb too small for the sensor's range).
    ("map_at_extent_cap", ("map_boxes_clipped",)),
)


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
        self._started = loop_time()
        # (monotonic time, counters) snapshots covering the last health_window_s.
        self._history: deque[tuple[float, dict[str, int]]] = deque()
        self._last_reasons: tuple[str, ...] = ()

    def tile_gauges(self) -> dict[str, float]:
        """The map's tile memory: resident and stored tiles, and their MB."""
        st = self.rt.map.tile_stats()
        return {
            "map_resident_tiles": float(st.resident_tiles),
            "map_resident_mb": st.resident_bytes / 2**20,
            "map_stored_tiles": float(st.stored_tiles),
            "map_stored_mb": st.stored_bytes / 2**20,
            "map_tile_load_errors": float(st.load_errors),
        }

    def reasons(self, counters: dict[str, int], now: float) -> list[str]:
        """Why the service is degraded now (empty: ok). ``now``: :func:`loop_time`, s."""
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
        return out

    def material_gauges(self) -> dict[str, float]:
        """Per material (its fleet-wide name): ``mu_vlm[...]``, the VLM's answer (the
        prior's mean), and ``mu_used[...]``, the mu the map uses (learnt where the
        wheels said more). ``travmap demo`` scores both against the truth."""
        cache = self.rt.cache
        out: dict[str, float] = {}
        for mid in cache.materials:
            name = cache.fleet_name(mid)
            out[f"mu_vlm[{name}]"] = float(cache.prior_of(mid)[0])
            out[f"mu_used[{name}]"] = float(cache.mu_of(mid))
        return out

    def message(self) -> Health:
        rt = self.rt
        counters = dict(rt.stats)
        counters.update({f"bus_{k}": v for k, v in rt.bus.stats().items() if isinstance(v, int)})
        pool_counters, pool_gauges, stale = pool_report(self.segmenter, self.recognizer)
        counters.update(pool_counters)
        counters["map_boxes_clipped"] = rt.map.tile_stats().clipped
        # Map puts off the loop: what waited too long behind a stalled link, and failures.
        if self.publisher.put_thread is not None:
            puts = self.publisher.put_thread.stats
            counters.update({f"map_puts_{k}": v for k, v in puts.items()})
        reasons = self.reasons(counters, loop_time())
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
                **rt.lag.gauges(),
                **self.tile_gauges(),
                **self.material_gauges(),
                **{f"queue_{k}": float(d) for k, d in rt.bus.queue_depths().items()},
                **{f"degraded_{r}": 1.0 for r in reasons},
            },
        )

    async def run(self) -> None:
        while True:
            await asyncio.sleep(self.rt.cfg.service.health_period_s)
            # Keeps the cached full grids (what late joiners get) no older than this period.
            # It reads the map's arrays: under the map lock, as every reader does.
            # One stream per hold: the scan path never waits for all four grids.
            for key in self.publisher.streams:
                await self.rt.in_map(
                    functools.partial(self.publisher.refresh_one, key), who="refresh"
                )
            self._pub.put(encode(self.message()))
            self.rt.warn.flush()


class Explainer:
    """Answers ``map/explain``: why a cell costs what it costs."""

    def __init__(self, rt: Runtime) -> None:
        self.rt = rt

    async def __call__(self, query: Any) -> bytes | None:
        rt = self.rt
        rt.stats["explain_queries"] += 1
        try:
            q = decode(query.payload, CellQuery)
            names = rt.cache.names()
            now = rt.clock()
            ex = await rt.in_map(lambda: rt.map.explain(q.x, q.y, now, names), who="explain")
            material, _ = await rt.in_map(
                lambda: rt.map.ground_under(q.x, q.y, (1.0, 0.0)), who="explain"
            )
        except (SchemaError, ValueError) as exc:
            msg = f"cannot explain: {exc}"
            raise ValueError(msg) from None
        fields = ex.to_dict()
        cache = rt.cache
        if material in cache.materials:
            # Where the cell's mu comes from: the VLM's answers, and what the wheels felt.
            params = cache.learning
            if params is None:
                fields["mu_source"] = f"VLM {cache.materials[material].mu:.2f}"
            else:
                fields["mu_source"] = cache.posterior_of(material, params).explain()
        return encode(CellExplanationMsg(fields=fields))
