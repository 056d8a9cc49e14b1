"""No blocking put on the loop: a stalled ROS 2 subscriber costs the service nothing.

A real subscriber in its own process (eclipse-zenoh only) takes the
bridge's grids and updates over TCP on loopback, then is stopped with
SIGSTOP: it reads nothing, its socket buffer fills and so does Zenoh's
queue for that link. With CongestionControl.BLOCK a put would then wait
5 s (Zenoh's ``block.wait_before_close``; measured) on the event loop.
rmw_zenoh declares KEEP_LAST publishers with DROP
(``rmw_zenoh_cpp/src/detail/rmw_publisher_data.cpp``, ``PublisherData::make``:
``Z_CONGESTION_CONTROL_DROP`` unless KEEP_ALL and RELIABLE) and so do we,
and every put runs on the bridge's put thread, not the loop. The loop's
lag (``service.runtime.loop_lag``, as health reports it) stays low while the bridge
publishes 640 kB grids at up to 10 Hz into the stalled link, the put thread counts
what it dropped, and the subscriber, woken, sees gaps in the attachment's
sequence numbers where Zenoh dropped.
"""

from __future__ import annotations

import asyncio
import os
import signal
import struct
import sys
import time

import numpy as np
import pytest

from schemas.grid import GridSpec
from service.pipelines.streams import GridStream
from service.ros2.bridge import Ros2Bridge, Ros2Options
from service.ros2.msgdefs import OCCUPANCY_GRID, type_hash
from service.runtime.bus import Bus, BusConfig
from service.runtime.keys import Keys
from service.runtime.loop_lag import LoopLagMonitor
from tests.conftest import eventually, free_tcp_port
from workers.grid import Window

# It measures the loop's lag: alone, after the parallel tier (make test).
pytestmark = pytest.mark.serial

SUBSCRIBER = r"""
import json, struct, sys, threading, time
import zenoh
cfg = zenoh.Config()
for k, v in {"mode": "peer", "connect/endpoints": [sys.argv[1]],
             "scouting/multicast/enabled": False, "scouting/gossip/enabled": False,
             "transport/shared_memory/enabled": False}.items():
    cfg.insert_json5(k, json.dumps(v))
s = zenoh.open(cfg)
lock = threading.Lock()
seqs = []
def on(sample):
    seq = struct.unpack_from("<q", sample.attachment.to_bytes())[0]
    with lock:
        seqs.append(seq)
sub = s.declare_subscriber(sys.argv[2], on)
print("ready", flush=True)
while True:
    time.sleep(0.05)
    with lock:
        got = list(seqs)
    print(json.dumps({"n": len(got), "max": max(got, default=0),
                      "gaps": sum(b - a - 1 for a, b in zip(got, got[1:]) if b > a + 1)}),
          flush=True)
"""


async def test_a_stalled_subscriber_does_not_stall_the_loop() -> None:
    import json

    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys()
    spec = GridSpec(origin_x=0.0, origin_y=0.0, resolution=0.1, width=800, height=800)
    grid_key = f"0/traversability/nav_msgs::msg::dds_::OccupancyGrid_/{type_hash(OCCUPANCY_GRID)}"
    async with Bus.open(BusConfig(listen=(ep,), shared_memory=False)) as bus:
        bridge = Ros2Bridge(bus, keys, Ros2Options(full_hz=10.0, ingest=False))
        stop = asyncio.Event()
        task = asyncio.create_task(bridge.run(stop))
        stream = GridStream(bus, keys.map_traversability, full_hz=2.0)
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-c", SUBSCRIBER, ep, grid_key, stdout=asyncio.subprocess.PIPE
        )
        assert proc.stdout is not None
        lines: list[dict[str, int]] = []

        async def read() -> None:
            assert proc.stdout is not None
            async for raw in proc.stdout:
                if raw.startswith(b"{"):
                    lines.append(json.loads(raw))

        try:
            assert (await asyncio.wait_for(proc.stdout.readline(), 20.0)).strip() == b"ready"
            reader = asyncio.create_task(read())
            rng = np.random.default_rng(0)
            occ = rng.integers(0, 101, spec.shape).astype(np.int8)
            kinds = {"occupancy": "occupancy"}
            lag = LoopLagMonitor(interval_s=0.01)
            lag.start()

            def grids_put() -> int:
                return bridge.counters().get("ros2_grids", 0)

            async def publish(seconds: float, *, grids: int = 0) -> None:
                """For ``seconds`` and at least until ``grids`` more full grids went (6 s max)."""
                t_end, g_end = time.monotonic() + seconds, grids_put() + grids
                t_max = time.monotonic() + max(seconds, 6.0)
                n = 0
                while time.monotonic() < t_end or (
                    grids_put() < g_end and time.monotonic() < t_max
                ):
                    i0 = int(rng.integers(0, spec.height - 40))
                    w = Window(i0, i0 + 40, 0, spec.width)
                    occ[w.slices] = rng.integers(0, 101, w.shape).astype(np.int8)
                    stream.publish(spec, {"occupancy": occ}, kinds, w, stamp_ns=1 + n)
                    n += 1
                    await asyncio.sleep(0.02)

            await publish(0.5)  # the link works: grids arrive
            assert await eventually(lambda: bool(lines) and lines[-1]["n"] >= 2, timeout_s=5.0)
            lag.reset()
            await publish(2.0)  # the same work on a healthy link: the baseline
            healthy = lag.snapshot()
            os.kill(proc.pid, signal.SIGSTOP)
            lag.reset()
            sent_before = grids_put()
            # 30 grids of 640 kB (19 MB) into a link nobody reads: more than the socket
            # buffers (grown on the healthy link) and Zenoh's queue hold.
            await publish(2.0, grids=30)
            await asyncio.sleep(0.05)  # the monitor's sample after a put that held the loop
            stalled = lag.snapshot()
            grids = grids_put() - sent_before
            os.kill(proc.pid, signal.SIGCONT)
            await publish(1.0)
            await asyncio.sleep(0.5)
            seen = lines[-1]
        finally:
            if proc.returncode is None:
                os.kill(proc.pid, signal.SIGCONT)
                proc.kill()
            await proc.wait()
            stop.set()
            await task
        counters = bridge.counters()
        reader.cancel()

    print(
        f"healthy link: loop lag p50 {healthy.p50_ms:.1f} ms, p99 {healthy.p99_ms:.1f} ms, "
        f"max {healthy.max_ms:.1f} ms over {healthy.samples} samples"
    )
    print(
        f"stalled link: loop lag p50 {stalled.p50_ms:.1f} ms, p99 {stalled.p99_ms:.1f} ms, "
        f"max {stalled.max_ms:.1f} ms over {stalled.samples} samples; {grids} grids put; "
        f"put thread dropped {counters.get('ros2_put_dropped', 0)}; subscriber got "
        f"{seen['n']} of {seen['max']}, gaps {seen['gaps']}"
    )
    # What health calls loop lag: no higher than on the healthy link (a blocking put
    # shows 5000 ms here; DROP on the loop up to 17 ms a put).
    assert stalled.samples >= 50
    assert stalled.max_ms < max(2 * healthy.max_ms, 50.0), (healthy, stalled)
    assert stalled.p99_ms < max(1.5 * healthy.p99_ms, healthy.p99_ms + 10.0), (healthy, stalled)
    assert grids >= 30  # the bridge kept publishing big grids all along
    # Drops are counted where they happen: Zenoh's as sequence gaps at the subscriber.
    assert seen["gaps"] >= 1, seen
    # ... and the put thread's: every put it was given went out, or is counted dropped.
    put = {k: counters.get(f"ros2_put_{k}", 0) for k in ("submitted", "sent", "dropped", "failed")}
    assert put["submitted"] == put["sent"] + put["dropped"] + put["failed"], put
    assert put["failed"] == 0, put
    assert struct.calcsize("<q") == 8
