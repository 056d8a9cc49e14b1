"""Health and explanations: the service's own state, on ``health/<node>`` and ``map/explain``."""

from __future__ import annotations

import asyncio
import time
from typing import Any

from schemas.codec import decode, encode
from schemas.errors import SchemaError
from schemas.messages import CellExplanationMsg, CellQuery, Health
from service.pipelines.context import Runtime
from service.pipelines.publish import MapPublisher
from service.pipelines.vlm import VlmScheduler

__all__ = ["Explainer", "HealthReporter"]


class HealthReporter:
    """Publishes the counters and gauges every ``service.health_period_s``."""

    def __init__(self, rt: Runtime, node: str, publisher: MapPublisher, vlm: VlmScheduler) -> None:
        self.rt = rt
        self.node = node
        self.publisher = publisher
        self.vlm = vlm
        self._pub = rt.bus.publisher(rt.keys.health(node), congestion="drop")

    def message(self) -> Health:
        rt = self.rt
        counters = dict(rt.stats)
        counters.update({f"bus_{k}": v for k, v in rt.bus.stats().items() if isinstance(v, int)})
        return Health(
            node=self.node,
            stamp_ns=time.time_ns(),
            status="ok",
            counters=counters,
            gauges={
                "unexplained": self.vlm.unexplained,
                "materials": float(len(rt.cache)),
                **self.publisher.latency_gauges(),
            },
        )

    async def run(self) -> None:
        while True:
            await asyncio.sleep(self.rt.cfg.service.health_period_s)
            # Keeps the cached full grids (what late joiners get) no older than this period.
            self.publisher.refresh()
            self._pub.put(encode(self.message()))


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
