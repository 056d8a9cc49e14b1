"""Mutual TLS and access control: ``deploy/zenoh/router-secure.json5`` on loopback.

The router is the real command (``travmap router --config``) running the
deploy file itself, with only its certificate paths pointed at throwaway
certificates made here (``tls_certs.py``); one router serves the whole
module. Clients are real Zenoh sessions built by :class:`service.runtime.bus.BusConfig`
with the ``--zenoh-tls-*`` options, and, for the end-to-end checks, the real
commands: ``travmap serve`` (robot), ``travmap worker segment`` (worker
gpu0), ``travmap replay`` (robot) and ``travmap monitor --once`` (monitor).
Checked, as the file's header promises, each allowance and each denial:

* no certificate, or one from another CA: no connection;
* only the robot's identity writes sensor frames; a monitor's are dropped;
* a monitor reads the map but cannot write it, nor plant a cached grid;
* a monitor (or the robot, e.g. a recorder) that joins after the map stopped
  changing gets the cached grid: the AdvancedPublisher's ``@adv`` keys pass
  (``**`` never matches them); a worker gets nothing of the map;
* perception queries reach worker <name> only, not a monitor or another
  worker posing as it;
* only worker <name> declares a worker token, and only its own: a monitor's
  phantom worker never reaches the service's pool;
* worker <name> publishes only ``health/<name>`` and ``perception/load/<name>``;
* fleet robot <robot> (CN ``travmap-robot-<robot>``) puts only on its own
  ``travmap/fleet/evidence/<robot>``: robot carter1's report on carter2's key
  reaches neither the fleet node nor carter2, and the real ``travmap fleet``
  stores carter1's own report and never the forgery.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh
import zenoh.ext
from conftest import eventually, free_tcp_port

from schemas.codec import decode
from schemas.messages import GridMap, Health
from service.fleet.link import FleetLink
from service.fleet.table import FleetTable
from service.friction_cache import FrictionCache
from service.runtime.bus import Bus, BusConfig
from service.runtime.keys import Keys
from workers.perception.protocols import MaterialAnswer, MaterialGuess
from workers.traction import Evidence, TractionParams

pytest.importorskip("cryptography", reason="the cryptography package makes the test certificates")
from tls_certs import Identity, make_ca, make_identity

# One xdist worker runs the whole module: its module fixtures (PKI, router, sessions)
# are built once, not once per worker that gets one of its tests.
pytestmark = pytest.mark.xdist_group("test_security")

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy" / "zenoh" / "router-secure.json5"
KEYS = Keys(robot="r1")  # the session-level checks
ROBOT = KEYS.root
DEPLOYED = Keys(robot="r2")  # the real commands, apart from the checks' forgeries
ROLES = (
    "travmap-robot",
    "travmap-monitor",
    "travmap-worker-gpu0",
    "travmap-worker-gpu1",
    "travmap-worker",  # a worker certificate with no name: in no policy
    "travmap-robot-carter1",  # fleet robots: each writes only its own evidence
    "travmap-robot-carter2",
    "travmap-fleet",  # travmap fleet: keeps the table
)


@dataclass
class Pki:
    ca: Path
    rogue_ca: Path
    ids: dict[str, Identity] = field(default_factory=dict)


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    d = tmp_path_factory.mktemp("pki")
    ca = make_ca(d)
    rogue = make_ca(d, "rogue CA")
    p = Pki(ca=ca.pem, rogue_ca=rogue.pem)
    for role in ("router", *ROLES):
        p.ids[role] = make_identity(ca, d, role)
    # A certificate with the robot's name from a CA the router does not trust.
    (d / "rogue").mkdir()
    p.ids["rogue-robot"] = make_identity(rogue, d / "rogue", "travmap-robot")
    return p


@pytest.fixture(scope="module")
def router(pki: Pki, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """``travmap router`` on the deploy file; yields the endpoint clients dial."""
    text = DEPLOY.read_text()
    r = pki.ids["router"]
    for old, new in (
        ("/etc/travmap/tls/ca.pem", pki.ca),
        ("/etc/travmap/tls/router.pem", r.cert),
        ("/etc/travmap/tls/router-key.pem", r.key),
    ):
        assert old in text, f"{DEPLOY.name} no longer names {old}"
        text = text.replace(old, str(new))
    cfg = tmp_path_factory.mktemp("router") / "router-secure.json5"
    cfg.write_text(text)
    port = free_tcp_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "service", "router", "--config", str(cfg),
         "--listen", f"tls/127.0.0.1:{port}"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "listening on" in line, (line, proc.stderr.read() if proc.stderr else "")
        yield f"tls/localhost:{port}"
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def bus_config(pki: Pki, router: str, role: str | None, *, ca: Path | None = None) -> BusConfig:
    ident = pki.ids[role] if role else None
    return BusConfig(
        mode="client",
        connect=(router,),
        shared_memory=False,
        tls_root_ca=str(ca or pki.ca),
        tls_cert=str(ident.cert) if ident else None,
        tls_key=str(ident.key) if ident else None,
    )


def session(pki: Pki, router: str, role: str | None) -> zenoh.Session:
    return zenoh.open(bus_config(pki, router, role).to_zenoh())


def tls_args(pki: Pki, router: str, role: str) -> list[str]:
    """The command-line options of a client with ``role``'s certificate, for robot r2."""
    ident = pki.ids[role]
    return [
        "--robot", DEPLOYED.robot, "--zenoh-mode", "client", "--zenoh-connect", router,
        "--zenoh-tls-ca", str(pki.ca), "--zenoh-tls-cert", str(ident.cert),
        "--zenoh-tls-key", str(ident.key),
    ]  # fmt: skip


class Inbox:
    """Payloads (or liveliness keys) received on a key expression, from Zenoh's threads."""

    def __init__(self) -> None:
        self.items: list[bytes] = []
        self.keys: list[str] = []
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append(sample.payload.to_bytes())
            self.keys.append(str(sample.key_expr))

    def has(self, payload: bytes) -> bool:
        with self._lock:
            return payload in self.items

    def snapshot(self) -> list[str]:
        with self._lock:
            return list(self.keys)


def wait_for(pred: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


#: How long a message that the router would pass takes to arrive on loopback (it is
#: ~1-20 ms): a denied one has not arrived after this, once a later allowed one has.
SETTLE_S = 0.3


def routed(pub: zenoh.Session, key: str, inbox: Inbox, timeout_s: float = 5.0) -> bool:
    """Put probes on ``key`` from ``pub`` until ``inbox`` sees one: the route is declared."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        pub.put(key, b"probe")
        if wait_for(lambda: inbox.has(b"probe"), 0.1):
            return True
    return False


@pytest.fixture(scope="module")
def sessions(pki: Pki, router: str) -> Iterator[dict[str, zenoh.Session]]:
    """One session per identity for the whole module; each test undeclares what it declared."""
    opened: dict[str, zenoh.Session] = {}
    try:
        for name, role in (
            ("driver", "travmap-robot"),  # the robot's sensor drivers
            ("service", "travmap-robot"),  # travmap serve, on the robot
            ("monitor", "travmap-monitor"),
            ("gpu0", "travmap-worker-gpu0"),
            ("gpu1", "travmap-worker-gpu1"),
            ("nameless", "travmap-worker"),
            ("carter1", "travmap-robot-carter1"),
            ("carter2", "travmap-robot-carter2"),
            ("fleet", "travmap-fleet"),
        ):
            opened[name] = session(pki, router, role)
        yield opened
    finally:
        for s in opened.values():
            s.close()  # type: ignore[no-untyped-call]


@pytest.mark.parametrize("who", ["no certificate", "another CA's certificate"])
def test_a_client_without_a_valid_certificate_cannot_connect(
    pki: Pki, router: str, who: str
) -> None:
    role = None if who == "no certificate" else "rogue-robot"
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        session(pki, router, role).close()  # type: ignore[no-untyped-call]


def test_only_the_robot_writes_sensor_frames(sessions: dict[str, zenoh.Session]) -> None:
    inbox = Inbox()
    key = f"{ROBOT}/sensors/lidar"
    sub = sessions["service"].declare_subscriber(key, inbox)
    assert routed(sessions["driver"], key, inbox)
    for forger in ("monitor", "gpu0", "nameless"):
        sessions[forger].put(key, f"forged by {forger}".encode())
    sessions["driver"].put(key, b"scan")
    assert wait_for(lambda: inbox.has(b"scan")), "the robot's own scan did not arrive"
    time.sleep(SETTLE_S)
    assert [p for p in inbox.items if p.startswith(b"forged")] == []
    sub.undeclare()  # type: ignore[no-untyped-call]


def test_a_monitor_reads_the_map_but_cannot_write_it(sessions: dict[str, zenoh.Session]) -> None:
    key = KEYS.map_traversability
    at_monitor, at_robot, at_worker = Inbox(), Inbox(), Inbox()
    subs = [
        sessions["monitor"].declare_subscriber(key, at_monitor),
        sessions["driver"].declare_subscriber(key, at_robot),
        sessions["gpu0"].declare_subscriber(key, at_worker),  # a worker reads no map
    ]
    assert routed(sessions["service"], key, at_monitor)
    assert routed(sessions["service"], key, at_robot)
    sessions["monitor"].put(key, b"forged grid")
    sessions["service"].put(key, b"grid")
    assert wait_for(lambda: at_monitor.has(b"grid")), "the monitor did not receive the map"
    assert wait_for(lambda: at_robot.has(b"grid"))
    time.sleep(SETTLE_S)
    assert not at_robot.has(b"forged grid")
    assert at_worker.items == []
    for s in subs:
        s.undeclare()  # type: ignore[no-untyped-call]


# --- late joiners: the AdvancedPublisher's @adv keys ------------------------------------


def _grid_publisher(s: zenoh.Session, key: str) -> zenoh.ext.AdvancedPublisher:
    """As :meth:`service.runtime.bus.Bus.advanced_publisher` declares the map's full grids."""
    return zenoh.ext.declare_advanced_publisher(
        s,
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        cache=zenoh.ext.CacheConfig(1),
        sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=0.2),
        publisher_detection=True,
    )


async def _late_join(cfg: BusConfig, key: str, *, timeout_s: float) -> list[bytes]:
    """Full grids that ``Bus.subscribe(<key>/**, history=1)`` (the monitor's) receives."""
    got: list[bytes] = []
    async with Bus.open(cfg) as bus:
        sub = bus.subscribe(Keys.stream(key), maxsize=8, history=1)

        async def drain() -> None:
            async for s in sub:
                got.append(s.payload)

        task = asyncio.create_task(drain())
        await eventually(lambda: bool(got), timeout_s=timeout_s)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    return got


@pytest.mark.parametrize(
    ("reader", "gets_it"),
    [("travmap-monitor", True), ("travmap-robot", True), ("travmap-worker-gpu0", False)],
)
async def test_a_reader_that_joins_after_the_last_grid_gets_it_from_the_cache(
    pki: Pki, router: str, sessions: dict[str, zenoh.Session], reader: str, gets_it: bool
) -> None:
    key = KEYS.map_slope
    pub = _grid_publisher(sessions["service"], key)
    pub.put(b"last grid")  # the map stops changing: nothing more is published
    t0 = time.monotonic()
    got = await _late_join(bus_config(pki, router, reader), key, timeout_s=3.0 if gets_it else 0.6)
    took = time.monotonic() - t0
    pub.undeclare()  # type: ignore[no-untyped-call]
    if gets_it:
        assert got == [b"last grid"], f"{reader} joined late and got {got}"
        assert took < 3.0
        print(f"{reader} joined late: cached grid in {took * 1e3:.0f} ms (session open incl.)")
    else:
        assert got == []


async def test_a_monitor_cannot_plant_a_cached_grid(
    pki: Pki, router: str, sessions: dict[str, zenoh.Session]
) -> None:
    key = KEYS.map_friction
    forged = _grid_publisher(sessions["monitor"], key)
    forged.put(b"forged grid")
    real = _grid_publisher(sessions["service"], key)
    real.put(b"grid")
    got = await _late_join(bus_config(pki, router, "travmap-robot"), key, timeout_s=3.0)
    await asyncio.sleep(SETTLE_S)  # a second cached grid, if any, arrives by now
    for p in (forged, real):
        p.undeclare()  # type: ignore[no-untyped-call]
    assert got == [b"grid"]


def test_map_publishers_are_detected_and_their_heartbeats_reach_readers(
    sessions: dict[str, zenoh.Session],
) -> None:
    """Publisher detection (liveliness) and sample-miss recovery (heartbeats) pass.

    The advanced subscriber watches ``<K>/**/@adv/pub/**`` for both
    (zenoh-ext advanced_subscriber.rs: its liveliness and heartbeat subscribers).
    """
    key = KEYS.map_confidence
    watch = f"{Keys.stream(key)}/@adv/pub/**"
    tokens, beats, worker_tokens = Inbox(), Inbox(), Inbox()
    subs = [
        sessions["monitor"].liveliness().declare_subscriber(watch, tokens, history=True),
        sessions["monitor"].declare_subscriber(watch, beats),
        sessions["gpu0"].liveliness().declare_subscriber(watch, worker_tokens, history=True),
    ]
    pub = _grid_publisher(sessions["service"], key)
    assert wait_for(lambda: bool(tokens.snapshot())), "the publisher's token never reached"
    [token] = tokens.snapshot()
    assert token.startswith(f"{key}/@adv/pub/")
    pub.put(b"grid")  # a new sequence number: the next sporadic heartbeat carries it
    assert wait_for(lambda: bool(beats.snapshot()), 3.0), "no heartbeat reached the monitor"
    assert beats.snapshot()[0] == token  # heartbeats go on the token's key
    assert worker_tokens.snapshot() == []
    pub.undeclare()  # type: ignore[no-untyped-call]
    for s in subs:
        s.undeclare()  # type: ignore[no-untyped-call]


# --- explain, perception, workers -------------------------------------------------------


def test_a_monitor_may_ask_why_a_cell_costs_what_it_costs(
    sessions: dict[str, zenoh.Session],
) -> None:
    key = KEYS.map_explain
    q = sessions["service"].declare_queryable(key, lambda query: query.reply(key, b"because"))
    assert wait_for(
        lambda: (
            [r.ok.payload.to_bytes() for r in sessions["monitor"].get(key, timeout=1.0) if r.ok]
            == [b"because"]
        )
    )
    # A worker asks nothing of the map.
    assert [r.ok for r in sessions["gpu0"].get(key, timeout=0.5) if r.ok] == []
    q.undeclare()  # type: ignore[no-untyped-call]


def test_perception_requests_reach_the_named_worker_only(
    sessions: dict[str, zenoh.Session],
) -> None:
    key = KEYS.segment_worker("gpu0")

    def answer_as(who: str) -> Callable[[zenoh.Query], None]:
        return lambda q: q.reply(key, who.encode())

    qs = [
        sessions[who].declare_queryable(key, answer_as(who))
        for who in ("gpu0", "gpu1", "monitor", "nameless")  # the last three pose as gpu0
    ]

    def answers() -> list[bytes]:
        replies = sessions["service"].get(
            key,
            target=zenoh.QueryTarget.ALL,  # every queryable that matches, not only the nearest
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=1.0,
        )
        return sorted(r.ok.payload.to_bytes() for r in replies if r.ok)

    assert wait_for(lambda: answers() != [])
    time.sleep(SETTLE_S)  # every declaration that the router passes is in by now
    assert answers() == [b"gpu0"]
    for q in qs:
        q.undeclare()  # type: ignore[no-untyped-call]


def test_only_a_worker_declares_a_worker_token_and_only_its_own(
    pki: Pki, router: str, sessions: dict[str, zenoh.Session]
) -> None:
    phantom = KEYS.worker_token("phantom", "segment", "sim", 2)  # as a monitor announced it
    tokens = [
        sessions[who].liveliness().declare_token(k)
        for who, k in (
            ("monitor", phantom),
            ("driver", KEYS.worker_token("robot-made", "segment", "sim", 2)),
            ("nameless", KEYS.worker_token("nameless", "segment", "sim", 2)),
            ("gpu1", KEYS.worker_token("gpu0", "segment", "sim", 9)),  # gpu1 posing as gpu0
            ("gpu1", KEYS.worker_token("gpu1", "segment", "sim", 2)),
            ("gpu0", KEYS.worker_token("gpu0", "segment", "sim", 2)),
        )
    ]
    want = {
        KEYS.worker_token("gpu0", "segment", "sim", 2),
        KEYS.worker_token("gpu1", "segment", "sim", 2),
    }
    # The pool's view (service.perception.client): a liveliness subscriber with history;
    # and a page's, from another monitor (a session sees its own tokens without the router).
    page = session(pki, router, "travmap-monitor")
    views = {"service": sessions["service"], "page": page}
    seen = {name: Inbox() for name in views}
    subs = [
        views[n].liveliness().declare_subscriber(KEYS.workers, seen[n], history=True) for n in views
    ]
    for name, inbox in seen.items():
        assert wait_for(lambda i=inbox: set(i.snapshot()) >= want), name  # type: ignore[misc]
    time.sleep(SETTLE_S)
    for name, inbox in seen.items():
        assert set(inbox.snapshot()) == want, name
    # ... and a liveliness query.
    alive = {
        str(r.ok.key_expr)
        for r in sessions["service"].liveliness().get(KEYS.workers, timeout=2.0)
        if r.ok
    }
    assert alive == want
    for t in tokens:
        t.undeclare()  # type: ignore[no-untyped-call]
    for s in subs:
        s.undeclare()  # type: ignore[no-untyped-call]
    page.close()  # type: ignore[no-untyped-call]


def test_a_worker_publishes_only_its_own_health_and_load(
    sessions: dict[str, zenoh.Session],
) -> None:
    # At the service, not at the monitor: a session gets its own puts without the router.
    health, loads, at_monitor = Inbox(), Inbox(), Inbox()
    subs = [
        sessions["service"].declare_subscriber(KEYS.health_all, health),
        sessions["service"].declare_subscriber(KEYS.worker_loads, loads),
        sessions["monitor"].declare_subscriber(KEYS.health_all, at_monitor),
    ]
    assert routed(sessions["gpu0"], KEYS.health("gpu0"), health)
    assert routed(sessions["gpu0"], KEYS.health("gpu0"), at_monitor)
    assert routed(sessions["gpu0"], KEYS.worker_load("gpu0"), loads)
    forged = [
        ("gpu0", KEYS.health("travmap")),  # the service's own report
        ("gpu0", KEYS.health("gpu1")),
        ("gpu0", KEYS.worker_load("gpu1")),
        ("nameless", KEYS.health("nameless")),
        ("nameless", KEYS.worker_load("nameless")),
        ("monitor", KEYS.health("travmap")),
    ]
    for who, key in forged:
        sessions[who].put(key, b"forged")
    sessions["gpu0"].put(KEYS.health("gpu0"), b"ok")
    sessions["gpu0"].put(KEYS.worker_load("gpu0"), b"ok")
    assert wait_for(lambda: health.has(b"ok") and loads.has(b"ok"))
    time.sleep(SETTLE_S)
    assert not health.has(b"forged"), health.snapshot()
    assert not loads.has(b"forged"), loads.snapshot()
    for s in subs:
        s.undeclare()  # type: ignore[no-untyped-call]


# --- the fleet: each robot writes only its own evidence ---------------------------------


def test_a_fleet_robot_puts_only_on_its_own_evidence_key(
    sessions: dict[str, zenoh.Session],
) -> None:
    every = Keys(robot="carter1").fleet_evidence_all
    at_fleet, at_b = Inbox(), Inbox()
    subs = [
        sessions["fleet"].declare_subscriber(every, at_fleet),
        sessions["carter2"].declare_subscriber(every, at_b),
    ]
    own = Keys(robot="carter1").fleet_evidence
    assert routed(sessions["carter1"], own, at_fleet)
    assert routed(sessions["carter1"], own, at_b)
    forged = [
        ("carter1", Keys(robot="carter2").fleet_evidence),  # robot A as robot B
        ("carter1", Keys(robot="robot").fleet_evidence),
        ("service", Keys(robot="carter1").fleet_evidence),  # the nameless robot certificate
        ("service", Keys(robot="robot").fleet_evidence),
        ("monitor", Keys(robot="carter1").fleet_evidence),
        ("gpu0", Keys(robot="carter1").fleet_evidence),
        ("fleet", Keys(robot="carter1").fleet_evidence),  # the node keeps, never writes
    ]
    for who, key in forged:
        sessions[who].put(key, f"forged by {who} on {key}".encode())
    sessions["carter1"].put(own, b"carter1's own")
    assert wait_for(lambda: at_fleet.has(b"carter1's own") and at_b.has(b"carter1's own"))
    time.sleep(SETTLE_S)
    # (A session gets its own puts without the router: the fleet's own forgery is
    # checked at carter2.)
    assert [p for p in at_b.items if p.startswith(b"forged")] == [], at_b.snapshot()
    from_others = [p for p in at_fleet.items if not p.startswith(b"forged by fleet")]
    assert [p for p in from_others if p.startswith(b"forged")] == [], at_fleet.snapshot()
    for sub in subs:
        sub.undeclare()  # type: ignore[no-untyped-call]


def _snowy_cache(robot: str, n: int) -> tuple[FrictionCache, int]:
    """A robot's friction cache that slid ``n`` times on snow (mu 0.2)."""
    cache = FrictionCache()
    cache.robot = robot
    guess = MaterialGuess(name="packed snow", mu=0.5)
    cache.update(MaterialAnswer(materials=(guess,), latency_s=0.1, model="test"), 0.0)
    snow = cache.registry.resolve("snow")
    assert snow is not None
    for k in range(n):
        ev = Evidence(material=snow, kind="saturated", u=0.2, slip=0.6, alpha=0.3, t_s=float(k))
        cache.add_evidence(snow, ev, TractionParams())
    return cache, snow


@pytest.fixture(scope="module", autouse=True)
def fleet_node(
    pki: Pki, router: str, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[Path, Path]]:
    """``travmap fleet`` (CN travmap-fleet), started with the module: (its table, its log)."""
    d = tmp_path_factory.mktemp("fleet")
    db, log = d / "fleet.sqlite", d / "fleet.log"
    node = _start(pki, router, "travmap-fleet", log, "fleet", "--db", str(db))
    try:
        yield db, log
    finally:
        assert _stop(node) == 0, log.read_text()[-2000:]
        assert "Traceback" not in log.read_text()


async def test_travmap_fleet_stores_a_robots_own_evidence_and_never_its_forgery(
    pki: Pki, router: str, fleet_node: tuple[Path, Path]
) -> None:
    """The real ``travmap fleet`` and real FleetLinks under the file.

    carter1's session runs two links: its own, and one that publishes a well-formed
    report *for carter2* on carter2's key (a report the node would store: its robot
    matches its key). Only the ACL stands between that report and the table.
    """
    db, log = fleet_node
    assert wait_for(lambda: "travmap fleet: table" in log.read_text(), 60.0), log.read_text()
    async with Bus.open(bus_config(pki, router, "travmap-robot-carter1")) as bus_a:
        own_cache, _ = _snowy_cache("carter1", 8)
        forged_cache, _ = _snowy_cache("carter2", 5)
        own = FleetLink(bus_a, Keys(robot="carter1"), own_cache)
        forger = FleetLink(bus_a, Keys(robot="carter2"), forged_cache)
        await own.start(table_timeout_s=1.0)
        await forger.start(table_timeout_s=1.0)
        forged = forger.cache.own_evidence()
        assert forged["snow"].n == 5  # a real report for carter2, ready to send

        def stored() -> set[str]:
            with FleetTable(db) as t:
                return {r.robot for r in t.reports()}

        def carter1_stored() -> bool:
            # Until the node's subscription reaches the router, a put goes nowhere: both
            # links re-send their whole report, as a robot does each period.
            forger.publish(time.monotonic(), force=True)
            own.publish(time.monotonic(), force=True)
            return "carter1" in stored()

        assert await eventually(carter1_stored, timeout_s=10.0, interval_s=0.05)
        for _ in range(5):  # more forgeries, after the route surely exists
            forger.publish(time.monotonic(), force=True)
        await asyncio.sleep(SETTLE_S)
        assert stored() == {"carter1"}
        own.close()
        forger.close()
    # Robot B joins: the table gives it carter1's snow and nothing in its own name.
    async with Bus.open(bus_config(pki, router, "travmap-robot-carter2")) as bus_b:
        cache_b, _ = _snowy_cache("carter2", 0)
        link_b = FleetLink(bus_b, Keys(robot="carter2"), cache_b)
        await link_b.start(table_timeout_s=2.0)
        assert cache_b.merged_evidence("snow").n == 8
        # The same report, from carter2's own certificate, is stored: only the sender
        # made the difference.
        link_b.cache = forged_cache

        def carter2_stored() -> bool:
            link_b.publish(time.monotonic(), force=True)
            return stored() == {"carter1", "carter2"}

        assert await eventually(carter2_stored, timeout_s=5.0, interval_s=0.05)
        link_b.close()


# --- the real commands ------------------------------------------------------------------


@dataclass
class Deployment:
    """The real commands on the router, started with the module.

    ``travmap serve`` (robot), ``travmap worker segment --name gpu0`` (worker
    gpu0) and ``travmap replay --loop`` of a ramp bag (robot) feeding the
    service; a monitor session records the service's health and every full
    traversability grid (live, no history).
    """

    pki: Pki
    router: str
    procs: dict[str, subprocess.Popen[bytes]]
    logs: Path
    health: list[Health]
    fulls: list[GridMap]
    lock: threading.Lock

    def service_health(self) -> Health | None:
        with self.lock:
            return self.health[-1] if self.health else None

    def n_fulls(self) -> int:
        with self.lock:
            return len(self.fulls)

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")


def _start(pki: Pki, router: str, role: str, log: Path, *argv: str) -> subprocess.Popen[bytes]:
    with log.open("wb") as f:  # a file, not a pipe: a chatty process never blocks on it
        return subprocess.Popen(
            [sys.executable, "-m", "service", *argv, *tls_args(pki, router, role)],
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
            stdout=subprocess.DEVNULL, stderr=f,
        )  # fmt: skip


def _stop(proc: subprocess.Popen[bytes]) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


@pytest.fixture(scope="module", autouse=True)
def deployment(
    pki: Pki, router: str, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Deployment]:
    """Autouse: the processes boot while the session-level checks above run."""
    from tests.ros2_bags import write_bag

    logs = tmp_path_factory.mktemp("deployment")
    bag = write_bag(logs, "mcap", duration_s=2.0)
    monitor = session(pki, router, "travmap-monitor")
    # A monitor-certified phantom worker, declared before the real one starts.
    phantom = monitor.liveliness().declare_token(
        DEPLOYED.worker_token("phantom", "segment", "sim", 2)
    )
    d = Deployment(pki, router, {}, logs, [], [], threading.Lock())

    def on_health(s: zenoh.Sample) -> None:
        with d.lock:
            d.health.append(decode(s.payload.to_bytes(), Health))

    def on_full(s: zenoh.Sample) -> None:
        with d.lock:
            d.fulls.append(decode(s.payload.to_bytes(), GridMap))

    subs = [
        monitor.declare_subscriber(DEPLOYED.health("travmap"), on_health),
        monitor.declare_subscriber(DEPLOYED.map_traversability, on_full),
    ]
    for name, role, argv in (
        ("serve", "travmap-robot", ["serve"]),
        ("worker", "travmap-worker-gpu0",
         ["worker", "segment", "--backend", "sim", "--name", "gpu0", "--max-in-flight", "3"]),
        # Loops until stopped: it is up before serve is; the scans before that go nowhere.
        ("replay", "travmap-robot", ["replay", str(bag.path), "--loop", "--rate", "2"]),
    ):  # fmt: skip
        d.procs[name] = _start(pki, router, role, logs / f"{name}.log", *argv)
    try:
        yield d
    finally:
        codes = {name: _stop(p) for name, p in d.procs.items()}
        phantom.undeclare()  # type: ignore[no-untyped-call]
        for sub in subs:
            sub.undeclare()  # type: ignore[no-untyped-call]
        monitor.close()  # type: ignore[no-untyped-call]
        for name, code in codes.items():
            if name != "replay":  # killed by the late-joiner test, or stopped here
                assert code == 0, f"{name} exited {code}:\n{d.log(name)[-3000:]}"
            assert "Traceback" not in d.log(name), f"{name}:\n{d.log(name)[-3000:]}"


#: serve's first report: generous, for a cold numba cache (serve compiles its kernels first).
BOOT_S = 150.0


@pytest.mark.timeout(200)
def test_the_service_pool_sees_the_real_worker_and_not_a_monitors_phantom(
    deployment: Deployment,
) -> None:
    def alive() -> float | None:
        h = deployment.service_health()
        return None if h is None else h.gauges.get("seg_workers_alive")

    assert wait_for(lambda: alive() == 1.0, BOOT_S), (alive(), deployment.log("serve")[-2000:])
    # The phantom was declared before either process started; two more reports, still one.
    n = len(deployment.health)
    assert wait_for(lambda: len(deployment.health) >= n + 2, 5.0)
    assert alive() == 1.0


@pytest.mark.timeout(200)
def test_a_monitor_that_joins_after_the_map_stopped_changing_gets_the_grid(
    deployment: Deployment,
) -> None:
    d = deployment
    assert wait_for(lambda: d.n_fulls() > 0, BOOT_S), d.log("serve")[-2000:]
    # The robot parks: its driver (the replay) is gone at once, and the map stops changing.
    # (SIGKILL: how fast replay stops on SIGINT is test_replay_cmd's business.)
    d.procs["replay"].kill()
    d.procs["replay"].wait()

    # A changing map sends a full grid every second (full_hz = 1): 1.5 s without one
    # means it stopped changing.
    def quiet() -> bool:
        n = d.n_fulls()
        time.sleep(1.5)
        return d.n_fulls() == n

    assert wait_for(quiet, 20.0)
    with d.lock:
        last, n_before = d.fulls[-1], len(d.fulls)
    t0 = time.monotonic()
    mon = subprocess.run(
        [sys.executable, "-m", "service", "monitor", "--once", "--json", "--timeout", "10",
         *tls_args(d.pki, d.router, "travmap-monitor")],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    took = time.monotonic() - t0
    assert mon.returncode == 0, mon.stderr[-2000:]
    snap = json.loads(mon.stdout.strip().splitlines()[-1])
    assert snap["map"]["seq"] == last.seq  # the cached last grid ...
    assert d.n_fulls() == n_before  # ... not a new one: nothing was published meanwhile
    assert snap["map"]["width"] == last.spec.width
    assert snap["map"]["known"] > 0
    print(f"late-joining monitor --once: grid seq {last.seq}, {took:.1f} s with its start-up")


# --- the TLS options ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "why"),
    [
        ({"tls_cert": "a.pem"}, "go together"),
        ({"tls_cert": "a.pem", "tls_key": "a-key.pem"}, "needs the CA"),
    ],
)
def test_tls_options_that_cannot_work_are_refused(kwargs: dict[str, str], why: str) -> None:
    with pytest.raises(ValueError, match=why):
        BusConfig(connect=("tls/localhost:7447",), **kwargs)  # type: ignore[arg-type]


def test_a_missing_certificate_file_is_named(tmp_path: Path) -> None:
    cfg = BusConfig(connect=("tls/localhost:7447",), tls_root_ca=str(tmp_path / "nope.pem"))
    with pytest.raises(ValueError, match=r"tls_root_ca: no such file .*nope\.pem"):
        cfg.to_zenoh()
