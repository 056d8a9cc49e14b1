"""An in-process bus for experiments: the part of :class:`service.runtime.bus.Bus` the
orchestrator uses, delivered on the event loop instead of Zenoh's threads.

Why a double: Zenoh delivers samples on its own threads in wall time, so a
run on the virtual clock (:mod:`service.experiment.clock`) cannot use it.
This bus keeps the real one's semantics where the orchestrator can see them:

* ``put`` returns at once; each matching subscription receives the sample
  on a later loop iteration (``call_soon``), as a Zenoh callback hands it
  to the loop;
* a subscription buffers the newest ``maxsize`` samples and counts the
  older ones it dropped (``received``/``dropped``);
* key expressions match as Zenoh's do (``zenoh.KeyExpr.intersects``);
* a queryable's handler answers ``get`` with a payload, an error reply or
  nothing;
* ``stats()`` has the same ``"<key>:<counter>"`` shape.

It also keeps the newest sample of every key (:meth:`latest`), as a Zenoh
storage would, so an experiment reads the final maps without subscribing.
The real-time demo (``travmap demo``) stays the integration check on Zenoh.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import Counter, deque
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Self

import zenoh

from service.runtime.bus import BusClosedError, Query, Reply, Sample

__all__ = ["MemoryBus"]

log = logging.getLogger(__name__)

QueryHandler = Callable[[Query], Awaitable[bytes | None]]


def _matches(expr: str, key: str) -> bool:
    if expr == key:
        return True
    if not any(c in expr for c in "*$") and not any(c in key for c in "*$"):
        return False
    return bool(zenoh.KeyExpr(expr).intersects(zenoh.KeyExpr(key)))


class _Publisher:
    def __init__(self, bus: MemoryBus, key: str) -> None:
        self.bus = bus
        self.key = key
        self.sent = 0

    def put(self, payload: bytes | bytearray, *, attachment: bytes | None = None) -> None:
        self.bus.put(self.key, bytes(payload), attachment=attachment)
        self.sent += 1

    async def aput(self, payload: bytes | bytearray, *, attachment: bytes | None = None) -> None:
        self.put(payload, attachment=attachment)

    def matching(self) -> bool:
        return any(_matches(s.key, self.key) for s in self.bus._subs)

    def close(self) -> None:
        return None

    def counters(self) -> dict[str, int]:
        return {"sent": self.sent}


class _Subscription:
    def __init__(self, bus: MemoryBus, key: str, maxsize: int) -> None:
        self.bus = bus
        self.key = key
        self._buf: deque[Sample] = deque()
        self._maxsize = maxsize
        self._waiter: asyncio.Future[None] | None = None
        self._closed = False
        self.received = 0
        self.dropped = 0

    def _push(self, sample: Sample) -> None:
        if self._closed:
            return
        self.received += 1
        self._buf.append(sample)
        if len(self._buf) > self._maxsize:
            self._buf.popleft()
            self.dropped += 1
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    async def get(self) -> Sample:
        while not self._buf:
            if self._closed:
                msg = "closed"
                raise BusClosedError(msg)
            self._waiter = asyncio.get_running_loop().create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        return self._buf.popleft()

    def __aiter__(self) -> Self:
        return self

    async def __anext__(self) -> Sample:
        try:
            return await self.get()
        except BusClosedError:
            raise StopAsyncIteration from None

    def close(self) -> None:
        self._closed = True
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)
        with contextlib.suppress(ValueError):
            self.bus._subs.remove(self)

    def counters(self) -> dict[str, int]:
        return {"received": self.received, "dropped": self.dropped}


class _Queryable:
    def __init__(self, key: str, handler: QueryHandler) -> None:
        self.key = key
        self.handler = handler
        self.queries = 0
        self.errors = 0

    def close(self) -> None:
        return None

    def counters(self) -> dict[str, int]:
        return {"queries": self.queries, "errors": self.errors}


class MemoryBus:
    """The orchestrator's view of :class:`service.runtime.bus.Bus`, in one process and one loop.

    All methods must be called from the running loop's thread.
    """

    def __init__(self) -> None:
        self._subs: list[_Subscription] = []
        self._queryables: list[_Queryable] = []
        self._pubs: list[_Publisher] = []
        self._latest: dict[str, Sample] = {}
        self.puts: Counter[str] = Counter()
        """Samples put, by key."""
        self._closed = False
        self._bridges: list[tuple[str, MemoryBus]] = []

    @classmethod
    @contextlib.asynccontextmanager
    async def open(cls) -> AsyncIterator[MemoryBus]:
        bus = cls()
        try:
            yield bus
        finally:
            await bus.aclose()

    @property
    def closed(self) -> bool:
        return self._closed

    async def aclose(self) -> None:
        self._closed = True
        for s in list(self._subs):
            s.close()

    def _check_open(self) -> None:
        if self._closed:
            msg = "the bus is closed"
            raise BusClosedError(msg)

    # -- pub/sub --
    def publisher(self, key: str, *, congestion: str = "drop", express: bool = False) -> _Publisher:
        self._check_open()
        if congestion not in ("block", "drop"):
            msg = f"congestion must be 'block' or 'drop', got {congestion!r}"
            raise ValueError(msg)
        pub = _Publisher(self, key)
        self._pubs.append(pub)
        return pub

    def advanced_publisher(
        self, key: str, *, cache: int = 1, congestion: str = "block", heartbeat_s: float = 0.5
    ) -> _Publisher:
        """A publisher whose last sample a ``subscribe(..., history=N)`` gets at once
        (Zenoh's advanced publisher; here the newest sample of each key is kept anyway)."""
        if cache < 1:
            msg = f"cache must be >= 1, got {cache}"
            raise ValueError(msg)
        return self.publisher(key, congestion=congestion)

    def bridge(self, other: MemoryBus, key_expr: str) -> None:
        """Carry this bus's puts on keys matching ``key_expr`` to ``other`` too, as a
        router carries one robot's fleet reports to another's session (one way;
        bridge both buses for both ways). A carried sample is not carried on again."""
        self._bridges.append((key_expr, other))

    def put(self, key: str, payload: bytes, *, attachment: bytes | None = None) -> None:
        """Deliver to every matching subscription on the next loop iteration."""
        self._deliver(key, payload, attachment)
        for expr, other in self._bridges:
            if _matches(expr, key) and not other.closed:
                other._deliver(key, payload, attachment)

    def _deliver(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        self._check_open()
        sample = Sample(key=key, payload=payload, attachment=attachment, recv_ns=time.time_ns())
        self._latest[key] = sample
        self.puts[key] += 1
        loop = asyncio.get_running_loop()
        for sub in self._subs:
            if _matches(sub.key, key):
                loop.call_soon(sub._push, sample)

    def latest(self, key: str) -> Sample | None:
        """The newest sample put on ``key`` (a concrete key), or None."""
        return self._latest.get(key)

    def subscribe(self, key: str, *, maxsize: int = 4, history: int = 0) -> _Subscription:
        """``history`` > 0: the newest sample of each matching key first, then live ones."""
        self._check_open()
        if maxsize < 1:
            msg = f"maxsize must be >= 1, got {maxsize}"
            raise ValueError(msg)
        sub = _Subscription(self, key, maxsize)
        self._subs.append(sub)
        if history > 0:
            loop = asyncio.get_running_loop()
            for k, sample in self._latest.items():
                if _matches(key, k):
                    loop.call_soon(sub._push, sample)
        return sub

    # -- query/reply --
    def queryable(self, key: str, handler: QueryHandler, *, complete: bool = True) -> _Queryable:
        self._check_open()
        q = _Queryable(key, handler)
        self._queryables.append(q)
        return q

    async def get(
        self,
        key: str,
        payload: bytes | None = None,
        *,
        timeout_s: float = 2.0,
        attachment: bytes | None = None,
    ) -> list[Reply]:
        """Every matching queryable's reply; one that takes longer than ``timeout_s``
        replies ``b"Timeout"`` as an error, as Zenoh's does."""
        self._check_open()
        if not timeout_s > 0:
            msg = f"timeout_s must be > 0, got {timeout_s}"
            raise ValueError(msg)
        path, _, params = key.partition("?")
        replies: list[Reply] = []
        for qable in [q for q in self._queryables if _matches(q.key, path)]:
            qable.queries += 1
            query = Query(key=path, parameters=params, payload=payload, attachment=attachment)
            try:
                async with asyncio.timeout(timeout_s):
                    out = await qable.handler(query)
            except TimeoutError:
                replies.append(Reply(False, None, b"Timeout"))
                continue
            except Exception as exc:
                qable.errors += 1
                replies.append(Reply(False, None, f"{type(exc).__name__}: {exc}".encode()))
                continue
            if out is not None:
                reply_key = path if any(c in qable.key for c in "*$") else qable.key
                replies.append(Reply(True, reply_key, bytes(out)))
        return replies

    # -- bookkeeping --
    def queue_depths(self) -> dict[str, int]:
        """Samples buffered now per subscribed key, as
        :meth:`service.runtime.bus.Bus.queue_depths`."""
        depths: Counter[str] = Counter()
        for sub in self._subs:
            depths[sub.key] += len(sub._buf)
        return dict(depths)

    def stats(self) -> dict[str, int]:
        total: Counter[str] = Counter()
        entities: list[_Publisher | _Subscription | _Queryable] = [
            *self._pubs,
            *self._subs,
            *self._queryables,
        ]
        for entity in entities:
            for name, value in entity.counters().items():
                total[f"{entity.key}:{name}"] += value
        return dict(total)
