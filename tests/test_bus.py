"""The asyncio <-> Zenoh bus on real sessions over loopback TCP (scouting off)."""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from conftest import eventually, free_tcp_port

from service.runtime.bus import (
    Bus,
    BusClosedError,
    BusConfig,
    BusError,
    Query,
    Reply,
    _RingInbox,
    add_bus_arguments,
)

REPO = Path(__file__).resolve().parents[1]


async def _replies(bus: Bus, key: str, payload: bytes | None = None) -> list[Reply]:
    """``get`` until some queryable answers (its declaration takes a moment to arrive)."""
    deadline = time.monotonic() + 3.0
    while True:
        replies = await bus.get(key, payload, timeout_s=1.0)
        if replies or time.monotonic() > deadline:
            return replies
        await asyncio.sleep(0.02)


# --- configuration ----------------------------------------------------------------


def test_config_writes_every_setting_into_the_zenoh_config() -> None:
    cfg = BusConfig(
        mode="client", connect=("tcp/127.0.0.1:7447", "tcp/10.0.0.2:7447"), shared_memory=False
    )
    z = cfg.to_zenoh()
    assert json.loads(z.get_json("mode")) == "client"
    assert json.loads(z.get_json("connect/endpoints")) == [
        "tcp/127.0.0.1:7447",
        "tcp/10.0.0.2:7447",
    ]
    assert json.loads(z.get_json("listen/endpoints")) == []
    assert json.loads(z.get_json("scouting/multicast/enabled")) is False
    assert json.loads(z.get_json("scouting/gossip/enabled")) is False
    assert json.loads(z.get_json("transport/shared_memory/enabled")) is False
    assert BusConfig.loopback(7000).listen == ("tcp/127.0.0.1:7000",)
    assert BusConfig.loopback(7000, listen=False).connect == ("tcp/127.0.0.1:7000",)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mode": "server"}, "BusConfig.mode"),
        ({"listen": ("127.0.0.1:7447",)}, r"BusConfig\.listen: '127\.0\.0\.1:7447' is not"),
        ({"connect": "tcp/127.0.0.1:7447"}, "must be a tuple"),
        ({"mode": "router"}, "a router needs at least one listen endpoint"),
        ({"mode": "client"}, "a client needs a router"),
    ],
)
def test_bad_configs_are_rejected_naming_the_field(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises((ValueError, TypeError), match=match):
        BusConfig(**kwargs)  # type: ignore[arg-type]


def test_command_line_options_build_the_config() -> None:
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    argv = [
        "--zenoh-mode=router",
        "--zenoh-listen=tcp/0.0.0.0:7447",
        "--zenoh-listen=udp/0.0.0.0:7447",
        "--zenoh-connect=tcp/10.0.0.1:7447",
    ]
    args = parser.parse_args(argv)
    cfg = BusConfig.from_args(args)
    assert cfg.mode == "router"
    assert cfg.listen == ("tcp/0.0.0.0:7447", "udp/0.0.0.0:7447")
    assert cfg.connect == ("tcp/10.0.0.1:7447",)
    assert not cfg.multicast_scouting
    assert BusConfig.from_args(parser.parse_args([])) == BusConfig()


async def test_open_failure_is_a_bus_error() -> None:
    # A client whose router is absent fails at open (Zenoh's exit_on_failure for clients).
    port = free_tcp_port()
    cfg = BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",), shared_memory=False)
    with pytest.raises(BusError, match=r"cannot open a Zenoh session \(client, connect tcp"):
        async with Bus.open(cfg):
            pass


# --- pub/sub ----------------------------------------------------------------------


async def test_publish_subscribe_delivers_payload_and_attachment(bus: Bus, peer_bus: Bus) -> None:
    sub = peer_bus.subscribe("t/scan/**")
    pub = bus.publisher("t/scan/lidar", congestion="block")
    assert await pub.wait_matching()
    before = time.time_ns()
    pub.put(b"\x00payload\xff", attachment=b"seq=1")
    sample = await asyncio.wait_for(sub.get(), 2.0)
    assert sample.key == "t/scan/lidar"
    assert sample.payload == b"\x00payload\xff"
    assert sample.attachment == b"seq=1"
    assert before <= sample.recv_ns <= time.time_ns()
    await pub.aput(b"second")
    assert (await asyncio.wait_for(sub.get(), 2.0)).attachment is None
    assert pub.sent == 2
    assert sub.received == 2
    assert bus.stats() == {"t/scan/lidar:sent": 2}
    assert peer_bus.stats() == {"t/scan/**:received": 2, "t/scan/**:dropped": 0}


async def test_a_slow_consumer_gets_the_newest_samples_and_drops_are_counted(
    bus: Bus, peer_bus: Bus
) -> None:
    sub = peer_bus.subscribe("t/cam", maxsize=2)
    pub = bus.publisher("t/cam", congestion="block")
    assert await pub.wait_matching()
    for i in range(10):
        pub.put(b"%d" % i)
    assert await eventually(lambda: sub.received == 10)
    assert [(await sub.get()).payload for _ in range(2)] == [b"8", b"9"]
    assert sub.dropped == 8


async def test_the_buffer_stays_bounded_while_the_loop_is_blocked(bus: Bus, peer_bus: Bus) -> None:
    sub = peer_bus.subscribe("t/burst", maxsize=3)
    pub = bus.publisher("t/burst", congestion="block")
    assert await pub.wait_matching()
    for i in range(50):
        pub.put(b"%d" % i)
    # Block the loop (as a long kernel would): Zenoh keeps delivering, the inbox keeps 3.
    deadline = time.monotonic() + 2.0
    while sub.received < 50 and time.monotonic() < deadline:
        time.sleep(0.01)  # noqa: ASYNC251 (blocking on purpose)
    assert sub.received == 50
    assert sub.dropped == 47
    assert [(await sub.get()).payload for _ in range(3)] == [b"47", b"48", b"49"]


async def test_large_payloads_over_shared_memory(free_port: int) -> None:
    big = os.urandom(2 * 1024 * 1024)
    listen = BusConfig(listen=(f"tcp/127.0.0.1:{free_port}",), shared_memory=True)
    connect = BusConfig(connect=(f"tcp/127.0.0.1:{free_port}",), shared_memory=True)
    async with Bus.open(listen) as a, Bus.open(connect) as b:
        sub = b.subscribe("t/big", maxsize=2)
        pub = a.publisher("t/big", congestion="block")
        assert await pub.wait_matching()
        pub.put(big)
        assert (await asyncio.wait_for(sub.get(), 3.0)).payload == big


async def test_iteration_ends_when_the_subscription_closes(bus: Bus, peer_bus: Bus) -> None:
    sub = peer_bus.subscribe("t/iter")
    pub = bus.publisher("t/iter", congestion="block")
    assert await pub.wait_matching()
    pub.put(b"a")
    pub.put(b"b")
    assert await eventually(lambda: sub.received == 2)
    got = []
    async for sample in sub:
        got.append(sample.payload)
        if len(got) == 1:
            sub.close()  # buffered samples are still delivered, then the loop ends
    assert got == [b"a", b"b"]
    with pytest.raises(BusClosedError):
        await sub.get()
    assert await eventually(lambda: not pub.matching)  # undeclared on the Zenoh side too
    assert peer_bus.stats()["t/iter:received"] == 2  # a closed subscription still counts


# --- query/reply ------------------------------------------------------------------


async def test_queryable_and_get_round_trip_including_a_handler_error(
    bus: Bus, peer_bus: Bus
) -> None:
    seen: list[Query] = []

    async def handler(q: Query) -> bytes | None:
        seen.append(q)
        await asyncio.sleep(0)  # runs on the loop, may await
        if q.payload == b"boom":
            msg = "no such cell"
            raise KeyError(msg)
        if q.payload == b"none":
            return None
        return b"echo:" + (q.payload or b"")

    qable = bus.queryable("t/map/explain", handler)
    replies = await _replies(peer_bus, "t/map/explain", b"x=1")
    assert replies == [Reply(ok=True, key="t/map/explain", payload=b"echo:x=1")]
    assert seen[-1].key == "t/map/explain"
    assert seen[-1].payload == b"x=1"

    [err] = await peer_bus.get("t/map/explain", b"boom", timeout_s=1.0)
    assert not err.ok
    assert err.error is not None
    assert "KeyError" in err.error
    assert "no such cell" in err.error
    assert qable.errors == 1

    assert await peer_bus.get("t/map/explain", b"none", timeout_s=1.0) == []
    # The bus survived the error and keeps serving.
    [again] = await peer_bus.get("t/map/explain?x=1;y=2", None, timeout_s=1.0)
    assert again.payload == b"echo:"
    assert seen[-1].parameters == "x=1;y=2"
    assert qable.queries == 4
    assert bus.stats() == {"t/map/explain:queries": 4, "t/map/explain:errors": 1}
    qable.close()
    for _ in range(100):  # until the undeclaration has travelled
        if await peer_bus.get("t/map/explain", timeout_s=1.0) == []:
            break
        await asyncio.sleep(0.01)
    else:
        pytest.fail("the closed queryable still answers")
    assert bus.stats() == {"t/map/explain:queries": 4, "t/map/explain:errors": 1}


async def test_get_without_a_queryable_is_empty_and_a_slow_one_times_out(
    bus: Bus, peer_bus: Bus
) -> None:
    t0 = time.monotonic()
    assert await peer_bus.get("t/nobody", timeout_s=1.0) == []
    assert time.monotonic() - t0 < 0.5

    async def slow(q: Query) -> bytes:
        await asyncio.sleep(1.0)
        return b"late"

    bus.queryable("t/slow", slow)
    replies: list[Reply] = []
    for _ in range(20):  # until the declaration has arrived (before that: [] at once)
        replies = await peer_bus.get("t/slow", timeout_s=0.2)
        if replies:
            break
    assert [(r.ok, r.payload) for r in replies] == [(False, b"Timeout")]


# --- liveliness -------------------------------------------------------------------


async def test_a_token_appears_then_disappears_when_its_session_closes(
    bus: Bus, peer_config: BusConfig
) -> None:
    early = bus.liveliness_token("t/workers/early")
    watch = bus.watch_liveliness("t/workers/*")
    assert await asyncio.wait_for(watch.get(), 2.0) == ("t/workers/early", True)  # history
    async with Bus.open(peer_config) as worker:
        worker.liveliness_token("t/workers/gpu0")
        assert await asyncio.wait_for(watch.get(), 2.0) == ("t/workers/gpu0", True)
    # The worker's session closed (as if its process died): its token is gone.
    assert await asyncio.wait_for(watch.get(), 2.0) == ("t/workers/gpu0", False)
    early.close()
    assert await asyncio.wait_for(watch.get(), 2.0) == ("t/workers/early", False)


# --- shutdown ---------------------------------------------------------------------


async def test_closed_bus_refuses_work_and_ends_iterators(zenoh_config: BusConfig) -> None:
    async with Bus.open(zenoh_config) as b:
        pub = b.publisher("t/x")
        sub = b.subscribe("t/x")
        waiter = asyncio.ensure_future(sub.get())
        await asyncio.sleep(0.01)
    with pytest.raises(BusClosedError):
        await waiter
    assert b.closed
    with pytest.raises(BusClosedError):
        pub.put(b"late")
    with pytest.raises(BusClosedError):
        b.subscribe("t/y")
    with pytest.raises(BusClosedError):
        await b.get("t/x")


async def test_closing_a_publisher_while_puts_are_in_flight(zenoh_config: BusConfig) -> None:
    """A put in a worker thread holds zenoh's publisher: closing waits for it
    (undeclaring under it raised "Already borrowed"), and a put that starts
    after the close is refused. Many rounds: the race is timing-dependent."""
    outcomes: set[str] = set()
    async with Bus.open(zenoh_config) as b:
        for round_ in range(40):
            pub = b.publisher(f"t/race/{round_}")
            puts = [asyncio.ensure_future(pub.aput(bytes(1 << 20))) for _ in range(8)]
            await asyncio.sleep(0)  # let some start
            pub.close()  # raised RuntimeError("Already borrowed") under a put
            results = await asyncio.gather(*puts, return_exceptions=True)
            outcomes |= {type(r).__name__ for r in results}
    assert outcomes <= {"NoneType", "BusClosedError"}, outcomes
    assert "BusClosedError" in outcomes  # some puts did start after the close


def test_push_after_the_loop_closed_is_silent() -> None:
    # A Zenoh callback can fire while the process shuts down its loop.
    loop = asyncio.new_event_loop()
    inbox: _RingInbox[int] = _RingInbox(loop, maxsize=2)
    loop.close()
    inbox.push(1)  # call_soon_threadsafe raises RuntimeError inside: swallowed
    assert inbox.received == 1


def test_a_process_that_opens_a_bus_exits_promptly(tmp_path: Path) -> None:
    script = tmp_path / "pub.py"
    script.write_text(
        textwrap.dedent(
            f"""
            import asyncio
            from service.runtime.bus import Bus, BusConfig

            async def main():
                cfg = BusConfig(listen=("tcp/127.0.0.1:{free_tcp_port()}",), shared_memory=False)
                async with Bus.open(cfg) as bus:
                    sub = bus.subscribe("t/self")
                    pub = bus.publisher("t/self", congestion="block")
                    bus.liveliness_token("t/alive/me")

                    async def h(q):
                        return b"ok"

                    bus.queryable("t/q", h)
                    for i in range(3):
                        pub.put(b"%d" % i)
                    got = await asyncio.wait_for(sub.get(), 2.0)
                    print("received", got.payload.decode(), flush=True)
                print("closed", flush=True)

            asyncio.run(main())
            """
        )
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, str(script)],
        capture_output=True,
        text=True,
        timeout=5,
        env=env,
        check=False,
    )
    elapsed = time.monotonic() - t0
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["received", "0", "closed"]
    assert elapsed < 5.0
