"""``travmap bench live``: what watching costs, and how fast the page shows a new grid.

A publisher in this process stands in for the service: a ``--size`` x
``--size`` traversability grid at ``--hz`` on ``map/traversability`` (with
the service's publish-time attachment; with ``--window N`` as the service
sends it: an N x N ``GridWindow`` on ``map/traversability/window`` per update
and the full grid once a second; else the whole grid every time), slope/friction/confidence at
2 Hz, and a health report each second, through a router here, on loopback.

1. **CPU**: the process CPU time (``/proc/<pid>/stat``) over ``--seconds`` of
   ``travmap monitor`` in a subprocess -- terminal only; with ``--web`` and a
   headless Chromium page connected; with ``--foxglove`` and no client --
   beside the **peer**, a bare Zenoh subscriber process that only receives
   the same four topics (the floor any watcher pays). Given in % of one core
   and in % of a 2-core robot (the target: the monitor adds <= 5 %).
2. **Latency**: publication (the attachment's wall clock) to the page having
   drawn the grid (``requestAnimationFrame`` after the frame, same clock,
   same host), from the page's own record; beside the peer, a bare WebSocket
   client's receive time of the same frames. Target: <= 200 ms.

Needs Debian's ``chromium`` for the page columns (they stay empty without).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from service.cli.bench.common import table

__all__ = ["add_arguments", "format_table", "run"]

_TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--size", type=int, default=400, help="grid side, cells (default 400)")
    p.add_argument("--hz", type=float, default=10.0, help="grids per second (default 10)")
    p.add_argument(
        "--window",
        type=int,
        default=0,
        metavar="N",
        help="changed window per update, N x N cells around a moving point (0: the whole "
        "grid, the worst case; default 0)",
    )
    p.add_argument("--seconds", type=float, default=10.0, help="each measurement (default 10)")


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICK  # utime + stime


async def _measure_cpu(proc: subprocess.Popen[bytes], seconds: float) -> float:
    """CPU seconds per wall second of ``proc`` over ``seconds`` (after a 2 s settle)."""
    await asyncio.sleep(2.0)
    if proc.poll() is not None:
        msg = f"a measured process exited early ({proc.returncode})"
        raise RuntimeError(msg)
    c0, t0 = _cpu_s(proc.pid), time.monotonic()
    await asyncio.sleep(seconds)
    return (_cpu_s(proc.pid) - c0) / (time.monotonic() - t0)


async def _publish(
    bus: Any, keys: Any, *, size: int, hz: float, window: int, stop: asyncio.Event
) -> None:
    from schemas.codec import encode, publish_time
    from schemas.grid import GridSpec
    from schemas.messages import GridMap, Health
    from schemas.windows import crop_window
    from service.runtime.keys import Keys

    spec = GridSpec(origin_x=-size * 0.125, origin_y=-size * 0.125, resolution=0.25,
                    width=size, height=size)  # fmt: skip
    rng = np.random.default_rng(0)
    occ = rng.integers(-1, 101, (size, size)).astype(np.int8)
    interp = rng.random((size, size)) < 0.1
    alpha: npt.NDArray[np.generic] = (rng.random((size, size)) * 0.5).astype(np.float32)
    pubs = {t: bus.publisher(f"{keys.root}/map/{t}", congestion="block")
            for t in ("traversability", "slope", "friction", "confidence")}  # fmt: skip
    health_pub = bus.publisher(keys.health("travmap"))
    seq, t_next, k = 0, time.monotonic(), 0
    while not stop.is_set():
        k += 1
        if window > 0:
            c = (k * 3) % max(1, size - window)
            win = (c, c + window, c, c + window)
            occ[win[0] : win[1], win[2] : win[3]] = (
                occ[win[0] : win[1], win[2] : win[3]] + 7
            ) % 101
        else:
            win = (0, size, 0, size)
        seq += 1
        grid = GridMap(stamp_ns=time.time_ns(), spec=spec, layers={"occupancy": occ,
                       "interpolated": interp}, kinds={"occupancy": "occupancy",
                       "interpolated": "mask"}, seq=seq, window=win)  # fmt: skip
        if window > 0 and k % max(1, round(hz)) != 0:
            # As the service does: the changed window, and the full grid once a second.
            win_key = Keys.window(f"{keys.root}/map/traversability")
            if win_key not in pubs:
                pubs[win_key] = bus.publisher(win_key, congestion="block")
            pubs[win_key].put(encode(crop_window(grid)), attachment=publish_time(time.time_ns()))
        else:
            pubs["traversability"].put(encode(grid), attachment=publish_time(time.time_ns()))
        if k % max(1, round(hz / 2)) == 0:
            for t, layers, kinds in (
                ("slope", {"alpha": alpha}, {"alpha": "angle_rad"}),
                ("friction", {"mu": alpha}, {"mu": "friction_mu"}),
                ("confidence", {"confidence": alpha}, {"confidence": "confidence"}),
            ):
                seq += 1
                pubs[t].put(encode(GridMap(stamp_ns=time.time_ns(), spec=spec, layers=layers,
                                           kinds=kinds, seq=seq)))  # fmt: skip
        if k % max(1, round(hz)) == 0:
            health_pub.put(encode(Health(node="travmap", stamp_ns=time.time_ns(), status="ok",
                                         counters={"scans": k}, gauges={})))  # fmt: skip
        t_next += 1.0 / hz
        await asyncio.sleep(max(0.0, t_next - time.monotonic()))


async def _ws_peer(url: str, seconds: float) -> list[float]:
    """A bare WebSocket client: publication -> received, ms, for traversability frames."""
    import struct

    from websockets.asyncio.client import connect

    out: list[float] = []
    async with connect(url, max_size=2**26) as ws:
        end = time.monotonic() + seconds
        connected_ns = time.time_ns()
        while time.monotonic() < end:
            msg = await asyncio.wait_for(ws.recv(), 5.0)
            if isinstance(msg, bytes):
                (hl,) = struct.unpack_from("<I", msg)
                head = json.loads(msg[4 : 4 + hl])
                if head["layer"] == "traversability" and head["pub_ns"] >= connected_ns:
                    out.append((time.time_ns() - head["pub_ns"]) / 1e6)
    return out


def _stats(xs: list[float]) -> dict[str, float | None]:
    if not xs:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    a = np.array(xs)
    return {"n": len(xs), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}  # fmt: skip


async def _run(opts: argparse.Namespace) -> dict[str, Any]:
    from service.cli.demo import free_port
    from service.runtime.bus import Bus, BusConfig
    from service.runtime.children import Children
    from service.runtime.keys import Keys
    from service.web.chromium import Chromium, ChromiumError, find_chromium

    keys = Keys()
    ep = f"tcp/127.0.0.1:{free_port()}"
    py = sys.executable
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    common = ["--zenoh-mode", "client", "--zenoh-connect", ep]
    result: dict[str, Any] = {"size": opts.size, "hz": opts.hz, "window": opts.window,
                              "seconds": opts.seconds, "cpu": {}, "latency_ms": {}}  # fmt: skip
    stop = asyncio.Event()
    kids = Children()  # each measured process, stopped after its measurement or on any end
    async with Bus.open(BusConfig(mode="router", listen=(ep,), shared_memory=False)) as bus:
        pub = asyncio.create_task(
            _publish(bus, keys, size=opts.size, hz=opts.hz, window=opts.window, stop=stop)
        )
        runs: dict[str, list[str]] = {
            "peer: bare subscriber": [py, "-m", "service.cli.bench.live", "--subscribe", ep],
            "monitor (terminal)": [py, "-m", "service", "monitor", *common],
            "monitor --foxglove (no client)": [
                py, "-m", "service", "monitor", *common, "--foxglove",
                f"127.0.0.1:{free_port()}",
            ],
        }  # fmt: skip
        try:
            for name, cmd in runs.items():
                sys.stderr.write(f"bench live: {name} ...\n")
                proc = kids.start(name, cmd, env=env)
                try:
                    result["cpu"][name] = await _measure_cpu(proc, opts.seconds)
                finally:
                    kids.stop_one(name)
            name = "monitor --web + page"
            web_port = free_port()
            cmd = [py, "-m", "service", "monitor", *common, "--web", f"127.0.0.1:{web_port}"]
            proc = kids.start(name, cmd, env=env)
            try:
                await asyncio.sleep(2.0)
                url = f"http://127.0.0.1:{web_port}/"
                sys.stderr.write(f"bench live: {name} ...\n")
                if find_chromium() is None:
                    result["cpu"][name] = None
                    result["latency_ms"]["page drawn"] = _stats([])
                    result["no_chromium"] = True
                else:
                    try:
                        async with Chromium.launch() as browser:
                            await browser.goto(url)
                            await browser.wait_for("document.body.dataset.seq > 0", timeout_s=20)
                            await browser.evaluate("__travmap.latencies.length = 0")
                            cpu_task = asyncio.create_task(_measure_cpu(proc, opts.seconds))
                            await cpu_task
                            lat = await browser.evaluate("__travmap.latencies")
                            result["cpu"][name] = cpu_task.result()
                            result["latency_ms"]["page drawn"] = _stats(list(lat or []))
                    except ChromiumError as exc:
                        result["cpu"][name] = None
                        result["latency_ms"]["page drawn"] = _stats([])
                        result["chromium_error"] = str(exc)[:200]
                sys.stderr.write("bench live: peer: bare WebSocket client ...\n")
                ws_url = f"ws://127.0.0.1:{web_port}/ws"
                result["latency_ms"]["peer: websocket received"] = _stats(
                    await _ws_peer(ws_url, opts.seconds)
                )
            finally:
                kids.stop_one(name)
        finally:
            kids.stop()
            stop.set()
            await asyncio.gather(pub, return_exceptions=True)
    peer = result["cpu"]["peer: bare subscriber"]
    result["cpu_pct_of_2_cores"] = {
        k: None if v is None else 100.0 * v / 2 for k, v in result["cpu"].items()
    }
    result["added_pct_of_2_cores"] = {
        k: None if v is None else 100.0 * (v - peer) / 2
        for k, v in result["cpu"].items() if not k.startswith("peer")
    }  # fmt: skip
    page = result["latency_ms"]["page drawn"]
    result["targets"] = {
        "page_p99_le_200ms": None if page["p99"] is None else page["p99"] <= 200.0,
        "monitor_le_5pct_of_2_cores": result["cpu_pct_of_2_cores"]["monitor (terminal)"] <= 5.0,
    }
    return result


def run(opts: argparse.Namespace) -> dict[str, Any]:
    if opts.size < 1 or opts.hz <= 0 or opts.seconds <= 0 or opts.window < 0:
        msg = "--size, --hz and --seconds must be > 0 and --window >= 0"
        raise ValueError(msg)
    from service.runtime.children import cancel_on_sigterm

    async def main() -> dict[str, Any]:
        with cancel_on_sigterm():  # SIGTERM stops the measured processes as Ctrl-C does
            return await _run(opts)

    return asyncio.run(main())


def format_table(r: dict[str, Any]) -> str:
    def pct(v: float | None) -> str:
        return "-" if v is None else f"{v:.2f}"

    rows = [
        (name, pct(None if v is None else 100.0 * v), pct(r["cpu_pct_of_2_cores"][name]),
         pct(r["added_pct_of_2_cores"].get(name)))
        for name, v in r["cpu"].items()
    ]  # fmt: skip
    lat = [
        (name, str(s["n"]), pct(s["p50"]), pct(s["p99"]), pct(s["max"]))
        for name, s in r["latency_ms"].items()
    ]
    win = "whole grid" if r["window"] == 0 else f"{r['window']}x{r['window']} window"
    head = f"{r['size']}x{r['size']} grid at {r['hz']:g} Hz ({win}), {r['seconds']:g} s each"
    return "\n".join([
        head, "",
        table(rows, header=("CPU", "% of 1 core", "% of 2 cores", "added vs peer")), "",
        table(lat, header=("publication ->", "n", "p50 ms", "p99 ms", "max ms")), "",
        f"targets: {r['targets']}",
    ])  # fmt: skip


async def _subscribe(ep: str) -> None:
    """The peer: receive the four map streams (full grids and windows) and health,
    keep only the byte counts."""
    from service.runtime.bus import Bus, BusConfig
    from service.runtime.keys import Keys

    keys = Keys()
    n = 0
    async with Bus.open(BusConfig(mode="client", connect=(ep,), shared_memory=False)) as bus:
        subs = [bus.subscribe(Keys.stream(f"{keys.root}/map/{t}"), maxsize=64)
                for t in ("traversability", "slope", "friction", "confidence")]  # fmt: skip
        subs.append(bus.subscribe(keys.health_all, maxsize=4))

        async def drain(sub: Any) -> None:
            nonlocal n
            async for s in sub:
                n += len(s.payload)

        await asyncio.gather(*(drain(s) for s in subs))


if __name__ == "__main__":
    from service.runtime.children import watch_parent

    watch_parent()  # started by `travmap bench live`: end when it ends
    if len(sys.argv) == 3 and sys.argv[1] == "--subscribe":
        with contextlib.suppress(KeyboardInterrupt):
            asyncio.run(_subscribe(sys.argv[2]))
