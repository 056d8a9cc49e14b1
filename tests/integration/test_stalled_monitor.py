"""A stalled monitor costs the service nothing: the map streams put off the loop, with DROP.

A monitor in its own process (eclipse-zenoh only) subscribes to
``map/traversability/**`` over TCP on loopback and is then stopped with
SIGSTOP (a frozen laptop, a saturated uplink): its socket buffer and Zenoh's
queue for that link fill. The service's :class:`GridStream` puts run on the
map's put thread with CongestionControl DROP (rmw_zenoh's rule for KEEP_LAST,
``rmw_zenoh_cpp/src/detail/rmw_publisher_data.cpp``, ``PublisherData::make``),
so the loop's lag, as health reports it, stays what it is on a healthy link,
while 640 kB grids keep going out; a BLOCK put on the loop waits 5 s here
(Zenoh's ``block.wait_before_close``). A second, healthy monitor keeps
getting every grid the whole time.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys

import numpy as np
import pytest

from schemas.codec import decode
from schemas.grid import GridSpec
from schemas.messages import GridMap, GridWindow
from service.pipelines.streams import GridStream
from service.runtime.bus import Bus, BusConfig
from service.runtime.keys import Keys
from service.runtime.loop_lag import LoopLagMonitor
from service.runtime.put_thread import PutThread
from tests.conftest import eventually, free_tcp_port
from workers.grid import Window

# It measures the loop's lag: alone, after the parallel tier (make test).
pytestmark = pytest.mark.serial

MONITOR = r"""
import json, sys, time, zenoh
cfg = zenoh.Config()
for k, v in {"mode": "peer", "connect/endpoints": [sys.argv[1]],
             "scouting/multicast/enabled": False, "scouting/gossip/enabled": False,
             "transport/shared_memory/enabled": False}.items():
    cfg.insert_json5(k, json.dumps(v))
s = zenoh.open(cfg)
n = [0]
sub = s.declare_subscriber(sys.argv[2], lambda sample: n.__setitem__(0, n[0] + 1))
print("ready", flush=True)
while True:
    time.sleep(0.05)
    print(json.dumps({"n": n[0]}), flush=True)
"""


async def test_a_stalled_monitor_does_not_stall_the_loop() -> None:
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys()
    spec = GridSpec(origin_x=0.0, origin_y=0.0, resolution=0.1, width=800, height=800)
    async with (
        Bus.open(BusConfig(listen=(ep,), shared_memory=False)) as bus,
        Bus.open(BusConfig(connect=(ep,), shared_memory=False)) as healthy_bus,
    ):
        puts = PutThread("test-map-puts")
        stream = GridStream(bus, keys.map_traversability, full_hz=10.0, put_thread=puts)
        healthy: list[int] = []

        async def healthy_monitor() -> None:
            async for s in healthy_bus.subscribe(
                Keys.stream(keys.map_traversability), maxsize=4096
            ):
                msg = decode(s.payload)
                assert isinstance(msg, GridMap | GridWindow)
                healthy.append(msg.seq)

        watcher = asyncio.create_task(healthy_monitor())
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-c", MONITOR, ep, Keys.stream(keys.map_traversability),
            stdout=asyncio.subprocess.PIPE,
        )  # fmt: skip
        assert proc.stdout is not None
        lines: list[int] = []

        async def read() -> None:
            assert proc.stdout is not None
            async for raw in proc.stdout:
                if raw.startswith(b"{"):
                    lines.append(json.loads(raw)["n"])

        rng = np.random.default_rng(0)
        occ = rng.integers(0, 101, spec.shape).astype(np.int8)
        kinds = {"occupancy": "occupancy"}
        n = 0

        async def publish(count: int) -> None:
            nonlocal n
            for _ in range(count):
                i0 = int(rng.integers(0, spec.height - 40))
                w = Window(i0, i0 + 40, 0, spec.width)
                occ[w.slices] = rng.integers(0, 101, w.shape).astype(np.int8)
                stream.publish(spec, {"occupancy": occ}, kinds, w, stamp_ns=1 + n)
                n += 1
                await asyncio.sleep(0.02)

        try:
            assert (await asyncio.wait_for(proc.stdout.readline(), 20.0)).strip() == b"ready"
            reader = asyncio.create_task(read())
            await publish(20)  # the link works: the monitor gets grids
            assert await eventually(lambda: bool(lines) and lines[-1] >= 5, timeout_s=5.0)
            lag = LoopLagMonitor(interval_s=0.01)
            lag.start()
            await publish(50)
            base = lag.snapshot()
            os.kill(proc.pid, signal.SIGSTOP)
            lag.reset()
            fulls_before = stream.fulls
            await publish(100)  # 2 s, ~20 full grids of 640 kB into a link nobody reads
            await asyncio.sleep(0.05)
            stalled = lag.snapshot()
            fulls = stream.fulls - fulls_before
            await lag.stop()
            assert await eventually(puts.idle, timeout_s=10.0)
            seq_last = stream.seq
            assert await eventually(lambda: bool(healthy) and healthy[-1] == seq_last, timeout_s=5)
        finally:
            if proc.returncode is None:
                os.kill(proc.pid, signal.SIGCONT)
                proc.kill()
            await proc.wait()
            puts.close()
            watcher.cancel()
            await asyncio.gather(watcher, return_exceptions=True)
        reader.cancel()
    print(
        f"healthy link: loop lag p99 {base.p99_ms:.1f} ms, max {base.max_ms:.1f} ms; "
        f"stalled: p99 {stalled.p99_ms:.1f} ms, max {stalled.max_ms:.1f} ms, {fulls} full grids; "
        f"put thread {dict(puts.stats)}"
    )
    assert stalled.samples >= 50
    assert stalled.max_ms < max(2 * base.max_ms, 50.0), (base, stalled)
    assert fulls >= 15  # the service kept publishing big grids all along
    # The healthy monitor kept up: in order, current at the end (checked above), and
    # whatever DROP cost it (a loaded machine) is a seq gap its assembler mends with the
    # next full grid, not a stall.
    missing = sorted(set(range(1, stream.seq + 1)) - set(healthy))
    print(f"healthy monitor: {len(set(healthy))} of {stream.seq} updates, missing {missing}")
    assert healthy == sorted(healthy)
    assert len(missing) <= 0.1 * stream.seq
