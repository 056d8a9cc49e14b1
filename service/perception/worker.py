"""The perception worker runtime: one segmenter or recognizer served on the bus.

A worker (``travmap worker segment|recognize``, one process each, on the
robot or a GPU box) declares, under ``travmap/<robot>/``:

* a queryable on its own key, ``perception/segment/<name>`` or
  ``perception/recognize/<name>``: the pool client sends each request to one
  worker by name (Zenoh's default query target would send every request to
  the same worker);
* a liveliness token ``perception/workers/<name>/<role>/<backend>/<capacity>``:
  clients find it, and see it vanish when the process dies (the TCP link
  drops at once, even on SIGKILL);
* its load on ``perception/load/<name>`` (a :class:`Health` with gauges
  ``in_flight``, ``capacity``, ``latency_ms``) whenever it changes;
* its counters as Health on ``health/<name>`` every ``health_period_s``
  (``travmap monitor`` shows them).

At most ``max_in_flight`` requests are worked on at once; one more is
answered at once with an error reply ("busy"), so the client tries another
worker instead of queueing behind this one. A bad request or a backend
failure is an error reply naming it; the worker carries on.
"""

from __future__ import annotations

import abc
import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from typing import Any, ClassVar, Final

import numpy as np

from schemas.codec import decode, encode
from schemas.errors import SchemaError
from schemas.messages import (
    Health,
    MaterialInfo,
    RecognizeRequest,
    RecognizeResult,
    SegmentationRequest,
    SegmentationResult,
)
from service.perception.frames import decode_jpeg, request_frame
from service.runtime.bus import Bus, BusClosedError, Publisher, Query
from service.runtime.keys import Keys, validate_chunk
from workers.perception.errors import PerceptionError
from workers.perception.protocols import MaterialGuess, MaterialRecognizer, Segmenter

__all__ = ["FAULTS", "PerceptionWorker", "RecognizeWorker", "SegmentWorker"]

log = logging.getLogger(__name__)

FAULTS: Final = ("wrong-size", "few-masks", "confidence", "wrong-id")
"""Deliberately wrong replies a segment worker can send (tests of the client's seam checks)."""

_EWMA: Final = 0.2  # weight of the newest latency sample


class PerceptionWorker(abc.ABC):
    """Common runtime of segment and recognize workers (see the module docstring)."""

    role: ClassVar[str] = "segment"

    def __init__(
        self,
        bus: Bus,
        keys: Keys,
        *,
        name: str,
        backend: str,
        max_in_flight: int = 2,
        health_period_s: float = 1.0,
        stats: Callable[[], dict[str, int]] | None = None,
    ) -> None:
        validate_chunk("worker name", name)
        validate_chunk("worker backend", backend)
        if max_in_flight < 1:
            msg = f"max_in_flight must be >= 1, got {max_in_flight}"
            raise ValueError(msg)
        self.bus = bus
        self.keys = keys
        self.name = name
        self.backend = backend
        self.max_in_flight = int(max_in_flight)
        self.health_period_s = float(health_period_s)
        self._backend_stats = stats
        self.counters: dict[str, int] = {"served": 0, "errors": 0, "bad_requests": 0, "busy": 0}
        self.in_flight = 0
        self.latency_ms = float("nan")
        self._load: Publisher | None = None
        self._health: Publisher | None = None
        self._task: asyncio.Task[None] | None = None

    @property
    def key(self) -> str:
        """The queryable this worker serves."""
        if self.role == "segment":
            return self.keys.segment_worker(self.name)
        return self.keys.recognize_worker(self.name)

    def start(self) -> None:
        """Declare the queryable, the token and the publishers; start the health task."""
        self._load = self.bus.publisher(self.keys.worker_load(self.name), congestion="drop")
        self._health = self.bus.publisher(self.keys.health(self.name), congestion="drop")
        self.bus.queryable(self.key, self._handle)
        self.bus.liveliness_token(
            self.keys.worker_token(self.name, self.role, self.backend, self.max_in_flight)
        )
        self._task = asyncio.get_running_loop().create_task(
            self._health_loop(), name=f"health {self.name}"
        )
        self._publish_load()

    async def aclose(self) -> None:
        """Stop the health task (the bus undeclares the rest when it closes)."""
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
            self._task = None

    def health(self) -> Health:
        """The worker's counters and gauges now."""
        counters = dict(self.counters)
        if self._backend_stats is not None:
            counters.update({f"backend_{k}": v for k, v in self._backend_stats().items()})
        return Health(
            node=self.name,
            stamp_ns=time.time_ns(),
            status="ok",
            counters=counters,
            gauges={
                "in_flight": float(self.in_flight),
                "capacity": float(self.max_in_flight),
                "latency_ms": self.latency_ms,
            },
        )

    def _publish_load(self) -> None:
        if self._load is None or self._load.closed:
            return
        msg = Health(
            node=self.name,
            stamp_ns=time.time_ns(),
            status="ok",
            counters={"served": self.counters["served"]},
            gauges={
                "in_flight": float(self.in_flight),
                "capacity": float(self.max_in_flight),
                "latency_ms": self.latency_ms,
            },
        )
        self._load.put(encode(msg))

    async def _health_loop(self) -> None:
        while True:
            if self._health is not None:
                try:
                    self._health.put(encode(self.health()))
                except BusClosedError:  # the session closed under us: nothing left to report
                    return
            await asyncio.sleep(self.health_period_s)

    async def _handle(self, query: Query) -> bytes | None:
        if self.in_flight >= self.max_in_flight:
            self.counters["busy"] += 1
            msg = f"busy: {self.in_flight} of {self.max_in_flight} requests in flight"
            raise LookupError(msg)  # an error reply: the client tries another worker
        self.in_flight += 1
        self._publish_load()
        t0 = time.perf_counter()
        try:
            reply = await self._serve(query.payload)
        except PerceptionError as exc:
            self.counters["errors"] += 1
            # The client maps the class name back to the exception.
            msg = f"{type(exc).__name__}: {exc}"
            raise ValueError(msg) from None
        finally:
            self.in_flight -= 1
        ms = (time.perf_counter() - t0) * 1e3
        self.latency_ms = (
            ms
            if self.latency_ms != self.latency_ms
            else ((1 - _EWMA) * self.latency_ms + _EWMA * ms)
        )
        self.counters["served"] += 1
        self._publish_load()
        return reply

    def _bad_request(self, what: str, exc: Exception) -> ValueError:
        self.counters["bad_requests"] += 1
        self._publish_load()
        return ValueError(f"bad {what}: {exc}")

    @abc.abstractmethod
    async def _serve(self, payload: bytes | None) -> bytes:
        """One request's reply (the role's message, encoded)."""


class SegmentWorker(PerceptionWorker):
    """Serves a :class:`Segmenter` on ``perception/segment/<name>``.

    ``fault`` (one of :data:`FAULTS`, for tests only) makes every reply wrong
    in that way, as a buggy backend would.
    """

    role: ClassVar[str] = "segment"

    def __init__(
        self,
        bus: Bus,
        keys: Keys,
        segmenter: Segmenter,
        *,
        name: str = "worker0",
        backend: str = "sim",
        max_in_flight: int = 2,
        health_period_s: float = 1.0,
        fault: str | None = None,
    ) -> None:
        super().__init__(
            bus, keys, name=name, backend=backend, max_in_flight=max_in_flight,
            health_period_s=health_period_s,
        )  # fmt: skip
        if fault is not None and fault not in FAULTS:
            msg = f"fault must be one of {list(FAULTS)}, got {fault!r}"
            raise ValueError(msg)
        self.segmenter = segmenter
        self.fault = fault

    @property
    def served(self) -> int:
        return self.counters["served"]

    async def _serve(self, payload: bytes | None) -> bytes:
        try:
            req = decode(payload, SegmentationRequest)  # type: ignore[arg-type]
            rgb = request_frame(req)
        except (SchemaError, ValueError) as exc:
            raise self._bad_request("segmentation request", exc) from None
        t0 = time.perf_counter()
        out = await self.segmenter.segment(rgb, req.prompts, stamp_ns=req.stamp_ns)
        res = SegmentationResult(
            request_id=req.request_id,
            stamp_ns=req.stamp_ns,
            prompts=tuple(out.prompts),
            masks=out.masks,
            confidences=np.asarray(out.confidences, dtype=np.float32),
            latency_s=time.perf_counter() - t0,
        )
        if self.fault is not None:
            res = _faulty(res, self.fault)
        return encode(res)


def _faulty(res: SegmentationResult, fault: str) -> SegmentationResult:
    kw: dict[str, Any] = {
        "request_id": res.request_id, "stamp_ns": res.stamp_ns, "prompts": res.prompts,
        "masks": res.masks, "confidences": res.confidences, "latency_s": res.latency_s,
    }  # fmt: skip
    if fault == "wrong-size":
        kw["masks"] = np.ascontiguousarray(res.masks[:, ::2, ::2])
    elif fault == "few-masks":
        kw.update(prompts=res.prompts[:-1], masks=res.masks[:-1], confidences=res.confidences[:-1])
    elif fault == "confidence":
        conf = np.array(res.confidences, dtype=np.float32)
        conf[0] = 1.2
        kw["confidences"] = conf
    elif fault == "wrong-id":
        kw["request_id"] = "not-" + res.request_id
    return SegmentationResult(**kw)


class RecognizeWorker(PerceptionWorker):
    """Serves a :class:`MaterialRecognizer` (e.g. ``OpenAIVLM``) on ``perception/recognize/<name>``.

    The API key and the HTTP link to the VLM stay with this process (on the GPU
    box); the robot sends a JPEG and the known materials over the bus.
    """

    role: ClassVar[str] = "recognize"

    def __init__(
        self,
        bus: Bus,
        keys: Keys,
        recognizer: MaterialRecognizer,
        *,
        name: str = "vlm0",
        backend: str = "openai",
        max_in_flight: int = 4,
        health_period_s: float = 1.0,
        stats: Callable[[], dict[str, int]] | None = None,
    ) -> None:
        super().__init__(
            bus, keys, name=name, backend=backend, max_in_flight=max_in_flight,
            health_period_s=health_period_s, stats=stats,
        )  # fmt: skip
        self.recognizer = recognizer

    async def _serve(self, payload: bytes | None) -> bytes:
        try:
            req = decode(payload, RecognizeRequest)  # type: ignore[arg-type]
            rgb = decode_jpeg(req.jpeg)
        except (SchemaError, ValueError) as exc:
            raise self._bad_request("recognize request", exc) from None
        hints = []
        for h in req.hints:
            with contextlib.suppress(ValueError, TypeError):  # a hint this side rejects is dropped
                hints.append(MaterialGuess(name=h.name, mu=h.mu, confidence=h.confidence))
        t0 = time.perf_counter()
        answer = await self.recognizer.recognize(rgb, hints=tuple(hints))
        return encode(
            RecognizeResult(
                request_id=req.request_id,
                stamp_ns=req.stamp_ns,
                materials=tuple(
                    MaterialInfo(name=m.name, mu=m.mu, confidence=m.confidence)
                    for m in answer.materials
                ),
                model=answer.model,
                latency_s=time.perf_counter() - t0,
            )
        )
