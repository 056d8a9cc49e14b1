"""The asyncio <-> Zenoh bridge: publishers, bounded subscriptions, queryables, liveliness.

Zenoh (eclipse-zenoh 1.x) has no asyncio API: it calls Python callbacks on
its own threads. The rule here is that a callback only copies what it needs
out of the Zenoh object and hands it to the event loop; all work, and every
further Zenoh call, happens on the loop. Concretely:

* subscriptions buffer samples in a bounded, lock-guarded deque that drops
  the *oldest* sample when full (sensor streams want the newest frame) and
  wake the loop with ``loop.call_soon_threadsafe`` only when it has to. The
  buffer sits on the Zenoh side of the hand-off so memory stays bounded even
  while the loop is busy (a queue filled through ``call_soon_threadsafe``
  would grow in the loop's ready queue instead). Drops are counted.
* queryable handlers are coroutines run on the loop; the reply and the
  finalisation (``query.drop()``) are made from the loop.
* ``get`` resolves an asyncio future in Zenoh's "drop" callback, which Zenoh
  calls once every reply is in or the timeout has passed.
* during shutdown ``call_soon_threadsafe`` may raise ``RuntimeError`` (loop
  closed): callbacks then drop the data silently.

A session that is never closed keeps the interpreter alive (Zenoh's callback
threads are not daemons), so :meth:`Bus.open` is an async context manager
that undeclares everything in reverse order and closes the session on exit.

Usage::

    async with Bus.open(BusConfig.loopback(7447)) as bus:
        pub = bus.publisher(keys.map_traversability, congestion="block")
        pub.put(encode(grid))
        async for sample in bus.subscribe(keys.lidar, maxsize=2):
            cloud = decode(sample.payload, PointCloud)
"""

from __future__ import annotations

import abc
import argparse
import asyncio
import contextlib
import functools
import json
import logging
import re
import threading
import time
from collections import Counter, deque
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Generic, Literal, Self, TypeVar

import zenoh
import zenoh.ext

__all__ = [
    "Bus",
    "BusClosedError",
    "BusConfig",
    "BusError",
    "LivelinessToken",
    "LivelinessWatch",
    "Publisher",
    "Query",
    "QueryHandler",
    "Queryable",
    "Reply",
    "Sample",
    "Subscription",
    "add_bus_arguments",
]

log = logging.getLogger(__name__)

Mode = Literal["peer", "client", "router"]
Congestion = Literal["block", "drop"]
_MODES: Final[tuple[Mode, ...]] = ("peer", "client", "router")
# <protocol>/<address>[#<config>]: tcp/127.0.0.1:7447, udp/[::1]:7447, tls/host:7447, quic/...
_ENDPOINT: Final = re.compile(r"^[a-z][a-z0-9-]*/\S+$")
_POLL_S: Final = 0.01
_T = TypeVar("_T")
_E = TypeVar("_E", bound="_Entity")


class BusError(Exception):
    """Base of the errors raised by the bus (a Zenoh error, translated)."""


class BusClosedError(BusError):
    """The bus, or this subscription, was closed."""


# --- configuration ----------------------------------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True)
class BusConfig:
    """How this process joins the Zenoh network.

    mode: ``peer`` (default), ``client`` (talks only through a router) or
    ``router`` (relays pub/sub, queries and liveliness for clients).
    listen / connect: Zenoh endpoints such as ``tcp/127.0.0.1:7447``. With no
    listen endpoint this session only dials out.
    multicast_scouting / gossip_scouting: off by default, so nothing is found
    that was not named; turn on to discover peers on the LAN.
    shared_memory: Zenoh's SHM transport for large payloads between processes
    on one host (payloads >= 3 KiB; ~4x the throughput of TCP for 2 MiB).
    tls_root_ca: PEM file of the CA that signed the router's certificate; needed
    for ``tls/`` endpoints. tls_cert / tls_key: this process's certificate and
    private key (PEM), for a router with mutual TLS (``enable_mtls``), whose
    access-control policy knows this process by the certificate's common name.
    """

    mode: Mode = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = False
    shared_memory: bool = True
    tls_root_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None

    def __post_init__(self) -> None:
        if self.mode not in _MODES:
            msg = f"BusConfig.mode must be one of {list(_MODES)}, got {self.mode!r}"
            raise ValueError(msg)
        for name in ("listen", "connect"):
            value = getattr(self, name)
            if isinstance(value, str) or not isinstance(value, tuple | list):
                msg = f"BusConfig.{name} must be a tuple of endpoints, got {value!r}"
                raise TypeError(msg)
            for ep in value:
                if not isinstance(ep, str) or not _ENDPOINT.match(ep):
                    msg = (
                        f"BusConfig.{name}: {ep!r} is not a Zenoh endpoint "
                        "(<protocol>/<address>, e.g. tcp/127.0.0.1:7447)"
                    )
                    raise ValueError(msg)
            object.__setattr__(self, name, tuple(value))
        if self.mode == "router" and not self.listen:
            msg = "BusConfig: a router needs at least one listen endpoint (--zenoh-listen)"
            raise ValueError(msg)
        if self.mode == "client" and not self.connect and not self.multicast_scouting:
            msg = "BusConfig: a client needs a router to connect to (--zenoh-connect)"
            raise ValueError(msg)
        if (self.tls_cert is None) != (self.tls_key is None):
            msg = "BusConfig: tls_cert and tls_key go together (--zenoh-tls-cert, --zenoh-tls-key)"
            raise ValueError(msg)
        if self.tls_cert is not None and self.tls_root_ca is None:
            msg = "BusConfig: a TLS certificate needs the CA that verifies peers (--zenoh-tls-ca)"
            raise ValueError(msg)

    @classmethod
    def loopback(cls, port: int, *, listen: bool = True) -> BusConfig:
        """A peer on ``tcp/127.0.0.1:<port>``: listening there, or (``listen=False``) dialing it."""
        if not 0 < port < 65536:
            msg = f"port must be in 1..65535, got {port}"
            raise ValueError(msg)
        ep = (f"tcp/127.0.0.1:{port}",)
        return cls(listen=ep) if listen else cls(connect=ep)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> BusConfig:
        """Build from the options of :func:`add_bus_arguments`."""
        return cls(
            mode=args.zenoh_mode or "peer",
            listen=tuple(args.zenoh_listen or ()),
            connect=tuple(args.zenoh_connect or ()),
            multicast_scouting=args.zenoh_scouting,
            gossip_scouting=args.zenoh_scouting,
            tls_root_ca=getattr(args, "zenoh_tls_ca", None),
            tls_cert=getattr(args, "zenoh_tls_cert", None),
            tls_key=getattr(args, "zenoh_tls_key", None),
        )

    def to_zenoh(self) -> zenoh.Config:
        """The equivalent ``zenoh.Config`` (every setting written explicitly)."""
        cfg = zenoh.Config()
        settings: dict[str, object] = {
            "mode": self.mode,
            "listen/endpoints": list(self.listen),
            "connect/endpoints": list(self.connect),
            "scouting/multicast/enabled": self.multicast_scouting,
            "scouting/gossip/enabled": self.gossip_scouting,
            "transport/shared_memory/enabled": self.shared_memory,
        }
        if self.tls_root_ca is not None:
            settings["transport/link/tls"] = self._tls()
        for key, value in settings.items():
            try:
                cfg.insert_json5(key, json.dumps(value))
            except zenoh.ZError as exc:
                msg = f"Zenoh rejected {key}={value!r}: {exc}"
                raise ValueError(msg) from None
        return cfg

    def _tls(self) -> dict[str, object]:
        """Zenoh's ``transport/link/tls`` section; every file must exist (named if not)."""
        files = (
            ("tls_root_ca", self.tls_root_ca),
            ("tls_cert", self.tls_cert),
            ("tls_key", self.tls_key),
        )
        for name, path in files:
            if path is not None and not Path(path).is_file():
                msg = f"BusConfig.{name}: no such file {path!r}"
                raise ValueError(msg)
        tls: dict[str, object] = {
            "root_ca_certificate": self.tls_root_ca,
            "verify_name_on_connect": True,
        }
        if self.tls_cert is not None:
            # The same identity whether this session dials or listens.
            tls.update(
                enable_mtls=True,
                connect_certificate=self.tls_cert,
                connect_private_key=self.tls_key,
                listen_certificate=self.tls_cert,
                listen_private_key=self.tls_key,
            )
        return tls

    def describe(self) -> str:
        parts: list[str] = [self.mode]
        parts += [f"listen {ep}" for ep in self.listen]
        parts += [f"connect {ep}" for ep in self.connect]
        return ", ".join(parts)


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--zenoh-mode``, ``--zenoh-listen``, ``--zenoh-connect``, ``--zenoh-scouting``.

    Unset options stay None, so a config file's values are not overridden.
    """
    group = parser.add_argument_group("zenoh")
    group.add_argument("--zenoh-mode", choices=_MODES, help="session mode (default peer)")
    group.add_argument(
        "--zenoh-listen",
        action="append",
        metavar="ENDPOINT",
        help="listen on ENDPOINT, e.g. tcp/0.0.0.0:7447 (repeatable)",
    )
    group.add_argument(
        "--zenoh-connect",
        action="append",
        metavar="ENDPOINT",
        help="connect to ENDPOINT, e.g. tcp/192.168.1.10:7447 (repeatable)",
    )
    group.add_argument(
        "--zenoh-scouting",
        action="store_true",
        help="discover peers by multicast and gossip scouting (off: only named endpoints)",
    )
    group.add_argument(
        "--zenoh-tls-ca",
        metavar="PEM",
        help="CA certificate that verifies the router, for tls/ endpoints",
    )
    group.add_argument(
        "--zenoh-tls-cert",
        metavar="PEM",
        help="this process's certificate, for a router with mutual TLS and access control",
    )
    group.add_argument("--zenoh-tls-key", metavar="PEM", help="the private key of --zenoh-tls-cert")


# --- values handed to the loop ----------------------------------------------------


@dataclass(frozen=True, slots=True)
class Sample:
    """One received publication. recv_ns: wall clock (``time.time_ns()``) at reception."""

    key: str
    payload: bytes
    attachment: bytes | None
    recv_ns: int


@dataclass(frozen=True, slots=True)
class Query:
    """A query as the handler sees it: ``key`` may be a key expression (``a/*``)."""

    key: str
    parameters: str
    payload: bytes | None
    attachment: bytes | None


@dataclass(frozen=True, slots=True)
class Reply:
    """One reply to :meth:`Bus.get`: a sample (``ok``) or an error (``payload`` says why).

    Zenoh reports a query that timed out as an error reply with payload ``b"Timeout"``.
    """

    ok: bool
    key: str | None
    payload: bytes
    attachment: bytes | None = None

    @property
    def error(self) -> str | None:
        """The error text of an error reply (None for a sample)."""
        return None if self.ok else self.payload.decode("utf-8", errors="replace")


QueryHandler = Callable[[Query], Awaitable[bytes | None]]


def _bytes_or_none(z: zenoh.ZBytes | None) -> bytes | None:
    return None if z is None else z.to_bytes()


def _to_loop(loop: asyncio.AbstractEventLoop, fn: Callable[..., object], *args: object) -> bool:
    """Schedule ``fn(*args)`` on ``loop`` from a Zenoh thread; False if the loop is gone."""
    try:
        loop.call_soon_threadsafe(fn, *args)
    except RuntimeError:  # loop closed during shutdown: nobody is listening any more
        return False
    return True


# --- the thread -> loop hand-off --------------------------------------------------


class _Inbox(abc.ABC, Generic[_T]):
    """Items pushed from Zenoh threads, awaited by one asyncio loop; bounded by subclasses."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._lock = threading.Lock()
        self._wake_pending = False
        self._waiters: list[asyncio.Future[None]] = []
        self._closed = False
        self.received = 0
        self.dropped = 0

    # subclasses: the buffer, called with the lock held
    @abc.abstractmethod
    def _add(self, item: _T) -> None: ...

    @abc.abstractmethod
    def _pop(self) -> _T | None: ...

    def push(self, item: _T) -> None:
        """Any thread: buffer ``item`` and wake the loop if no wake-up is pending."""
        with self._lock:
            if self._closed:
                return
            self.received += 1
            self._add(item)
            schedule = not self._wake_pending
            self._wake_pending = True
        if schedule:
            _to_loop(self._loop, self._wake)

    def _wake(self) -> None:
        with self._lock:
            self._wake_pending = False
        waiters, self._waiters = self._waiters, []
        for w in waiters:
            if not w.done():
                w.set_result(None)

    async def get(self) -> _T:
        """The oldest buffered item; once closed and drained, raise BusClosedError."""
        while True:
            with self._lock:
                item = self._pop()
                closed = self._closed
            if item is not None:
                return item
            if closed:
                msg = "closed"
                raise BusClosedError(msg)
            waiter = self._loop.create_future()
            self._waiters.append(waiter)
            try:
                await waiter
            finally:
                if waiter in self._waiters:
                    self._waiters.remove(waiter)

    def close(self) -> None:
        """Loop thread: refuse further items; waiting consumers drain what is left, then stop."""
        with self._lock:
            self._closed = True
        self._wake()


class _RingInbox(_Inbox[_T]):
    """Keeps the newest ``maxsize`` items; pushing into a full inbox drops the oldest."""

    def __init__(self, loop: asyncio.AbstractEventLoop, maxsize: int) -> None:
        super().__init__(loop)
        self._items: deque[_T] = deque()
        self._maxsize = maxsize

    def _add(self, item: _T) -> None:
        if len(self._items) >= self._maxsize:
            self._items.popleft()
            self.dropped += 1
        self._items.append(item)

    def _pop(self) -> _T | None:
        return self._items.popleft() if self._items else None

    @property
    def depth(self) -> int:
        """Items buffered now, not yet read (0 .. maxsize)."""
        with self._lock:
            return len(self._items)


class _StateInbox(_Inbox[tuple[str, bool]]):
    """Latest state per key, in order of change: bounded by the number of keys, and the
    last state of a key is never lost (a dropped "gone" would leave a dead worker alive).
    A state overwritten before it was read counts as dropped."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        super().__init__(loop)
        self._states: dict[str, bool] = {}

    def _add(self, item: tuple[str, bool]) -> None:
        key, alive = item
        if self._states.pop(key, None) is not None:
            self.dropped += 1
        self._states[key] = alive

    def _pop(self) -> tuple[str, bool] | None:
        if not self._states:
            return None
        key = next(iter(self._states))
        return key, self._states.pop(key)


# --- declared entities ------------------------------------------------------------


class _Entity:
    """Something declared on the session; closed once, by its owner or by the bus."""

    kind: str = "entity"

    def __init__(self, bus: Bus, key: str, undeclare: Callable[[], object]) -> None:
        self._bus = bus
        self.key = key
        self._undeclare = undeclare
        self.closed = False

    def close(self) -> None:
        """Undeclare it (idempotent). The bus does this for whatever is left at exit."""
        if self.closed:
            return
        self.closed = True
        try:
            self._undeclare()
        except zenoh.ZError as exc:
            log.warning("undeclaring %s %s failed: %s", self.kind, self.key, exc)
        self._bus._retire(self)

    def counters(self) -> dict[str, int]:
        return {}


class Publisher(_Entity):
    """Puts payloads on one key. Counts ``sent``.

    ``put`` with ``congestion="drop"`` never blocks (Zenoh drops the message
    when the transmission queue is full). With ``"block"`` it waits for room in
    the queue, which on a healthy link is short (measured on loopback, two
    sessions, SHM on: p50 0.02 ms for 64 B, 0.4 ms for 2 MiB) but can stall on
    a congested one. :meth:`aput` runs the put in a worker thread instead, for
    ~0.15 ms of thread hand-off (p50 0.16 ms for 64 B, 0.64 ms for 2 MiB).

    Closing waits for a put in flight in a worker thread, and a put that
    starts after it raises :class:`BusClosedError`: zenoh's publisher may not
    be undeclared while a put holds it (it raises "Already borrowed", and a
    put after the undeclare fails).
    """

    kind = "publisher"

    def __init__(
        self,
        bus: Bus,
        key: str,
        pub: zenoh.Publisher | zenoh.ext.AdvancedPublisher,
        congestion: Congestion,
    ) -> None:
        super().__init__(bus, key, self._undeclare_when_idle)
        self._pub = pub
        self._lock = threading.Lock()  # one put or the undeclare at a time
        self.congestion: Congestion = congestion
        self.sent = 0

    def put(self, payload: bytes | bytearray, *, attachment: bytes | None = None) -> None:
        """Publish ``payload`` (and an optional ``attachment``, e.g. rmw_zenoh's 33 bytes)."""
        self._put(payload, attachment)
        self.sent += 1

    async def aput(self, payload: bytes | bytearray, *, attachment: bytes | None = None) -> None:
        """:meth:`put` in a worker thread, so a blocking put does not stall the loop."""
        self._check_open()  # before the thread hand-off; _put checks again under the lock
        put = functools.partial(self._put, payload, attachment)
        await asyncio.get_running_loop().run_in_executor(None, put)
        self.sent += 1

    def _put(self, payload: bytes | bytearray, attachment: bytes | None) -> None:
        with self._lock:
            self._check_open()  # closed while this put waited for its thread
            try:
                self._pub.put(payload, attachment=attachment)
            except zenoh.ZError as exc:
                msg = f"put on {self.key} failed: {exc}"
                raise BusError(msg) from None

    def _undeclare_when_idle(self) -> None:
        with self._lock:
            self._pub.undeclare()  # type: ignore[no-untyped-call]

    @property
    def matching(self) -> bool:
        """Whether any subscriber matches this key right now."""
        # zenoh 1.x returns a MatchingStatus object here (its stub says bool).
        # An advanced publisher does not report matching: say yes, do not block.
        status: Any = getattr(self._pub, "matching_status", True)
        return bool(getattr(status, "matching", status))

    async def wait_matching(self, timeout_s: float = 2.0) -> bool:
        """Poll until a subscriber matches (declarations take ~0.02-0.3 s); False on timeout."""
        deadline = time.monotonic() + timeout_s
        while not self.matching:
            if time.monotonic() >= deadline:
                return False
            await asyncio.sleep(_POLL_S)
        return True

    def counters(self) -> dict[str, int]:
        return {"sent": self.sent}

    def _check_open(self) -> None:
        if self.closed:
            msg = f"publisher on {self.key} is closed"
            raise BusClosedError(msg)


class Subscription(_Entity):
    """Samples on one key expression, newest ``maxsize`` kept (older ones are dropped).

    ``async for sample in sub`` ends when the subscription or the bus closes
    (after the buffered samples are read); ``await sub.get()`` raises
    :class:`BusClosedError` then.
    """

    kind = "subscription"

    def __init__(
        self, bus: Bus, key: str, inbox: _RingInbox[Sample], undeclare: Callable[[], object]
    ) -> None:
        super().__init__(bus, key, undeclare)
        self._inbox = inbox

    @property
    def received(self) -> int:
        return self._inbox.received

    @property
    def dropped(self) -> int:
        """Samples discarded because the consumer was behind (oldest first)."""
        return self._inbox.dropped

    @property
    def depth(self) -> int:
        """Samples buffered now, not yet read: how far the consumer is behind."""
        return self._inbox.depth

    async def get(self) -> Sample:
        return await self._inbox.get()

    def __aiter__(self) -> Self:
        return self

    async def __anext__(self) -> Sample:
        try:
            return await self._inbox.get()
        except BusClosedError:
            raise StopAsyncIteration from None

    def close(self) -> None:
        super().close()
        self._inbox.close()

    def counters(self) -> dict[str, int]:
        return {"received": self.received, "dropped": self.dropped}


class Queryable(_Entity):
    """Serves queries on one key with an async handler. Counts ``queries`` and ``errors``."""

    kind = "queryable"

    def __init__(self, bus: Bus, key: str, handler: QueryHandler) -> None:
        super().__init__(bus, key, lambda: None)
        self.handler = handler
        self.queries = 0
        self.errors = 0
        # A reply must carry a concrete key: ours, unless we serve a wildcard.
        self.reply_key: str | None = None if any(c in key for c in "*$") else key

    def _attach(self, zq: zenoh.Queryable[None]) -> None:
        self._undeclare = zq.undeclare

    def counters(self) -> dict[str, int]:
        return {"queries": self.queries, "errors": self.errors}


class LivelinessToken(_Entity):
    """Announces that this process is alive on ``key`` until closed (or the process dies)."""

    kind = "liveliness token"


class LivelinessWatch(_Entity):
    """``(key, alive)`` changes of liveliness tokens matching a key expression.

    With ``history=True`` tokens already alive are reported first. Consecutive
    changes of one key that the consumer has not read yet are merged into the
    latest (counted in ``dropped``); the latest state is never lost.
    """

    kind = "liveliness watch"

    def __init__(
        self, bus: Bus, key: str, inbox: _StateInbox, undeclare: Callable[[], object]
    ) -> None:
        super().__init__(bus, key, undeclare)
        self._inbox = inbox

    @property
    def received(self) -> int:
        return self._inbox.received

    @property
    def dropped(self) -> int:
        return self._inbox.dropped

    async def get(self) -> tuple[str, bool]:
        return await self._inbox.get()

    def __aiter__(self) -> Self:
        return self

    async def __anext__(self) -> tuple[str, bool]:
        try:
            return await self._inbox.get()
        except BusClosedError:
            raise StopAsyncIteration from None

    def close(self) -> None:
        super().close()
        self._inbox.close()

    def counters(self) -> dict[str, int]:
        return {"received": self.received, "dropped": self.dropped}


# --- the bus ----------------------------------------------------------------------


def _reply_err(zq: zenoh.Query, text: str) -> None:
    try:
        zq.reply_err(text.encode())
    except zenoh.ZError as exc:
        log.warning("could not send error reply %r: %s", text, exc)


def _key_expr(key: str) -> zenoh.KeyExpr:
    try:
        return zenoh.KeyExpr(key)
    except zenoh.ZError as exc:
        msg = f"invalid Zenoh key expression {key!r}: {exc}"
        raise ValueError(msg) from None


class Bus:
    """One Zenoh session bridged to the running asyncio loop. Create with :meth:`open`.

    All methods must be called from the loop's thread.
    """

    def __init__(
        self, session: zenoh.Session, config: BusConfig, loop: asyncio.AbstractEventLoop
    ) -> None:
        self._session = session
        self.config = config
        self._loop = loop
        self._entities: list[_Entity] = []
        self._retired: Counter[str] = Counter()
        self._tasks: set[asyncio.Task[None]] = set()
        self._gets: set[asyncio.Future[list[Reply]]] = set()
        self._closed = False

    @classmethod
    @contextlib.asynccontextmanager
    async def open(cls, config: BusConfig) -> AsyncIterator[Bus]:
        """Open a session (in a worker thread: a client may wait for its router), close on exit."""
        loop = asyncio.get_running_loop()
        zconfig = config.to_zenoh()
        opening = loop.run_in_executor(None, zenoh.open, zconfig)
        try:
            session = await asyncio.shield(opening)
        except asyncio.CancelledError:
            # The thread will still open it; close it then, or it keeps the process alive.
            opening.add_done_callback(_close_opened)
            raise
        except zenoh.ZError as exc:
            msg = f"cannot open a Zenoh session ({config.describe()}): {exc}"
            raise BusError(msg) from None
        bus = cls(session, config, loop)
        log.debug("zenoh session %s open (%s)", session.zid(), config.describe())
        try:
            yield bus
        finally:
            await bus.aclose()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def zid(self) -> str:
        """This session's Zenoh id (hex)."""
        return str(self._session.zid())

    async def aclose(self) -> None:
        """Tear down in reverse: running query handlers, pending gets, entities, session."""
        if self._closed:
            return
        self._closed = True
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()  # each replies "closing" and finalises its query
        await asyncio.gather(*tasks, return_exceptions=True)
        for fut in list(self._gets):
            if not fut.done():
                fut.set_exception(BusClosedError("bus closed while waiting for replies"))
        for entity in reversed(list(self._entities)):
            entity.close()
        # Closing takes ~1 ms: our callbacks never block, so there is nothing to wait for.
        try:
            self._session.close()  # type: ignore[no-untyped-call]
        except zenoh.ZError as exc:
            log.warning("closing the zenoh session failed: %s", exc)

    # -- pub/sub --

    def publisher(
        self, key: str, *, congestion: Congestion = "drop", express: bool = False
    ) -> Publisher:
        """A publisher on the concrete ``key``.

        congestion: ``"drop"`` (Zenoh's default; fine for camera frames) or
        ``"block"`` (for what must not be lost: grids, requests).
        express: send at once instead of batching (lower latency, more packets).
        """
        self._check_open()
        if congestion not in ("block", "drop"):
            msg = f"congestion must be 'block' or 'drop', got {congestion!r}"
            raise ValueError(msg)
        cc = (
            zenoh.CongestionControl.BLOCK if congestion == "block" else zenoh.CongestionControl.DROP
        )
        pub = self._session.declare_publisher(
            _key_expr(key), congestion_control=cc, express=express
        )
        return self._register(Publisher(self, key, pub, congestion))

    def advanced_publisher(
        self,
        key: str,
        *,
        cache: int = 1,
        congestion: Congestion = "block",
        heartbeat_s: float = 0.5,
    ) -> Publisher:
        """A publisher that keeps its last ``cache`` samples for late joiners.

        zenoh-ext's advanced publisher: a subscriber declared later with
        ``subscribe(..., history=N)`` receives the cached samples at once, the
        way a ROS 2 TRANSIENT_LOCAL subscriber gets the last map (rmw_zenoh
        uses the same mechanism). Publisher detection is on, so subscribers
        that started first also query the cache when this publisher appears;
        sporadic heartbeats every ``heartbeat_s`` let them recover a lost last
        sample. Plain subscribers receive the live samples as usual.
        """
        self._check_open()
        if cache < 1:
            msg = f"cache must be >= 1 sample, got {cache}"
            raise ValueError(msg)
        cc = (
            zenoh.CongestionControl.BLOCK if congestion == "block" else zenoh.CongestionControl.DROP
        )
        pub = zenoh.ext.declare_advanced_publisher(
            self._session,
            _key_expr(key),
            congestion_control=cc,
            cache=zenoh.ext.CacheConfig(cache),
            sample_miss_detection=zenoh.ext.MissDetectionConfig(
                heartbeat=None, sporadic_heartbeat=heartbeat_s
            ),
            publisher_detection=True,
        )
        return self._register(Publisher(self, key, pub, congestion))

    def subscribe(self, key: str, *, maxsize: int = 4, history: int = 0) -> Subscription:
        """Samples on ``key`` (a key expression), the newest ``maxsize`` buffered.

        history: with N > 0, an advanced subscriber that first receives up to
        N cached samples per key from :meth:`advanced_publisher` publishers
        (also from publishers that appear later), then the live ones.
        """
        self._check_open()
        if maxsize < 1:
            msg = f"maxsize must be >= 1, got {maxsize}"
            raise ValueError(msg)
        inbox: _RingInbox[Sample] = _RingInbox(self._loop, maxsize)

        def on_sample(s: zenoh.Sample) -> None:  # Zenoh thread: copy out, hand over
            att = s.attachment
            inbox.push(
                Sample(
                    key=str(s.key_expr),
                    payload=s.payload.to_bytes(),
                    attachment=None if att is None else att.to_bytes(),
                    recv_ns=time.time_ns(),
                )
            )

        if history > 0:
            asub = zenoh.ext.declare_advanced_subscriber(
                self._session,
                _key_expr(key),
                on_sample,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=history),
                recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
                subscriber_detection=True,
            )
            return self._register(Subscription(self, key, inbox, asub.undeclare))
        zsub = self._session.declare_subscriber(_key_expr(key), on_sample)
        return self._register(Subscription(self, key, inbox, zsub.undeclare))

    # -- query/reply --

    def queryable(self, key: str, handler: QueryHandler, *, complete: bool = True) -> Queryable:
        """Serve queries on ``key`` with ``handler`` (a coroutine on the loop).

        The handler returns the reply payload, or None for no reply. If it
        raises, the querier gets an error reply naming the exception and
        ``errors`` counts it; the bus carries on.
        complete: this queryable answers for the whole of ``key``.
        """
        self._check_open()
        qable = Queryable(self, key, handler)
        loop = self._loop

        def on_query(zq: zenoh.Query) -> None:  # Zenoh thread
            q = Query(
                key=str(zq.key_expr),
                parameters=str(zq.parameters),
                payload=_bytes_or_none(zq.payload),
                attachment=_bytes_or_none(zq.attachment),
            )
            if not _to_loop(loop, self._start_query, qable, zq, q):
                # No loop to answer from: finalise now so the querier is not left waiting.
                zq.drop()  # type: ignore[no-untyped-call]

        zq = self._session.declare_queryable(_key_expr(key), on_query, complete=complete)
        qable._attach(zq)
        return self._register(qable)

    def _start_query(self, qable: Queryable, zq: zenoh.Query, q: Query) -> None:
        if self._closed or qable.closed:
            _reply_err(zq, "travmap: queryable closing")
            zq.drop()  # type: ignore[no-untyped-call]
            return
        task = self._loop.create_task(self._serve(qable, zq, q), name=f"query {qable.key}")
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _serve(self, qable: Queryable, zq: zenoh.Query, q: Query) -> None:
        qable.queries += 1
        try:
            try:
                payload = await qable.handler(q)
                if payload is not None and not isinstance(payload, bytes | bytearray):
                    msg = f"handler returned {type(payload).__name__}, not bytes"
                    raise TypeError(msg)  # reported like any handler error
            except asyncio.CancelledError:
                _reply_err(zq, "travmap: queryable closing")
                raise
            except Exception as exc:  # a broken handler must answer, not take the bus down
                qable.errors += 1
                if isinstance(exc, ValueError | LookupError):
                    # The handler's way to say "bad request": one line, no traceback.
                    log.warning("query on %s refused: %s", q.key, exc)
                else:
                    log.exception("query handler for %s failed on %s", qable.key, q.key)
                _reply_err(zq, f"{type(exc).__name__}: {exc}")
                return
            if payload is not None:
                try:
                    zq.reply(qable.reply_key or q.key, payload)
                except zenoh.ZError as exc:
                    qable.errors += 1
                    log.warning("reply on %s failed: %s", qable.key, exc)
        finally:
            # Finalise: the querier's "all replies are in" waits for it.
            zq.drop()  # type: ignore[no-untyped-call]

    async def get(
        self,
        key: str,
        payload: bytes | None = None,
        *,
        timeout_s: float = 2.0,
        attachment: bytes | None = None,
    ) -> list[Reply]:
        """Query ``key`` (a selector) and return every reply once all are in.

        Waits at most ``timeout_s``: queryables that have not answered by then
        produce an error reply (payload ``b"Timeout"``). No matching queryable
        gives an empty list.
        """
        self._check_open()
        if not timeout_s > 0:
            msg = f"timeout_s must be > 0, got {timeout_s}"
            raise ValueError(msg)
        loop = self._loop
        fut: asyncio.Future[list[Reply]] = loop.create_future()
        replies: list[Reply] = []

        def on_reply(r: zenoh.Reply) -> None:  # Zenoh thread
            ok = r.ok
            if ok is not None:
                replies.append(
                    Reply(
                        True, str(ok.key_expr), ok.payload.to_bytes(), _bytes_or_none(ok.attachment)
                    )
                )
            elif (err := r.err) is not None:
                replies.append(Reply(False, None, err.payload.to_bytes()))

        def on_done() -> None:  # Zenoh thread: every reply is in
            _to_loop(loop, _resolve, fut, replies)

        self._gets.add(fut)
        try:
            self._session.get(
                key,
                zenoh.handlers.Callback(on_reply, on_done),
                payload=payload,
                attachment=attachment,
                timeout=timeout_s,
            )
            # Zenoh ends the query itself at timeout_s; the margin only guards against a lost
            # completion callback.
            async with asyncio.timeout(timeout_s + 1.0):
                return await fut
        except zenoh.ZError as exc:
            msg = f"get on {key} failed: {exc}"
            raise BusError(msg) from None
        finally:
            self._gets.discard(fut)

    # -- liveliness --

    def liveliness_token(self, key: str) -> LivelinessToken:
        """Declare a liveliness token on the concrete ``key`` (e.g. ``Keys.worker(name)``)."""
        self._check_open()
        token = self._session.liveliness().declare_token(_key_expr(key))
        return self._register(LivelinessToken(self, key, token.undeclare))

    def watch_liveliness(self, key_expr: str, *, history: bool = True) -> LivelinessWatch:
        """``(key, alive)`` for tokens matching ``key_expr`` as they appear and disappear."""
        self._check_open()
        inbox = _StateInbox(self._loop)

        def on_change(s: zenoh.Sample) -> None:  # Zenoh thread
            inbox.push((str(s.key_expr), s.kind == zenoh.SampleKind.PUT))

        zsub = self._session.liveliness().declare_subscriber(
            _key_expr(key_expr), on_change, history=history
        )
        return self._register(LivelinessWatch(self, key_expr, inbox, zsub.undeclare))

    # -- bookkeeping --

    def stats(self) -> dict[str, int]:
        """Counters by ``"<key>:<counter>"``: received/dropped (subscriptions, watches),
        sent (publishers), queries/errors (queryables); closed entities included."""
        total: Counter[str] = Counter(self._retired)
        for entity in self._entities:
            for name, value in entity.counters().items():
                total[f"{entity.key}:{name}"] += value
        return dict(total)

    def queue_depths(self) -> dict[str, int]:
        """Samples buffered now per subscribed key (open subscriptions; summed per key)."""
        depths: Counter[str] = Counter()
        for entity in self._entities:
            if isinstance(entity, Subscription):
                depths[entity.key] += entity.depth
        return dict(depths)

    def _register(self, entity: _E) -> _E:
        self._entities.append(entity)
        return entity

    def _retire(self, entity: _Entity) -> None:
        # Keep a closed entity's counts in stats() without keeping the entity.
        if entity in self._entities:
            self._entities.remove(entity)
            for name, value in entity.counters().items():
                self._retired[f"{entity.key}:{name}"] += value

    def _check_open(self) -> None:
        if self._closed:
            msg = "the bus is closed"
            raise BusClosedError(msg)


def _resolve(fut: asyncio.Future[list[Reply]], replies: list[Reply]) -> None:
    if not fut.done():
        fut.set_result(list(replies))


def _close_opened(opening: asyncio.Future[zenoh.Session]) -> None:
    if not opening.cancelled() and opening.exception() is None:
        opening.result().close()  # type: ignore[no-untyped-call]
