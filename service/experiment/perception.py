"""The simulated VLM and segmenter in process, their latency spent on the loop's clock.

In ``travmap demo`` the VLM simulator answers over HTTP and the segmenter
over a Zenoh queryable, both in wall time. On the virtual clock neither
transport can run, so the same simulators are called directly:

* :class:`SimRecognizer` asks :meth:`VLMSimServer.simulate
  <workers.sim.vlm_server.VLMSimServer.simulate>` (the HTTP server's own
  answering code and seeded draws, without the socket) and then
  ``await asyncio.sleep(latency)``: the answer arrives ``latency`` seconds
  of loop time after the request, 3-6 s by default, whatever the CPU does.
  Its answer goes through the real client's validation
  (:func:`workers.perception.openai_vlm.parse_materials`).
* :class:`TimedSegmenter` runs :class:`workers.sim.segmenter.SimSegmenter`
  (masks from the renderer's labels) and then sleeps its latency, drawn
  from its own seeded generator, so the result never depends on how long
  the masks took in wall time.

Both log ``(requested_at, latency, answered_at)`` in loop time, so tests
can check that no answer arrives before its request plus its latency.
"""

from __future__ import annotations

import asyncio
import json
import random
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from workers.perception.errors import VLMError
from workers.perception.openai_vlm import parse_materials
from workers.perception.protocols import (
    MaterialAnswer,
    MaterialGuess,
    SegmentationOutput,
    Segmenter,
    check_rgb,
)
from workers.sim.vlm_server import VLMSimServer

__all__ = ["SimRecognizer", "TimedCall", "TimedSegmenter"]


@dataclass(frozen=True, slots=True)
class TimedCall:
    """One call on the loop's clock: asked at ``requested_at``, answered at ``answered_at``
    (seconds of loop time), after a drawn ``latency`` (s)."""

    requested_at: float
    latency: float
    answered_at: float


class SimRecognizer:
    """The MaterialRecognizer Protocol over the VLM simulator, without HTTP.

    Args:
        server: a :class:`VLMSimServer` (not started) holding the registry,
            the material table, the latency range and the seed.
        mu_max: the client's bound on mu (the map's ``mu_max``).
        max_materials: materials an answer may name.
    """

    def __init__(self, server: VLMSimServer, *, mu_max: float = 1.5, max_materials: int = 3):
        self.server = server
        self.mu_max = float(mu_max)
        self.max_materials = int(max_materials)
        self.calls: list[TimedCall] = []
        self._closed = False

    async def recognize(
        self, rgb: npt.NDArray[np.uint8], *, hints: Sequence[MaterialGuess] = ()
    ) -> MaterialAnswer:
        check_rgb(rgb)
        if self._closed:
            msg = "SimRecognizer is closed"
            raise VLMError(msg)
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        # The client writes mu to three decimals into the prompt; the server reads that.
        latency, materials = self.server.simulate(rgb, [(h.name, round(h.mu, 3)) for h in hints])
        if materials is None:
            msg = "the VLM simulator has no registered frame to answer from"
            raise VLMError(msg)
        await asyncio.sleep(latency)
        guesses = parse_materials(
            json.dumps({"materials": materials}),
            max_materials=self.max_materials,
            mu_max=self.mu_max,
        )
        t1 = loop.time()
        self.calls.append(TimedCall(t0, latency, t1))
        return MaterialAnswer(materials=guesses, latency_s=t1 - t0, model=self.server.model)

    async def aclose(self) -> None:
        self._closed = True


class TimedSegmenter:
    """A Segmenter whose answer comes ``latency_s`` of loop time after the call.

    Args:
        inner: the segmenter doing the work (its own latency should be 0).
        latency_s: fixed seconds, or ``(low, high)`` for a uniform draw.
        seed: seed of the latency draws.
    """

    def __init__(
        self,
        inner: Segmenter,
        *,
        latency_s: float | tuple[float, float] = 0.15,
        seed: int | None = None,
    ) -> None:
        lo, hi = (latency_s, latency_s) if isinstance(latency_s, int | float) else latency_s
        if not 0.0 <= lo <= hi:
            msg = f"latency_s must be >= 0 or (low, high) with low <= high, got {latency_s}"
            raise ValueError(msg)
        self.inner = inner
        self.latency_s = (float(lo), float(hi))
        self._rng = random.Random(seed)
        self.calls: list[TimedCall] = []

    async def segment(
        self, rgb: npt.NDArray[np.uint8], prompts: Sequence[str], *, stamp_ns: int = 0
    ) -> SegmentationOutput:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        latency = self._rng.uniform(*self.latency_s)
        out = await self.inner.segment(rgb, prompts, stamp_ns=stamp_ns)
        await asyncio.sleep(max(0.0, t0 + latency - loop.time()))
        t1 = loop.time()
        self.calls.append(TimedCall(t0, latency, t1))
        return SegmentationOutput(
            prompts=out.prompts, masks=out.masks, confidences=out.confidences, latency_s=t1 - t0
        )

    async def aclose(self) -> None:
        await self.inner.aclose()
