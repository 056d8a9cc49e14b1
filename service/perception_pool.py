"""Segmentation across the bus: a Zenoh queryable worker and its client.

A segmentation worker (SAM3 on a GPU box, or the simulator) serves any
:class:`~workers.perception.protocols.Segmenter` on
``travmap/<robot>/perception/segment`` and holds a liveliness token under
``travmap/<robot>/perception/workers/<name>``, so the service sees workers
come and go (the edge/cloud split). The client, :class:`ZenohSegmenter`,
satisfies the same Protocol, so the orchestrator cannot tell a local
segmenter from a remote pool.
"""

from __future__ import annotations

import logging
import time
import uuid
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.codec import decode, encode
from schemas.errors import SchemaError
from schemas.messages import Image, SegmentationRequest, SegmentationResult
from service.bus import Bus
from service.keys import Keys
from workers.perception.errors import PerceptionError, SegmenterError
from workers.perception.protocols import SegmentationOutput, Segmenter

__all__ = ["SegmentationWorker", "ZenohSegmenter"]

log = logging.getLogger(__name__)


class ZenohSegmenter:
    """The Segmenter Protocol, answered by whichever worker serves the key."""

    def __init__(self, bus: Bus, keys: Keys, *, timeout_s: float = 5.0) -> None:
        self.bus = bus
        self.keys = keys
        self.timeout_s = timeout_s
        self.requests = 0
        self.failures = 0

    async def segment(
        self, rgb: npt.NDArray[np.uint8], prompts: Sequence[str], *, stamp_ns: int = 0
    ) -> SegmentationOutput:
        self.requests += 1
        req = SegmentationRequest(
            request_id=uuid.uuid4().hex,
            stamp_ns=stamp_ns,
            image=Image(stamp_ns=stamp_ns, frame="camera", encoding="rgb8", data=rgb, seq=0),
            prompts=tuple(prompts),
        )
        t0 = time.perf_counter()
        replies = await self.bus.get(
            self.keys.perception_segment, encode(req), timeout_s=self.timeout_s
        )
        ok = [r for r in replies if r.ok]
        if not ok:
            self.failures += 1
            why = "; ".join(r.error or "" for r in replies) or "no segmentation worker answered"
            msg = f"segmentation failed: {why}"
            raise SegmenterError(msg)
        try:
            res = decode(ok[0].payload, SegmentationResult)
        except SchemaError as exc:
            self.failures += 1
            msg = f"segmentation worker sent a bad result: {exc}"
            raise SegmenterError(msg) from None
        return SegmentationOutput(
            prompts=tuple(res.prompts),
            masks=res.masks,
            confidences=np.asarray(res.confidences, dtype=np.float32),
            latency_s=time.perf_counter() - t0,
        )

    async def aclose(self) -> None:
        return None


class SegmentationWorker:
    """Serves a local Segmenter on the bus, with a liveliness token."""

    def __init__(
        self, bus: Bus, keys: Keys, segmenter: Segmenter, *, name: str = "worker0"
    ) -> None:
        self.bus = bus
        self.keys = keys
        self.segmenter = segmenter
        self.name = name
        self.served = 0
        self.errors = 0

    def start(self) -> None:
        self.bus.queryable(self.keys.perception_segment, self._handle)
        self.bus.liveliness_token(self.keys.worker(self.name))

    async def _handle(self, query: Any) -> bytes | None:
        try:
            req = decode(query.payload, SegmentationRequest)
        except SchemaError as exc:
            self.errors += 1
            msg = f"bad segmentation request: {exc}"
            raise ValueError(msg) from None
        rgb = req.image.data if req.image.encoding == "rgb8" else req.image.data[..., ::-1]
        t0 = time.perf_counter()
        try:
            out = await self.segmenter.segment(
                np.ascontiguousarray(rgb), req.prompts, stamp_ns=req.stamp_ns
            )
        except PerceptionError as exc:
            self.errors += 1
            raise ValueError(str(exc)) from None  # answered as an error reply
        self.served += 1
        res = SegmentationResult(
            request_id=req.request_id,
            stamp_ns=req.stamp_ns,
            prompts=tuple(out.prompts),
            masks=out.masks,
            confidences=np.asarray(out.confidences, dtype=np.float32),
            latency_s=time.perf_counter() - t0,
        )
        return encode(res)
