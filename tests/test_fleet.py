"""The fleet's material table: reports, the SQLite table, the link, `travmap fleet`.

The end-to-end test runs the real `travmap fleet` process and real Zenoh
sessions on loopback: robot A's evidence on snow reaches robot B (which
never drove on snow) through the bus, and a robot that joins after a
restart of the fleet node gets it from the table.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from service.fleet.link import FleetLink
from service.fleet.table import FleetTable
from service.fleet.wire import FleetReport, decode_report, decode_table, encode_report
from service.friction_cache import FrictionCache
from service.runtime.bus import Bus, BusConfig
from service.runtime.keys import Keys
from tests.conftest import eventually, free_tcp_port
from workers.perception.protocols import MaterialAnswer, MaterialGuess
from workers.traction import Evidence, MaterialEvidence, TractionParams

P = TractionParams()


def _snow_evidence(n: int = 6, mu: float = 0.2) -> MaterialEvidence:
    ev = MaterialEvidence()
    for k in range(n):
        ev.add(Evidence(material=0, kind="saturated", u=mu + 0.01 * (k % 3 - 1), slip=0.6,
                        alpha=0.3, t_s=float(k)), P)  # fmt: skip
    return ev


def _cache(robot: str, snow_mu: float = 0.5) -> FrictionCache:
    c = FrictionCache()
    c.robot = robot
    guess = MaterialGuess(name="packed snow", mu=snow_mu)
    c.update(MaterialAnswer(materials=(guess,), latency_s=0.1, model="test"), 0.0)
    return c


def test_report_round_trip_and_refusals() -> None:
    rep = FleetReport(robot="a", stamp_s=3.5, materials={"snow": _snow_evidence()})
    back = decode_report(encode_report(rep))
    assert back.robot == "a"
    assert back.stamp_s == 3.5
    assert back.materials["snow"].n == 6
    assert abs(back.materials["snow"].loglik - rep.materials["snow"].loglik).max() < 1e-3
    doc = json.loads(encode_report(rep))
    with pytest.raises(ValueError, match="format 2 is not supported"):
        decode_report(json.dumps({**doc, "format": 2}).encode())
    with pytest.raises(ValueError, match="one key chunk"):
        decode_report(json.dumps({**doc, "robot": "a/b"}).encode())
    bad = json.loads(encode_report(rep))
    bad["materials"]["snow"]["loglik_f32"] = "AAAA"
    with pytest.raises(ValueError, match=r"materials\['snow'\].loglik_f32"):
        decode_report(json.dumps(bad).encode())
    with pytest.raises(ValueError, match="not JSON"):
        decode_report(b"\xff")


def test_table_keeps_the_newest_report_per_robot_across_reopen(tmp_path: Path) -> None:
    db = tmp_path / "fleet.sqlite"
    with FleetTable(db) as t:
        assert t.put(FleetReport(robot="a", stamp_s=1.0, materials={"snow": _snow_evidence(2)}))
        assert t.put(FleetReport(robot="a", stamp_s=2.0, materials={"snow": _snow_evidence(6)}))
        assert not t.put(FleetReport(robot="a", stamp_s=1.5, materials={"snow": _snow_evidence(1)}))
        assert t.put(FleetReport(robot="b", stamp_s=0.5, materials={"ice": _snow_evidence(1, 0.1)}))
        assert t.counts() == {"robots": 2, "rows": 2, "refused_stale": 1}
    with FleetTable(db) as t:
        reps = {r.robot: r for r in t.reports()}
    assert reps["a"].materials["snow"].n == 6  # replaced, never added: 6, not 2 + 6
    assert reps["b"].materials["ice"].n == 1
    (tmp_path / "junk.sqlite").write_bytes(b"not a database at all" * 100)
    with pytest.raises(ValueError, match=r"junk\.sqlite"):
        FleetTable(tmp_path / "junk.sqlite")


def test_a_committed_report_survives_kill_9(tmp_path: Path) -> None:
    db = tmp_path / "fleet.sqlite"
    code = (
        "import os, signal, sys\n"
        "from service.fleet.table import FleetTable\n"
        "from service.fleet.wire import FleetReport\n"
        "from workers.traction import Evidence, MaterialEvidence, TractionParams\n"
        "ev = MaterialEvidence()\n"
        "for k in range(4):\n"
        "    ev.add(Evidence(material=0, kind='saturated', u=0.2, slip=0.6, alpha=0.3,"
        " t_s=k), TractionParams())\n"
        f"t = FleetTable({str(db)!r})\n"
        "t.put(FleetReport(robot='a', stamp_s=1.0, materials={'snow': ev}))\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], env=_env(), timeout=60, check=False)
    assert r.returncode == -signal.SIGKILL
    with FleetTable(db) as t:
        assert [r.materials["snow"].n for r in t.reports()] == [4]


def test_cache_keeps_evidence_per_robot_and_persists_it(tmp_path: Path) -> None:
    c = _cache("a")
    snow = c.registry.resolve("snow")
    assert snow is not None
    for e in range(5):
        c.add_evidence(snow, Evidence(material=snow, kind="saturated", u=0.2, slip=0.6,
                                      alpha=0.3, t_s=float(e)), P)  # fmt: skip
    assert not c.set_remote_evidence("a", "snow", _snow_evidence(50))  # its own echo: ignored
    assert c.set_remote_evidence("b", "snow", _snow_evidence(3))
    assert c.merged_evidence("snow").n == 8
    post = c.posterior_of(snow, P)
    assert post.mean == pytest.approx(0.2, abs=0.02)
    assert "8 slip observations" in post.explain()
    c.save(tmp_path / "cache.json")
    back = FrictionCache.load(tmp_path / "cache.json")
    assert back.merged_evidence("snow").n == 8
    assert back.posterior_of(snow, P).mean == pytest.approx(post.mean, abs=1e-3)


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}


def _start_router(port: int) -> subprocess.Popen[str]:
    """``travmap router`` on loopback: robots and the fleet node meet there, as deployed."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "service", "router", "--listen", f"tcp/127.0.0.1:{port}"],
        env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert "listening on" in line, line
    return proc


def _start_fleet(db: Path, port: int) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "service", "fleet", "--db", str(db),
         "--zenoh-mode", "client", "--zenoh-connect", f"tcp/127.0.0.1:{port}"],
        env=_env(), stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert proc.stderr is not None
    deadline = time.monotonic() + 60
    for line in proc.stderr:
        if "travmap fleet: table" in line:
            return proc
        if time.monotonic() > deadline:
            break
    proc.kill()
    pytest.fail(f"travmap fleet did not start (rc {proc.poll()})")


def _stop(proc: subprocess.Popen[str]) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


async def test_robot_b_learns_snow_from_robot_a_through_travmap_fleet(tmp_path: Path) -> None:
    port = free_tcp_port()
    db = tmp_path / "fleet.sqlite"
    router = _start_router(port)
    fleet = _start_fleet(db, port)
    conf = BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",), shared_memory=False)
    try:
        async with Bus.open(conf) as bus_a, Bus.open(conf) as bus_b:
            cache_a, cache_b = _cache("a", 0.5), _cache("b", 0.5)
            link_a = FleetLink(bus_a, Keys(robot="a"), cache_a)
            link_b = FleetLink(bus_b, Keys(robot="b"), cache_b)
            await link_a.start(table_timeout_s=1.0)
            await link_b.start(table_timeout_s=1.0)
            listen = asyncio.create_task(link_b.listen())
            snow_a = cache_a.registry.resolve("snow")
            snow_b = cache_b.registry.resolve("snow")
            assert snow_a is not None
            assert snow_b is not None
            for k in range(8):  # A slides on snow; B never drives on it
                cache_a.add_evidence(snow_a, Evidence(material=snow_a, kind="saturated",
                                     u=0.2, slip=0.6, alpha=0.3, t_s=float(k)), P)  # fmt: skip
            mu_a = cache_a.posterior_of(snow_a, P).mean
            t0 = time.monotonic()
            assert link_a.publish(1.0)

            def b_has_it() -> bool:
                # Until B's subscription has reached the router, a put is not routed to
                # it: A re-sends its whole report (idempotent) as a robot does each period.
                link_a.publish(time.monotonic(), force=True)
                return abs(cache_b.posterior_of(snow_b, P).mean - mu_a) <= 0.02

            assert await eventually(b_has_it, timeout_s=1.0, interval_s=0.05), (
                "robot B's snow mu did not reach A's within 1 s"
            )
            lag = time.monotonic() - t0
            assert cache_b.merged_evidence("snow").n == 8
            assert not link_a.publish(1e9)  # nothing new: nothing sent
            # The fleet node stored it.
            assert await eventually(lambda: _rows(db) == 1, timeout_s=2.0)
            link_b.close()
            listen.cancel()
            link_a.close()
        print(f"fleet: B within 0.02 of A after {lag * 1000:.0f} ms")
        _stop(fleet)
        # A restart of the fleet node loses nothing: robot C joins and gets A's snow.
        fleet = _start_fleet(db, port)
        async with Bus.open(conf) as bus_c:
            cache_c = _cache("c", 0.5)
            link_c = FleetLink(bus_c, Keys(robot="c"), cache_c)
            await link_c.start(table_timeout_s=2.0)
            snow_c = cache_c.registry.resolve("snow")
            assert snow_c is not None
            assert cache_c.merged_evidence("snow").n == 8
            assert abs(cache_c.posterior_of(snow_c, P).mean - mu_a) <= 0.02
            link_c.close()
    finally:
        _stop(fleet)
        router.kill()
        router.wait(10)


def _rows(db: Path) -> int:
    with FleetTable(db) as t:
        return t.counts()["rows"]


def test_table_reply_round_trip() -> None:
    reps = [FleetReport(robot="a", stamp_s=1.0, materials={"snow": _snow_evidence(2)})]
    from service.fleet.wire import encode_table

    assert [r.robot for r in decode_table(encode_table(reps))] == ["a"]
    with pytest.raises(ValueError, match="format"):
        decode_table(b'{"format": 9, "reports": []}')
