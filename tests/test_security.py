"""Mutual TLS and access control: ``deploy/zenoh/router-secure.json5`` on loopback.

The router is the real command (``travmap router --config``) running the
deploy file itself, with only its certificate paths pointed at throwaway
certificates made here (``tls_certs.py``). Clients are real Zenoh sessions
built by :class:`service.bus.BusConfig` with the ``--zenoh-tls-*`` options.
Checked, as the file's header promises:

* no certificate, or one from another CA: no connection;
* only the robot's identity writes sensor frames; a monitor's are dropped;
* a monitor reads the map but cannot write it, and may ask ``map/explain``;
* perception queries reach workers only, not a monitor posing as one.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh
from conftest import free_tcp_port

from service.bus import BusConfig

pytest.importorskip("cryptography", reason="the cryptography package makes the test certificates")
from tls_certs import Identity, make_ca, make_identity

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy" / "zenoh" / "router-secure.json5"
ROBOT = "travmap/r1"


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
    for role in ("router", "travmap-robot", "travmap-monitor", "travmap-worker"):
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


def session(pki: Pki, router: str, role: str | None, *, ca: Path | None = None) -> zenoh.Session:
    ident = pki.ids[role] if role else None
    cfg = BusConfig(
        mode="client",
        connect=(router,),
        shared_memory=False,
        tls_root_ca=str(ca or pki.ca),
        tls_cert=str(ident.cert) if ident else None,
        tls_key=str(ident.key) if ident else None,
    )
    return zenoh.open(cfg.to_zenoh())


class Inbox:
    """Payloads received on a key expression, from Zenoh's threads."""

    def __init__(self) -> None:
        self.items: list[bytes] = []
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append(sample.payload.to_bytes())

    def has(self, payload: bytes) -> bool:
        with self._lock:
            return payload in self.items


def wait_for(pred: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


@pytest.fixture
def sessions(pki: Pki, router: str) -> Iterator[dict[str, zenoh.Session]]:
    opened: dict[str, zenoh.Session] = {}
    try:
        for name, role in (
            ("driver", "travmap-robot"),  # the robot's sensor drivers
            ("service", "travmap-robot"),  # travmap serve, on the robot
            ("monitor", "travmap-monitor"),
            ("worker", "travmap-worker"),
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
    sub = sessions["service"].declare_subscriber(f"{ROBOT}/sensors/lidar", inbox)
    time.sleep(0.5)  # declarations propagate through the router
    sessions["monitor"].put(f"{ROBOT}/sensors/lidar", b"forged by monitor")
    sessions["worker"].put(f"{ROBOT}/sensors/lidar", b"forged by worker")
    sessions["driver"].put(f"{ROBOT}/sensors/lidar", b"scan")
    assert wait_for(lambda: inbox.has(b"scan")), "the robot's own scan did not arrive"
    time.sleep(0.3)
    assert not inbox.has(b"forged by monitor")
    assert not inbox.has(b"forged by worker")
    sub.undeclare()  # type: ignore[no-untyped-call]


def test_a_monitor_reads_the_map_but_cannot_write_it(sessions: dict[str, zenoh.Session]) -> None:
    key = f"{ROBOT}/map/traversability"
    at_monitor, at_robot = Inbox(), Inbox()
    subs = [
        sessions["monitor"].declare_subscriber(key, at_monitor),
        sessions["driver"].declare_subscriber(key, at_robot),
    ]
    time.sleep(0.5)
    sessions["monitor"].put(key, b"forged grid")
    sessions["service"].put(key, b"grid")
    assert wait_for(lambda: at_monitor.has(b"grid")), "the monitor did not receive the map"
    assert wait_for(lambda: at_robot.has(b"grid"))
    time.sleep(0.3)
    assert not at_robot.has(b"forged grid")
    for s in subs:
        s.undeclare()  # type: ignore[no-untyped-call]


def test_a_monitor_may_ask_why_a_cell_costs_what_it_costs(
    sessions: dict[str, zenoh.Session],
) -> None:
    key = f"{ROBOT}/map/explain"
    q = sessions["service"].declare_queryable(key, lambda query: query.reply(key, b"because"))
    time.sleep(0.5)
    replies = list(sessions["monitor"].get(key, timeout=3.0))
    assert [r.ok.payload.to_bytes() for r in replies if r.ok is not None] == [b"because"]
    q.undeclare()  # type: ignore[no-untyped-call]


def test_perception_requests_reach_workers_only(sessions: dict[str, zenoh.Session]) -> None:
    key = f"{ROBOT}/perception/segment"
    qs = [
        sessions["worker"].declare_queryable(key, lambda q: q.reply(key, b"worker masks")),
        sessions["monitor"].declare_queryable(key, lambda q: q.reply(key, b"monitor masks")),
    ]
    token = sessions["worker"].liveliness().declare_token(f"{ROBOT}/perception/workers/w1")
    time.sleep(0.5)
    replies = sessions["service"].get(
        key,
        target=zenoh.QueryTarget.ALL,  # every queryable that matches, not only the nearest
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=3.0,
    )
    got = [r.ok.payload.to_bytes() for r in replies if r.ok]
    assert got == [b"worker masks"]
    alive = [
        str(r.ok.key_expr)
        for r in sessions["service"].liveliness().get(f"{ROBOT}/perception/workers/*", timeout=3.0)
        if r.ok
    ]
    assert alive == [f"{ROBOT}/perception/workers/w1"]
    token.undeclare()  # type: ignore[no-untyped-call]
    for q in qs:
        q.undeclare()  # type: ignore[no-untyped-call]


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
