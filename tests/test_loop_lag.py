"""service/runtime/loop_lag.py: event-loop lag, and kernels in worker threads keep it low."""

from __future__ import annotations

import asyncio
import sys
import time

import pytest

from service.runtime.loop_lag import LoopLagMonitor
from workers.sim.drive import DriveParams, drive
from workers.terrain_map import MapParams, TerrainMap


async def test_a_blocking_callback_shows_as_lag() -> None:
    mon = LoopLagMonitor(interval_s=0.002)
    mon.start()
    await asyncio.sleep(0.05)
    time.sleep(0.08)  # noqa: ASYNC251 - the point: the loop is blocked for 80 ms
    await asyncio.sleep(0.02)
    await mon.stop()
    st = mon.snapshot()
    assert st.samples > 5
    assert st.max_ms >= 60.0
    assert set(mon.gauges()) == {"loop_lag_p50_ms", "loop_lag_p99_ms", "loop_lag_max_ms"}
    with pytest.raises(ValueError, match="interval_s"):
        LoopLagMonitor(interval_s=0.0)


async def _lag_while_mapping(threaded: bool) -> float:
    scans = list(drive(DriveParams(distance_m=30.0, columns=512)))
    warm = TerrainMap(MapParams())
    for sc in scans[:8]:  # every kernel compiled (or loaded from numba's cache) first
        warm.integrate_scan(sc.points_s, sc.T_w_s, sc.stamp_s, max_range=20.0)
        warm.update_traversability(warm.take_dirty())
    m = TerrainMap(MapParams())
    mon = LoopLagMonitor(interval_s=0.005)
    mon.start()
    await asyncio.sleep(0.05)
    mon.reset()
    for sc in scans:
        if threaded:
            await asyncio.to_thread(
                m.integrate_scan, sc.points_s, sc.T_w_s, sc.stamp_s, max_range=20.0
            )
            await asyncio.to_thread(lambda: m.update_traversability(m.take_dirty()))
        else:
            m.integrate_scan(sc.points_s, sc.T_w_s, sc.stamp_s, max_range=20.0)
            m.update_traversability(m.take_dirty())
            await asyncio.sleep(0)
    await mon.stop()
    return mon.snapshot().p99_ms


@pytest.mark.serial  # measures the loop's p99 lag against this machine's idle noise
async def test_kernels_in_worker_threads_keep_the_loop_responsive() -> None:
    """The geometry and fusion kernels (numba, nogil) in worker threads: the loop's
    p99 lag stays under 10 ms, plus three times what this machine shows when idle
    (shared CI machines: other processes delay the loop thread too). The GIL
    switch interval is 1 ms, as the service sets it (Python's default, 5 ms,
    lets a worker's Python glue hold the loop that long)."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(0.001)
    try:
        await _compare()
    finally:
        sys.setswitchinterval(old)


async def _compare() -> None:
    # Up to three tries: on a shared CI machine another process can stall the
    # loop thread once; the claim is that the kernels themselves do not.
    seen = []
    for _ in range(3):
        idle = LoopLagMonitor(interval_s=0.005)
        idle.start()
        await asyncio.sleep(0.5)
        await idle.stop()
        noise = idle.snapshot().p99_ms
        on_loop = await _lag_while_mapping(threaded=False)
        threaded = await _lag_while_mapping(threaded=True)
        seen.append((threaded, noise, on_loop))
        if threaded < 10.0 + 3 * noise and on_loop > threaded:  # measured ~45 vs ~2-14 ms
            return
    msg = "; ".join(
        f"p99 {t:.1f} ms threaded (idle {n:.1f}, on the loop {o:.1f})" for t, n, o in seen
    )
    raise AssertionError(msg)
