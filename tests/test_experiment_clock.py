"""The virtual clock and the in-process bus of ``service.experiment``."""

from __future__ import annotations

import asyncio
import time

import pytest

from service.experiment.clock import VirtualClockLoop, VirtualDeadlockError, run_virtual
from service.experiment.membus import MemoryBus


def test_sleeps_take_virtual_time_not_wall_time() -> None:
    async def main() -> tuple[float, float]:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        await asyncio.sleep(3600.0)
        return t0, loop.time()

    w0 = time.monotonic()
    t0, t1 = run_virtual(main(), start=5.0)
    assert time.monotonic() - w0 < 2.0
    assert t0 == 5.0
    assert t1 == pytest.approx(3605.0, abs=1e-6)


def test_timers_fire_in_deadline_order_and_compute_takes_no_time() -> None:
    order: list[tuple[str, float]] = []

    async def sleeper(name: str, s: float) -> None:
        await asyncio.sleep(s)
        order.append((name, asyncio.get_running_loop().time()))

    async def main() -> None:
        async def busy() -> None:
            t = asyncio.get_running_loop().time()
            sum(range(200_000))  # real CPU work: no virtual time passes
            assert asyncio.get_running_loop().time() == t

        await asyncio.gather(sleeper("c", 3.0), sleeper("a", 1.0), sleeper("b", 2.0), busy())

    run_virtual(main())
    assert [n for n, _ in order] == ["a", "b", "c"]
    assert [t for _, t in order] == pytest.approx([1.0, 2.0, 3.0], abs=1e-6)


def test_wait_for_times_out_on_the_virtual_clock() -> None:
    async def main() -> float:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        with pytest.raises(TimeoutError):
            await asyncio.wait_for(asyncio.Event().wait(), 7.5)
        return loop.time() - t0

    assert run_virtual(main()) == pytest.approx(7.5, abs=1e-6)


def test_threads_run_inline_and_take_no_virtual_time() -> None:
    async def main() -> tuple[int, float]:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        out = await asyncio.to_thread(lambda: 6 * 7)
        return out, loop.time() - t0

    assert run_virtual(main()) == (42, 0.0)


def test_a_deadlock_raises_instead_of_hanging() -> None:
    async def main() -> None:
        await asyncio.Event().wait()  # nothing will ever set it

    loop = VirtualClockLoop(deadlock_s=0.2)
    with pytest.raises(VirtualDeadlockError, match="deadlock"):
        asyncio.Runner(loop_factory=lambda: loop).run(main())
    loop.close()


def test_memory_bus_delivers_later_keeps_newest_and_counts_drops() -> None:
    async def main() -> None:
        bus = MemoryBus()
        sub = bus.subscribe("t/a/*", maxsize=2)
        pub = bus.publisher("t/a/x")
        for k in range(5):
            pub.put(bytes([k]))
        assert sub.received == 0  # delivered on a later loop iteration, like Zenoh's callback
        await asyncio.sleep(0)
        got = [(await sub.get()).payload for _ in range(2)]
        assert got == [b"\x03", b"\x04"]
        assert (sub.received, sub.dropped) == (5, 3)
        assert bus.latest("t/a/x") is not None
        assert bus.latest("t/a/x").payload == b"\x04"  # type: ignore[union-attr]
        assert bus.stats()["t/a/*:dropped"] == 3

        async def handler(q: object) -> bytes:
            return b"pong"

        async def broken(q: object) -> bytes:
            raise ValueError("no such cell")

        bus.queryable("t/q", handler)
        bus.queryable("t/bad", broken)
        [ok] = await bus.get("t/q")
        assert ok.ok
        assert (ok.payload, ok.key) == (b"pong", "t/q")
        [err] = await bus.get("t/bad")
        assert not err.ok
        assert b"no such cell" in err.payload
        await bus.aclose()
        with pytest.raises(StopAsyncIteration):
            await sub.__anext__()

    run_virtual(main())


def test_a_bridge_carries_matching_keys_one_way_and_never_on_again() -> None:
    """Two robots' buses of a fleet: A's fleet reports reach B, nothing else does."""

    async def main() -> None:
        a, b, c = MemoryBus(), MemoryBus(), MemoryBus()
        a.bridge(b, "travmap/fleet/evidence/*")
        b.bridge(c, "travmap/fleet/evidence/*")  # a chain: B must not pass A's on to C
        on_b = b.subscribe("travmap/**", maxsize=8)
        on_c = c.subscribe("travmap/**", maxsize=8)
        a.put("travmap/fleet/evidence/a", b"report")
        a.put("travmap/a/map/traversability", b"grid")  # a robot's own key stays home
        await asyncio.sleep(0)
        got = await on_b.get()
        assert (got.key, got.payload) == ("travmap/fleet/evidence/a", b"report")
        assert on_b.received == 1
        assert on_c.received == 0
        assert b.latest("travmap/a/map/traversability") is None
        b.put("travmap/fleet/evidence/b", b"b's")  # B's own report does go on to C
        await asyncio.sleep(0)
        assert (await on_c.get()).key == "travmap/fleet/evidence/b"
        await b.aclose()
        a.put("travmap/fleet/evidence/a", b"again")  # a closed peer is skipped
        await a.aclose()
        await c.aclose()

    run_virtual(main())
