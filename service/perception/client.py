"""The pool clients: a :class:`Segmenter` and a :class:`MaterialRecognizer` over worker pools.

:class:`PoolSegmenter` and :class:`PoolRecognizer` satisfy the perception
Protocols, so the orchestrator cannot tell a remote pool from a local
backend. Each:

* finds live workers of its role by their liveliness tokens
  (``perception/workers/<name>/<role>/<backend>/<capacity>``), and reads the
  load each publishes on ``perception/load/<name>``;
* sends each request to one worker by its per-worker key, the least loaded:
  expected wait ``(in_flight + 1) / capacity x recent latency``; among workers
  within 25 % of the best, the one least recently used, so equal workers
  share round-robin and a new worker (no latency yet: it gets the best one's)
  takes the very next request after its token appears;
* retries a request once on another worker when the first dies (its token
  vanishes: the attempt is abandoned at once), times out (the first attempt
  gets half the remaining deadline when another worker is alive), answers
  busy or with an error, or sends a reply that fails the seam checks
  (:mod:`service.perception.validate`: counted, logged once per worker,
  skipped), all within the caller's deadline;
* with no worker alive, waits for one until the deadline, then raises the
  backend's error (``SegmenterError`` / ``VLMError``): the service maps
  geometry only, health says friction is stale (:attr:`stale`), and the
  next request after a worker returns goes to it.

Counters (:meth:`counters`): ``requests_per_worker`` (answers by worker),
``retries`` (``seg_retries`` for the segmenter), ``no_worker``,
``bad_replies``, ``failures``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
import uuid
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Final, TypeVar

import numpy as np
import numpy.typing as npt

from schemas.codec import decode, encode
from schemas.errors import SchemaError
from schemas.messages import (
    Health,
    MaterialInfo,
    RecognizeRequest,
    RecognizeResult,
    SegmentationResult,
)
from service.perception.frames import FrameTransport, encode_jpeg, segmentation_request
from service.perception.validate import check_recognition, check_segmentation
from service.runtime.bus import Bus, BusError, LivelinessWatch, Subscription
from service.runtime.keys import Keys, parse_worker_token
from workers.perception import errors as perr
from workers.perception.protocols import (
    MaterialAnswer,
    MaterialGuess,
    SegmentationOutput,
    check_rgb,
)

__all__ = [
    "PoolClient",
    "PoolRecognizer",
    "PoolSegmenter",
    "WorkerPool",
    "WorkerState",
    "pool_report",
]

log = logging.getLogger(__name__)

_T = TypeVar("_T")
_EWMA: Final = 0.3  # weight of the newest latency sample
_BAND: Final = 1.25  # workers within this factor of the best score count as equal
_DEFAULT_LATENCY_S: Final = 0.1  # before any worker has answered


@dataclass(eq=False)
class WorkerState:
    """What the client knows about one live worker."""

    name: str
    backend: str
    capacity: int
    token: str
    key: str
    gone: asyncio.Future[None]
    in_flight: int = 0
    reported_in_flight: int = 0
    latency_s: float | None = None
    penalty: float = 0.0
    last_dispatch: float = -math.inf
    answered: int = 0
    failures: int = 0
    bad: int = 0
    logged_bad: bool = False

    def score(self, default_latency_s: float) -> float:
        """Expected seconds until this worker would answer one more request."""
        load = max(self.in_flight, self.reported_in_flight)
        lat = self.latency_s if self.latency_s is not None else default_latency_s
        return (load + 1) / self.capacity * lat * (1.0 + self.penalty)


class _AttemptFailed(Exception):  # noqa: N818 -- control flow inside the client only
    def __init__(self, why: str, *, worker_error: str | None = None) -> None:
        super().__init__(why)
        self.worker_error = worker_error


class _BadReply(Exception):  # noqa: N818
    pass


def _consume(fut: asyncio.Future[Any]) -> None:
    """Retrieve an abandoned query's outcome, so asyncio does not log it as lost."""
    if not fut.cancelled():
        fut.exception()


class WorkerPool:
    """The live workers of one role, from their liveliness tokens and load reports."""

    def __init__(self, bus: Bus, keys: Keys, role: str) -> None:
        self.bus = bus
        self.keys = keys
        self.role = role
        self.workers: dict[str, WorkerState] = {}
        self.appeared = 0
        self.disappeared = 0
        self._changed = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []
        self._watch: LivelinessWatch | None = None
        self._loads: Subscription | None = None

    @property
    def started(self) -> bool:
        return self._watch is not None

    def start(self) -> None:
        """Watch tokens (those alive now first) and load reports; idempotent."""
        if self._watch is not None:
            return
        self._watch = self.bus.watch_liveliness(self.keys.workers, history=True)
        self._loads = self.bus.subscribe(self.keys.worker_loads, maxsize=64)
        loop = asyncio.get_running_loop()
        self._tasks = [
            loop.create_task(self._watch_tokens(self._watch), name=f"{self.role} pool tokens"),
            loop.create_task(self._watch_loads(self._loads), name=f"{self.role} pool loads"),
        ]

    async def aclose(self) -> None:
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks = []
        for w in self.workers.values():
            if not w.gone.done():
                w.gone.set_result(None)

    def _key_of(self, name: str) -> str:
        if self.role == "segment":
            return self.keys.segment_worker(name)
        return self.keys.recognize_worker(name)

    async def _watch_tokens(self, watch: LivelinessWatch) -> None:
        loop = asyncio.get_running_loop()
        async for key, alive in watch:
            tok = parse_worker_token(self.keys, key)
            if tok is None or tok.role != self.role:
                continue
            old = self.workers.get(tok.name)
            if alive:
                if old is not None and old.token == key:
                    continue
                if old is not None and not old.gone.done():
                    old.gone.set_result(None)
                self.workers[tok.name] = WorkerState(
                    name=tok.name, backend=tok.backend, capacity=tok.capacity, token=key,
                    key=self._key_of(tok.name), gone=loop.create_future(),
                )  # fmt: skip
                self.appeared += 1
                log.info("%s worker %s (%s, %d in flight) joined", self.role, tok.name,
                         tok.backend, tok.capacity)  # fmt: skip
            elif old is not None and old.token == key:
                del self.workers[tok.name]
                self.disappeared += 1
                if not old.gone.done():
                    old.gone.set_result(None)  # abandons its requests in flight
                log.warning("%s worker %s left", self.role, tok.name)
            self._changed.set()

    async def _watch_loads(self, sub: Subscription) -> None:
        async for sample in sub:
            try:
                h = decode(sample.payload, Health)
            except SchemaError:
                continue
            w = self.workers.get(h.node)
            in_flight = h.gauges.get("in_flight")
            if w is not None and isinstance(in_flight, float) and math.isfinite(in_flight):
                w.reported_in_flight = int(in_flight)

    def alive(self, exclude: frozenset[str] = frozenset()) -> list[WorkerState]:
        return [w for w in self.workers.values() if w.name not in exclude]

    def pick(self, exclude: frozenset[str] = frozenset()) -> WorkerState | None:
        """The worker to send the next request to (see the module docstring), or None."""
        cands = self.alive(exclude)
        if not cands:
            return None
        known = [w.latency_s for w in self.workers.values() if w.latency_s is not None]
        default = min(known) if known else _DEFAULT_LATENCY_S
        scores = {w.name: w.score(default) for w in cands}
        best = min(scores.values())
        band = [w for w in cands if scores[w.name] <= best * _BAND + 1e-3]
        return min(band, key=lambda w: w.last_dispatch)

    async def wait_for_worker(
        self, deadline: float, exclude: frozenset[str] = frozenset()
    ) -> WorkerState | None:
        """A worker as soon as one is alive, or None at ``deadline`` (monotonic s)."""
        while True:
            w = self.pick(exclude)
            remaining = deadline - time.monotonic()
            if w is not None or remaining <= 0:
                return w
            self._changed.clear()
            # asyncio.timeout, not wait_for: on Python 3.11 wait_for returns the result
            # when the event fires as the caller is cancelled (a worker leaving during
            # shutdown), losing the cancellation and hanging the service's stop.
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(remaining):
                    await self._changed.wait()


class PoolClient:
    """Dispatch with one retry, counters and staleness; shared by both clients."""

    role: str = "segment"
    error: type[perr.PerceptionError] = perr.SegmenterError

    def __init__(self, bus: Bus, keys: Keys, *, timeout_s: float) -> None:
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            msg = f"timeout_s must be > 0, got {timeout_s}"
            raise ValueError(msg)
        self.bus = bus
        self.keys = keys
        self.timeout_s = float(timeout_s)
        self.pool = WorkerPool(bus, keys, self.role)
        self.requests = 0
        self.failures = 0
        self.retries = 0
        self.no_worker = 0
        self.bad_replies = 0
        self.requests_per_worker: Counter[str] = Counter()
        self.last_ok_s: float | None = None

    def start(self) -> None:
        """Start watching workers (also done by the first request)."""
        self.pool.start()

    async def aclose(self) -> None:
        await self.pool.aclose()

    @property
    def workers_alive(self) -> int:
        """Live workers of this role now."""
        return len(self.pool.workers)

    @property
    def stale(self) -> bool:
        """True while no worker of this role is alive: its map layer gets no new data."""
        return self.pool.started and not self.pool.workers

    def counters(self) -> dict[str, int]:
        return {
            "requests": self.requests, "failures": self.failures, "retries": self.retries,
            "no_worker": self.no_worker, "bad_replies": self.bad_replies,
            "workers_alive": self.workers_alive,
        }  # fmt: skip

    async def _dispatch(self, payload: bytes, accept: Callable[[bytes], _T]) -> tuple[_T, float]:
        """Send ``payload`` to one worker (retried once on another); returns (value, seconds)."""
        self.pool.start()
        self.requests += 1
        t0 = time.monotonic()
        deadline = t0 + self.timeout_s
        tried: frozenset[str] = frozenset()
        why = "no worker answered"
        worker_error: str | None = None
        for attempt in (0, 1):
            w = self.pool.pick(tried)
            if w is None and attempt == 0:
                self.no_worker += 1
                w = await self.pool.wait_for_worker(deadline, tried)
                if w is None:
                    why = f"no {self.role} worker alive within {self.timeout_s:g} s"
            if w is None:
                break
            remaining = deadline - time.monotonic()
            if remaining <= 1e-3:
                why += "; deadline spent"
                break
            if attempt == 1:
                self.retries += 1
            tried = tried | {w.name}
            # Leave the retry half the time when someone could take it.
            budget = remaining / 2 if attempt == 0 and self.pool.alive(tried) else remaining
            try:
                value = await self._attempt(w, payload, budget, accept)
            except _AttemptFailed as exc:
                why, worker_error = str(exc), exc.worker_error
                if worker_error is not None and not self._retry_worker_error(worker_error):
                    break
                continue
            self.last_ok_s = time.monotonic()
            return value, time.monotonic() - t0
        self.failures += 1
        raise self._failure(why, worker_error)

    def _retry_worker_error(self, text: str) -> bool:
        return True

    def _failure(self, why: str, worker_error: str | None) -> perr.PerceptionError:
        return self.error(f"{self.role} request failed: {why}")

    async def _attempt(
        self, w: WorkerState, payload: bytes, budget_s: float, accept: Callable[[bytes], _T]
    ) -> _T:
        w.in_flight += 1
        w.last_dispatch = time.monotonic()
        t0 = time.perf_counter()
        get = asyncio.ensure_future(self.bus.get(w.key, payload, timeout_s=budget_s))
        try:
            waiters: set[asyncio.Future[Any]] = {get, w.gone}
            await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
            if not get.done():
                w.failures += 1
                msg = f"worker {w.name} went away mid-request"
                raise _AttemptFailed(msg)
            try:
                replies = get.result()
            except (BusError, TimeoutError) as exc:
                raise self._failed(w, f"worker {w.name}: {exc}") from None
        finally:
            w.in_flight -= 1
            if not get.done():  # abandoned (the worker left, or we are cancelled)
                get.cancel()
            get.add_done_callback(_consume)
        ok = [r for r in replies if r.ok]
        if not ok:
            errs = [r.error or "" for r in replies]
            if not errs:
                raise self._failed(w, f"worker {w.name} did not answer (gone?)")
            if any(e == "Timeout" for e in errs):
                raise self._failed(w, f"worker {w.name} timed out after {budget_s:.2f} s")
            text = errs[0]
            raise self._failed(w, f"worker {w.name}: {text}", worker_error=text)
        try:
            value = accept(ok[0].payload)
        except _BadReply as exc:
            self.bad_replies += 1
            w.bad += 1
            w.penalty = min(8.0, w.penalty * 2 + 1)
            if not w.logged_bad:  # once per worker: a broken worker must not flood the log
                w.logged_bad = True
                log.warning("skipping a bad reply from %s worker %s: %s (logged once)",
                            self.role, w.name, exc)  # fmt: skip
            msg = f"bad reply from worker {w.name}: {exc}"
            raise _AttemptFailed(msg) from None
        dt = time.perf_counter() - t0
        w.latency_s = dt if w.latency_s is None else (1 - _EWMA) * w.latency_s + _EWMA * dt
        w.penalty *= 0.5
        w.answered += 1
        self.requests_per_worker[w.name] += 1
        return value

    def _failed(self, w: WorkerState, why: str, *, worker_error: str | None = None) -> Exception:
        w.failures += 1
        w.penalty = min(8.0, w.penalty * 2 + 1)
        return _AttemptFailed(why, worker_error=worker_error)


class PoolSegmenter(PoolClient):
    """A :class:`~workers.perception.protocols.Segmenter` over the segmentation workers.

    Args:
        bus, keys: the session and the robot's keys.
        timeout_s: the caller's deadline per request, seconds, retry included.
        transport: ``"jpeg"`` (the uplink; ~20x smaller) or ``"raw"`` (loopback).
        jpeg_quality: 1..100.
    """

    role = "segment"
    error = perr.SegmenterError

    def __init__(
        self,
        bus: Bus,
        keys: Keys,
        *,
        timeout_s: float = 5.0,
        transport: FrameTransport = "jpeg",
        jpeg_quality: int = 90,
    ) -> None:
        super().__init__(bus, keys, timeout_s=timeout_s)
        if transport not in ("jpeg", "raw"):
            msg = f"transport must be 'jpeg' or 'raw', got {transport!r}"
            raise ValueError(msg)
        if not 1 <= jpeg_quality <= 100:
            msg = f"jpeg_quality must be in [1, 100], got {jpeg_quality}"
            raise ValueError(msg)
        self.transport: FrameTransport = transport
        self.jpeg_quality = int(jpeg_quality)

    @property
    def seg_retries(self) -> int:
        return self.retries

    async def segment(
        self, rgb: npt.NDArray[np.uint8], prompts: Sequence[str], *, stamp_ns: int = 0
    ) -> SegmentationOutput:
        """One mask and confidence per prompt, from one worker of the pool.

        Raises:
            ValueError: ``rgb`` is not an RGB image.
            SegmenterError: no worker answered well within ``timeout_s``.
        """
        check_rgb(rgb)
        ps = tuple(prompts)
        req_id = uuid.uuid4().hex

        def build() -> bytes:
            req = segmentation_request(
                req_id, rgb, ps, stamp_ns=stamp_ns, transport=self.transport,
                quality=self.jpeg_quality,
            )  # fmt: skip
            return encode(req)

        try:
            # In a worker thread: the JPEG encoding (~5-10 ms for 848x480) on the event
            # loop held up every scan that arrived meanwhile (issue 22: the latency tail).
            payload = await asyncio.to_thread(build)
        except (TypeError, ValueError) as exc:
            raise perr.SegmenterError(f"cannot build the request: {exc}") from None
        size = (int(rgb.shape[0]), int(rgb.shape[1]))

        def accept(payload: bytes) -> SegmentationResult:
            try:
                res = decode(payload, SegmentationResult)
            except SchemaError as exc:
                raise _BadReply(str(exc)) from None
            why = check_segmentation(res, request_id=req_id, prompts=ps, frame_size=size)
            if why is not None:
                raise _BadReply(why)
            return res

        res, dt = await self._dispatch(payload, accept)
        return SegmentationOutput(
            prompts=ps,
            masks=res.masks,
            confidences=np.asarray(res.confidences, dtype=np.float32),
            latency_s=dt,
        )


_VLM_ERRORS: Final[dict[str, type[perr.VLMError]]] = {
    "VLMQuotaExceeded": perr.VLMQuotaExceeded,
    "VLMRateLimited": perr.VLMRateLimited,
    "VLMResponseError": perr.VLMResponseError,
    "VLMTimeout": perr.VLMTimeout,
    "VLMError": perr.VLMError,
}


def _vlm_error_class(text: str) -> type[perr.VLMError] | None:
    # The worker's error reply reads "ValueError: <VLM error class>: <message>".
    head = text.removeprefix("ValueError: ").split(":", 1)[0].strip()
    return _VLM_ERRORS.get(head)


class PoolRecognizer(PoolClient):
    """A :class:`~workers.perception.protocols.MaterialRecognizer` over recognize workers.

    The frame is JPEG-encoded here (quality ``jpeg_quality``); the worker holds
    the VLM link and its key. A VLM error the worker reports (rate limit,
    refusal, timeout after its own retries) is raised as the same class here
    and not retried on another worker (they share the endpoint); a worker
    that dies, times out, is busy or answers badly is.
    """

    role = "recognize"
    error = perr.VLMError

    def __init__(
        self,
        bus: Bus,
        keys: Keys,
        *,
        timeout_s: float = 60.0,
        jpeg_quality: int = 85,
        max_materials: int = 3,
        mu_max: float = 1.5,
        model: str = "pool",
    ) -> None:
        super().__init__(bus, keys, timeout_s=timeout_s)
        self.jpeg_quality = int(jpeg_quality)
        self.max_materials = int(max_materials)
        self.mu_max = float(mu_max)
        self.model = model

    def _retry_worker_error(self, text: str) -> bool:
        return _vlm_error_class(text) is None

    def _failure(self, why: str, worker_error: str | None) -> perr.PerceptionError:
        cls = _vlm_error_class(worker_error) if worker_error is not None else None
        if cls is None:
            return perr.VLMError(f"recognize request failed: {why}")
        text = worker_error.removeprefix("ValueError: ") if worker_error else why
        return cls(text)

    async def recognize(
        self, rgb: npt.NDArray[np.uint8], *, hints: Sequence[MaterialGuess] = ()
    ) -> MaterialAnswer:
        """The ground materials of ``rgb`` from one recognize worker.

        Raises:
            ValueError: ``rgb`` is not an RGB image.
            VLMError: or its subclass the worker reported; no worker answered.
        """
        check_rgb(rgb)
        req_id = uuid.uuid4().hex
        # The JPEG in a worker thread, off the event loop (the scan path runs there).
        jpeg = await asyncio.to_thread(encode_jpeg, rgb, self.jpeg_quality)
        req = RecognizeRequest(
            request_id=req_id,
            stamp_ns=0,
            jpeg=jpeg,
            hints=tuple(MaterialInfo(name=h.name, mu=h.mu, confidence=h.confidence) for h in hints),
        )

        def accept(payload: bytes) -> RecognizeResult:
            try:
                res = decode(payload, RecognizeResult)
            except SchemaError as exc:
                raise _BadReply(str(exc)) from None
            why = check_recognition(
                res, request_id=req_id, max_materials=self.max_materials, mu_max=self.mu_max
            )
            if why is not None:
                raise _BadReply(why)
            return res

        res, dt = await self._dispatch(encode(req), accept)
        try:
            materials = tuple(
                MaterialGuess(name=m.name, mu=m.mu, confidence=m.confidence) for m in res.materials
            )
        except (TypeError, ValueError) as exc:
            self.bad_replies += 1
            raise perr.VLMResponseError(f"bad recognize reply: {exc}") from None
        return MaterialAnswer(materials=materials, latency_s=dt, model=res.model)


def pool_report(
    segmenter: object, recognizer: object
) -> tuple[dict[str, int], dict[str, float], bool]:
    """Health counters, gauges and "friction is stale" of whichever of the two are pools.

    counters: ``seg_requests[<worker>]`` (answers per worker), ``seg_retries``,
    ``seg_no_worker``, ``seg_bad_replies``, ``seg_pool_failures``, the same with
    ``vlm_`` for a recognize pool. gauges: ``seg_workers_alive`` (and ``vlm_``),
    ``friction_stale`` 1/0. Stale: a pool with no live worker, so the map gets
    geometry only (or no new materials) until one returns. A local segmenter or
    an HTTP VLM client contributes nothing.
    """
    counters: dict[str, int] = {}
    gauges: dict[str, float] = {}
    stale = False
    for prefix, p in (("seg", segmenter), ("vlm", recognizer)):
        if not isinstance(p, PoolClient):
            continue
        counters.update({
            f"{prefix}_retries": p.retries, f"{prefix}_no_worker": p.no_worker,
            f"{prefix}_bad_replies": p.bad_replies, f"{prefix}_pool_failures": p.failures,
        })  # fmt: skip
        for name, n in p.requests_per_worker.items():
            counters[f"{prefix}_requests[{name}]"] = n
        gauges[f"{prefix}_workers_alive"] = float(p.workers_alive)
        stale = stale or p.stale
    if counters:
        gauges["friction_stale"] = float(stale)
    return counters, gauges, stale
