"""Scan-to-grid latency by stage (service/pipelines/latency.py), and the map lock's
priority for the scan path (service/pipelines/context.py, issue 22 item 3).

Real pipelines (geometry, fusion, publisher) on a real Zenoh session; the
scans come from a second session, with the robot's publish-time attachment,
as the simulator sends them.
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

import numpy as np
import pytest

from schemas.codec import encode, publish_time
from schemas.messages import PointCloud
from service.friction_cache import FrictionCache
from service.pipelines.context import PriorityLock, Runtime, map_params_from_config
from service.pipelines.fusion import FusionPipeline
from service.pipelines.geometry import GeometryPipeline
from service.pipelines.latency import STAGES, ScanTrace
from service.pipelines.publish import MapPublisher
from service.runtime.bus import Bus
from service.runtime.config import ServiceConfig
from service.runtime.keys import Keys
from service.runtime.poses import PoseBuffer
from tests.conftest import eventually
from workers.terrain_map import TerrainMap

S = 1_000_000_000


def _runtime(bus: Any) -> Runtime:
    cfg = ServiceConfig()
    rt = Runtime(
        cfg=cfg, bus=bus, keys=Keys(), map=TerrainMap(map_params_from_config(cfg)),
        poses=PoseBuffer(), cache=FrictionCache(), spawn=lambda coro, name: None,
    )  # fmt: skip
    # LiDAR at the map's origin, 1 m up: no pose wait, the ground at z = 0.
    T = np.eye(4)
    T[2, 3] = 1.0
    rt.poses.add("map", "lidar", 0, T, static=True)
    return rt


def _ground(rng: np.random.Generator, n: int = 3000) -> np.ndarray:
    xy = rng.uniform(-4.0, 4.0, (n, 2))
    return np.column_stack([xy, rng.normal(-1.0, 0.01, n)]).astype(np.float32)


@pytest.mark.timeout(30)
@pytest.mark.parametrize("inline", [True, False], ids=["fused-in-scan-hold", "fusion-task"])
async def test_stage_gauges_exist_and_add_up_to_the_scan_to_grid_latency(
    bus: Bus, peer_bus: Bus, inline: bool
) -> None:
    """inline: the orchestrator's default (no fusion rate cap); else the fusion task."""
    rt = _runtime(bus)
    T0 = rt.poses.lookup("map", "lidar", 0)
    assert T0 is not None
    rt.map.integrate_scan(_ground(np.random.default_rng(1)), T0, 0)
    publisher = MapPublisher(rt)
    fusion = FusionPipeline(rt, publisher)
    geometry = GeometryPipeline(rt, publisher, fusion if inline else None)
    traces: list[ScanTrace] = []
    add_trace = rt.stages.add_trace

    def keep(tr: ScanTrace) -> None:
        traces.append(tr)
        add_trace(tr)

    rt.stages.add_trace = keep  # type: ignore[method-assign,assignment]
    tasks = [
        asyncio.create_task(geometry.run(bus.subscribe(rt.keys.lidar, maxsize=8))),
        asyncio.create_task(fusion.run()),
    ]
    try:
        pub = peer_bus.publisher(rt.keys.lidar, congestion="block")
        await asyncio.sleep(0.3)  # the subscription's declaration reaches the peer
        rng = np.random.default_rng(0)
        n = 12
        for k in range(n):
            msg = PointCloud(stamp_ns=(k + 1) * S // 10, frame="lidar", xyz=_ground(rng), fields={})
            pub.put(encode(msg), attachment=publish_time(time.time_ns()))
            await asyncio.sleep(0.05)
        assert await eventually(lambda: len(traces) >= n - 2, timeout_s=10.0), len(traces)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        publisher.close()
    lat = list(publisher.latency_ms)
    assert len(lat) == len(traces)
    for tr, total in zip(traces, lat, strict=True):
        d = tr.durations_ms()
        assert tuple(d) == STAGES, d  # every stage, once, in order
        assert all(v >= -0.001 for v in d.values()), d
        # The stages are contiguous: their sum is the latency the publisher measured.
        assert sum(d.values()) == pytest.approx(total, abs=0.01), (d, total)
    g = publisher.latency_gauges()
    for stage in STAGES:
        assert f"stage_{stage}_ms_p50" in g, sorted(g)
        assert f"stage_{stage}_ms_p99" in g, sorted(g)
    assert g["stage_total_ms_p50"] == pytest.approx(g["scan_to_grid_ms_p50"], abs=0.01)
    # Off the path, and the holders of the map lock, timed too.
    for name in ("encode", "put", "lock_hold_geometry"):
        assert f"stage_{name}_ms_p99" in g, sorted(g)
    if inline:
        # One hold from the scan to its grid: no hop back to the loop, no second wait.
        assert g["stage_handoff_ms_p99"] == 0.0
        assert g["stage_fusion_wait_ms_p99"] == 0.0
        assert rt.stats["trav_updates"] == len(traces)
    else:
        assert "stage_lock_hold_fusion_ms_p99" in g


@pytest.mark.timeout(30)
async def test_a_scan_is_not_queued_behind_long_camera_work_at_the_map_lock() -> None:
    """Eight slow camera fusions (100 ms each, under the map lock) are queued when a
    scan arrives: it waits for the one inside, not for the queue (~800 ms)."""
    rt = _runtime(None)

    class _Publisher:
        def scan_arrived(self, sent_ns: int, stamp_ns: int) -> None:
            pass

    geometry = GeometryPipeline(rt, _Publisher())  # type: ignore[arg-type]
    msg = PointCloud(stamp_ns=S, frame="lidar", xyz=_ground(np.random.default_rng(0)), fields={})
    await geometry.process(msg, time.time_ns())  # the kernels warm
    done: list[float] = []

    def slow_fuse() -> None:
        time.sleep(0.1)
        done.append(time.monotonic())

    camera = [asyncio.create_task(rt.in_map(slow_fuse, who="camera_fuse")) for _ in range(8)]
    await asyncio.sleep(0.02)  # one inside, the rest waiting (or waiting for a thread)
    trace = ScanTrace(time.time_ns())
    trace.mark("decode")
    t0 = time.monotonic()
    window = await geometry.process(msg, trace.sent_ns, trace=trace)
    scan_done = time.monotonic()
    await asyncio.gather(*camera)
    assert window is not None
    assert not window.empty
    d = trace.durations_ms()
    # Behind at most the one holder inside (100 ms) plus scheduling on a loaded machine.
    assert d["lock_wait"] < 300.0, d
    assert scan_done - t0 < 0.4, d
    # The camera work still all ran, most of it after the scan.
    assert len(done) == 8
    assert sum(t > scan_done for t in done) >= 5, (done, scan_done)


def test_priority_waiters_go_before_normal_ones() -> None:
    import threading

    lock = PriorityLock()
    order: list[str] = []
    lock.acquire()
    threads = [
        threading.Thread(target=lambda n=n: _take(lock, n, False, order)) for n in ("a", "b")
    ]
    for t in threads:
        t.start()
    time.sleep(0.05)
    hi = threading.Thread(target=lambda: _take(lock, "scan", True, order))
    hi.start()
    time.sleep(0.05)
    lock.release()
    for t in (*threads, hi):
        t.join(5)
    assert order[0] == "scan", order
    assert sorted(order[1:]) == ["a", "b"]


def _take(lock: PriorityLock, name: str, priority: bool, order: list[str]) -> None:
    with lock.hold(priority=priority):
        order.append(name)
