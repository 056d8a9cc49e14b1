"""``travmap soak``: the service under a long loop of the simulated arena, measured.

Starts, on loopback only (as ``travmap demo`` does):

1. a Zenoh router, in this process, which also samples the service's health;
2. ``travmap serve`` in its own process: the thing under test;
3. the simulated robot (``python -m service.sim_node --loops N``) replaying the
   arena at ``--rate`` times real time, from the same stamps at every loop, so
   the service's clock jumps back at each new loop (a bag loop, a simulator
   restart: ``service/runtime/clock_jump.py``), until the time is up.

Every ``--sample-s`` seconds it records the service process's RSS
(``/proc/<pid>/status`` VmRSS), and from the service's newest health message
the received/dropped counters per subscribed stream, the queue depths, the
event-loop lag, the scan-to-grid latency percentiles and the clock jumps.
It runs ``--minutes`` of wall-clock time and at least into a second loop
(so the clock jumps at least once), then stops the robot, whose last status
carries what it published, and reads the service's last counters. SIGINT or
SIGTERM end it early, with a report.

Targets (exit status 0 when all are met, 1 when not, 2 on bad arguments):

* after the warm-up, the service's RSS grows by at most 10 %;
* no LiDAR scan is dropped: every scan the robot published reached the
  service (``bus_<lidar>:received``) and none was pushed out of its queue
  (``bus_<lidar>:dropped`` = 0); scans that add no cell or find no pose are
  counted apart (``scans_empty``, ``no_pose``);
* the clock jumped back (and the service said so) at each new loop;
* camera frames dropped by design (only the newest is segmented) are counted
  (``bus_<color>:dropped``, ``frames_skipped``).

Writes ``soak.json`` and ``soak.png`` (RSS, latency and loop lag against time)
to ``--out``, the logs of both processes beside them.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["SoakOptions", "add_parser", "evaluate", "main", "read_rss_mib", "run_soak"]

#: RSS may grow this much after the warm-up, percent.
RSS_GROWTH_MAX_PCT = 10.0


@dataclass(frozen=True, kw_only=True)
class SoakOptions:
    """What to run. ``minutes``/``warmup_min``: wall-clock minutes; ``sample_s``: s."""

    minutes: float = 10.0
    rate: float = 2.0
    scene: str | None = None
    sample_s: float = 5.0
    warmup_min: float | None = None  # default: a fifth of the run, at most 2 min
    out: Path = Path("out/soak")
    small_sensors: bool = False
    seed: int = 0
    robot: str = "robot"
    progress: bool = True
    extra_env: dict[str, str] = field(default_factory=dict)

    def warmup_s(self) -> float:
        if self.warmup_min is not None:
            return self.warmup_min * 60.0
        return min(120.0, self.minutes * 60.0 / 5.0)


def read_rss_mib(pid: int) -> float | None:
    """Resident set size of process ``pid`` in MiB (``VmRSS``), None if it is gone."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0  # kB -> MiB
    except (OSError, ValueError):
        return None
    return None


@dataclass
class _Latest:
    """The newest health of the service and status of the robot, decoded."""

    counters: dict[str, int] = field(default_factory=dict)
    gauges: dict[str, float] = field(default_factory=dict)
    status: str = ""
    health_msgs: int = 0
    sim_counters: dict[str, int] = field(default_factory=dict)
    sim_gauges: dict[str, float] = field(default_factory=dict)
    sim_done: bool = False


async def _listen(bus: Any, keys: Any, latest: _Latest, stop: asyncio.Event) -> None:
    from schemas.codec import decode
    from schemas.errors import SchemaError
    from schemas.messages import Health
    from service.sim_node import sim_status_key

    health_sub = bus.subscribe(keys.health("travmap"), maxsize=4)
    status_sub = bus.subscribe(sim_status_key(keys), maxsize=8)

    async def health() -> None:
        async for s in health_sub:
            with contextlib.suppress(SchemaError):
                h = decode(s.payload, Health)
                latest.counters = dict(h.counters)
                latest.gauges = dict(h.gauges)
                latest.status = h.status
                latest.health_msgs += 1

    async def status() -> None:
        async for s in status_sub:
            with contextlib.suppress(SchemaError):
                h = decode(s.payload, Health)
                latest.sim_counters = dict(h.counters)
                latest.sim_gauges = dict(h.gauges)
                if h.gauges.get("done", 0.0) > 0:
                    latest.sim_done = True

    tasks = [asyncio.create_task(health()), asyncio.create_task(status())]
    await stop.wait()
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


def _stream(key: str, root: str) -> str:
    return key.removeprefix(root + "/")


def _sample(t_s: float, rss: float | None, latest: _Latest, root: str) -> dict[str, Any]:
    """One row of the time series, from the newest health (stream names without the root)."""
    c, g = latest.counters, latest.gauges
    streams: dict[str, dict[str, int]] = {}
    for name, value in c.items():
        if name.startswith("bus_") and name.endswith((":received", ":dropped")):
            key, counter = name.removeprefix("bus_").rsplit(":", 1)
            streams.setdefault(_stream(key, root), {})[counter] = value
    queues = {
        _stream(k.removeprefix("queue_"), root): int(v)
        for k, v in g.items()
        if k.startswith("queue_")
    }
    return {
        "t_s": round(t_s, 2),
        "rss_mib": None if rss is None else round(rss, 2),
        "loop": int(latest.sim_gauges.get("loop", 0.0)),
        "sim_t": round(latest.sim_gauges.get("t", 0.0), 2),
        "status": latest.status,
        "scans": c.get("scans", 0),
        "clock_jumps": c.get("clock_jumps", 0),
        "loop_lag_ms_p99": g.get("loop_lag_p99_ms"),
        "loop_lag_ms_max": g.get("loop_lag_max_ms"),
        "latency_ms_p50": g.get("scan_to_grid_ms_p50"),
        "latency_ms_p99": g.get("scan_to_grid_ms_p99"),
        "streams": streams,
        "queues": queues,
    }


def _progress(row: dict[str, Any], total_s: float) -> None:
    lat = row["latency_ms_p99"]
    lag = row["loop_lag_ms_p99"]
    lidar: dict[str, int] = next(
        (v for k, v in row["streams"].items() if k.endswith("sensors/lidar")), {}
    )
    sys.stderr.write(
        f"soak {row['t_s']:6.0f}/{total_s:.0f} s  loop {row['loop'] + 1} at {row['sim_t']:5.1f} s  "
        f"rss {row['rss_mib'] or 0:7.1f} MiB  scans {row['scans']}  "
        f"lidar dropped {lidar.get('dropped', 0)}  jumps {row['clock_jumps']}  "
        f"p99 {'-' if lat is None else f'{lat:.0f}'} ms  "
        f"lag p99 {'-' if lag is None else f'{lag:.0f}'} ms  {row['status']}\n"
    )
    sys.stderr.flush()


def _pick(rows: list[dict[str, Any]], key: str) -> list[float]:
    return [float(r[key]) for r in rows if r.get(key) is not None]


def evaluate(
    rows: list[dict[str, Any]],
    final: _Latest,
    *,
    warmup_s: float,
    loops: int,
    keys: Any,
) -> dict[str, Any]:
    """The summary and the targets, from the samples and the last health/status."""
    root = keys.root
    after = [r for r in rows if r["t_s"] >= warmup_s and r["rss_mib"] is not None]
    rss_all = _pick(rows, "rss_mib")
    rss_start = rss_all[0] if rss_all else None
    rss_warm = float(after[0]["rss_mib"]) if after else None
    rss_end = rss_all[-1] if rss_all else None
    growth = None
    peak_growth = None
    if rss_warm and rss_end is not None:
        growth = (rss_end - rss_warm) / rss_warm * 100.0
        peak_growth = (max(_pick(after, "rss_mib")) - rss_warm) / rss_warm * 100.0
    last = rows[-1] if rows else {"streams": {}, "queues": {}}
    streams = last["streams"]
    lidar = streams.get(_stream(keys.lidar, root), {})
    color = streams.get(_stream(keys.camera_color, root), {})
    depth = streams.get(_stream(keys.camera_depth, root), {})
    c = final.counters
    published = int(final.sim_counters.get("scans", 0))
    frames = int(final.sim_counters.get("frames", 0))
    received = int(lidar.get("received", 0))
    jumps = int(c.get("clock_jumps", 0))
    queue_max: dict[str, int] = {}
    for r in rows:
        for k, v in r["queues"].items():
            queue_max[k] = max(queue_max.get(k, 0), v)

    def pct(values: list[float], q: float) -> float | None:
        return float(np.percentile(values, q)) if values else None

    lag99 = _pick(rows, "loop_lag_ms_p99")
    lat50 = _pick(rows, "latency_ms_p50")
    lat99 = _pick(rows, "latency_ms_p99")
    targets = {
        "rss_growth_ok": growth is not None and growth <= RSS_GROWTH_MAX_PCT,
        # Every scan reached the service and none left its queue unread.
        "lidar_no_drop": published > 0 and received == published and lidar.get("dropped") == 0,
        # At least one jump per new loop (the pose buffer's; camera and grid stamp add theirs).
        "clock_jump_each_loop": loops >= 2 and jumps >= loops - 1,
        # Camera drops are by design (only the newest frame is used), but counted: the
        # service reports them per stream (frames_unseen: lost before it, reported apart).
        "camera_drops_counted": "dropped" in color and "dropped" in depth,
    }
    return {
        "loops": loops,  # started, the last one maybe cut short
        "loops_done": int(final.sim_counters.get("loops", 0)),  # played to the end
        "warmup_s": warmup_s,
        "samples": len(rows),
        "rss_mib_start": rss_start,
        "rss_mib_after_warmup": rss_warm,
        "rss_mib_end": rss_end,
        "rss_mib_peak": max(rss_all) if rss_all else None,
        "rss_growth_pct": growth,
        "rss_peak_growth_pct": peak_growth,
        "rss_growth_max_pct": RSS_GROWTH_MAX_PCT,
        "scans_published": published,
        "scans_received": received,
        "scans_dropped": lidar.get("dropped"),
        "scans_integrated": int(c.get("scans", 0)),
        "scans_empty": int(c.get("scans_empty", 0)),
        "no_pose": int(c.get("no_pose", 0)),
        "frames_published": frames,
        "frames_received": int(color.get("received", 0)),
        # Sent but never seen by the service (the camera publishers drop under congestion).
        "frames_unseen": frames - int(color.get("received", 0)),
        "frames_dropped_queue": int(color.get("dropped", 0)),
        "depth_dropped_queue": int(depth.get("dropped", 0)),
        "frames_skipped": int(c.get("frames_skipped", 0)),
        "frames_segmented": int(c.get("frames_segmented", 0)),
        "sim_late_events": int(final.sim_counters.get("late", 0)),
        "sim_s_played": final.sim_counters.get("sim_ms", 0) / 1e3,
        "clock_jumps": jumps,
        "drops": {k: v.get("dropped", 0) for k, v in sorted(streams.items())},
        "received": {k: v.get("received", 0) for k, v in sorted(streams.items())},
        "queue_depth_max": dict(sorted(queue_max.items())),
        "loop_lag_ms_p99": max(lag99) if lag99 else None,  # the worst window's p99
        "loop_lag_ms_p99_median": pct(lag99, 50),
        "latency_ms_p50": pct(lat50, 50),  # median over samples of the service's window p50
        "latency_ms_p99": max(lat99) if lat99 else None,  # the worst window's p99
        "latency_ms_p99_final": lat99[-1] if lat99 else None,
        "bad_messages": int(c.get("bad_messages", 0)),
        "errors": int(c.get("errors", 0)),
        "targets": targets,
        "ok": all(targets.values()),
    }


def write_chart(path: Path, rows: list[dict[str, Any]], warmup_s: float) -> None:
    """RSS (MiB), latency p50/p99 and loop-lag p99 (ms) against time (s), as a PNG."""
    import cv2

    from service import render

    def plot(
        series: list[tuple[str, list[tuple[float, float]], tuple[int, int, int]]], title: str
    ) -> npt.NDArray[np.uint8]:
        # The legend goes in the header, above the plot, where no line can hide it.
        w, left, bottom = 720, 70, 26
        top = 28 + 16 * len(series)
        h = 194 + top
        img = np.full((h, w, 3), 255, np.uint8)
        pts = [p for _, s, _ in series for p in s]
        cv2.putText(img, title, (left, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
        if not pts:
            return img
        t_max = max(1.0, *(p[0] for p in pts))
        v_max = max(p[1] for p in pts)
        v_min = min(0.0, *(p[1] for p in pts))
        v_max = v_max * 1.1 if v_max > v_min else v_min + 1.0

        def xy(t: float, v: float) -> tuple[int, int]:
            x = left + int((w - left - 10) * t / t_max)
            y = top + int((h - top - bottom) * (1.0 - (v - v_min) / (v_max - v_min)))
            return x, y

        cv2.rectangle(img, xy(0, v_max), xy(t_max, v_min), (180, 180, 180), 1)
        for frac in (0.0, 0.5, 1.0):
            v = v_min + frac * (v_max - v_min)
            _, y = xy(0, v)
            cv2.putText(img, f"{v:.0f}", (4, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        cv2.putText(
            img, f"{t_max:.0f} s", (w - 60, h - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1
        )
        if 0 < warmup_s < t_max:
            x0, y0 = xy(warmup_s, v_max)
            cv2.line(img, (x0, y0), xy(warmup_s, v_min), (200, 200, 255), 1)
            cv2.putText(
                img, "warm-up", (x0 + 4, y0 + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (120, 120, 200), 1
            )
        for i, (name, s, colour) in enumerate(series):
            if len(s) > 1:
                poly = np.array([xy(t, v) for t, v in s], np.int32)
                cv2.polylines(img, [poly], False, colour, 2)
            y = 22 + 16 * (i + 1)
            cv2.line(img, (left, y - 4), (left + 24, y - 4), colour, 2)
            cv2.putText(img, name, (left + 30, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1)
        return img

    def series(key: str) -> list[tuple[float, float]]:
        return [(float(r["t_s"]), float(r[key])) for r in rows if r.get(key) is not None]

    rss = plot([("RSS MiB", series("rss_mib"), (30, 90, 200))], "service RSS (MiB) vs time")
    lat = plot(
        [
            ("latency p50 ms", series("latency_ms_p50"), (40, 160, 40)),
            ("latency p99 ms", series("latency_ms_p99"), (200, 60, 40)),
            ("loop lag p99 ms", series("loop_lag_ms_p99"), (120, 60, 160)),
        ],
        "scan-to-grid latency and event-loop lag (ms) vs time",
    )
    render.write_png(path, render.stack([rss, lat]))


async def run_soak(opts: SoakOptions) -> dict[str, Any]:
    """Run the soak; the report (summary, targets, time series). RuntimeError on a crash."""
    from service.cli.demo import free_port
    from service.runtime.bus import Bus, BusConfig
    from service.runtime.children import Children
    from service.runtime.keys import Keys
    from service.sim_node import SMALL_CAMERA, SMALL_LIDAR
    from workers.sim.scene import load_scene
    from workers.sim.simulator import Simulator

    scene = load_scene(opts.scene)
    sim = Simulator(
        scene,
        camera=SMALL_CAMERA if opts.small_sensors else None,
        lidar=SMALL_LIDAR if opts.small_sensors else None,
    )
    loop_wall_s = sim.duration_s / opts.rate
    warmup_s = opts.warmup_s()
    out = opts.out
    out.mkdir(parents=True, exist_ok=True)
    zport, vport = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    env = dict(os.environ, PYTHONUNBUFFERED="1", **opts.extra_env)
    py = sys.executable
    common = ["--zenoh-mode", "client", "--zenoh-connect", endpoint, "--robot", opts.robot]
    sim_cmd = [
        py, "-m", "service.sim_node", *common, "--vlm-port", str(vport), "--rate", str(opts.rate),
        "--seed", str(opts.seed), "--loops", "0", "--start-delay", "1.0",
        *(["--scene", opts.scene] if opts.scene else []),
        *(["--small-sensors"] if opts.small_sensors else []),
    ]  # fmt: skip
    svc_cmd = [py, "-m", "service", "serve", *common, "--vlm-url", f"http://127.0.0.1:{vport}/v1"]
    keys = Keys(robot=opts.robot)
    latest = _Latest()
    rows: list[dict[str, Any]] = []
    total_s = opts.minutes * 60.0
    if opts.progress:
        sys.stderr.write(
            f"travmap soak: {total_s / 60:g} min of {scene.name} in a loop ({sim.duration_s:.0f} s "
            f"at {opts.rate:g}x = {loop_wall_s:.0f} s a loop if the robot keeps up), warm-up "
            f"{warmup_s:.0f} s, a sample every {opts.sample_s:g} s\n"
        )
    interrupted = asyncio.Event()
    aloop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            aloop.add_signal_handler(sig, interrupted.set)

    def loops_started() -> int:
        return int(latest.sim_counters.get("loops_started", 0))

    async with Bus.open(BusConfig(mode="router", listen=(endpoint,))) as bus:
        stop = asyncio.Event()
        listener = asyncio.create_task(_listen(bus, keys, latest, stop))
        # Stopped in reverse order however the run ends; each child also ends by
        # itself if this process dies (service.runtime.children).
        kids = Children()
        try:
            svc = kids.start("service", svc_cmd, env=env, log_path=out / "service.log")
            deadline = time.monotonic() + 120.0
            while not latest.health_msgs:  # kernels warm (a fresh checkout compiles)
                kids.check()
                if time.monotonic() > deadline:
                    msg = f"the service did not come up in 120 s; see {out / 'service.log'}"
                    raise RuntimeError(msg)
                await asyncio.sleep(0.1)
            proc = kids.start("sim", sim_cmd, env=env, log_path=out / "sim.log")
            t0 = time.monotonic()
            next_sample = 0.0
            # Until the time is up and the clock has jumped back at least once.
            while not interrupted.is_set():
                now = time.monotonic() - t0
                if now >= next_sample:
                    row = _sample(now, read_rss_mib(svc.pid), latest, keys.root)
                    rows.append(row)
                    if opts.progress:
                        _progress(row, total_s)
                    next_sample += opts.sample_s
                if now >= total_s and loops_started() >= 2:
                    break
                kids.check()
                await asyncio.sleep(0.1)
            # Stop the robot: its last status has the counts of all it published.
            proc.send_signal(signal.SIGINT)
            wait_end = time.monotonic() + 15.0
            while not latest.sim_done and time.monotonic() < wait_end:  # noqa: ASYNC110
                await asyncio.sleep(0.1)
            if not latest.sim_done:
                msg = f"the sim sent no last status; see {out / 'sim.log'}"
                raise RuntimeError(msg)
            # The last scans' counters: two health periods after the robot is done.
            seen = latest.health_msgs
            wait_end = time.monotonic() + 10.0
            while latest.health_msgs < seen + 2 and time.monotonic() < wait_end:  # noqa: ASYNC110
                await asyncio.sleep(0.1)
            rows.append(_sample(time.monotonic() - t0, read_rss_mib(svc.pid), latest, keys.root))
            if opts.progress:
                _progress(rows[-1], total_s)
        finally:
            kids.stop()
            stop.set()
            await listener
            for sig in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(NotImplementedError, RuntimeError):
                    aloop.remove_signal_handler(sig)
    report = evaluate(rows, latest, warmup_s=warmup_s, loops=loops_started(), keys=keys)
    report.update(
        {
            "scene": scene.name,
            "rate": opts.rate,
            "minutes": opts.minutes,
            "wall_s": rows[-1]["t_s"] if rows else 0.0,
            "loop_wall_s": round(loop_wall_s, 2),
            "interrupted": interrupted.is_set(),
            # The robot renders every frame: on a loaded machine it plays slower than --rate.
            "rate_achieved": (
                report["sim_s_played"] / rows[-1]["t_s"] if rows and rows[-1]["t_s"] > 0 else None
            ),
            "small_sensors": opts.small_sensors,
        }
    )
    for k, v in list(report.items()):
        if isinstance(v, float):
            report[k] = round(v, 3) if math.isfinite(v) else None
    (out / "soak.json").write_text(json.dumps({**report, "series": rows}, indent=1) + "\n")
    write_chart(out / "soak.png", rows, warmup_s)
    return report


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = sub.add_parser(
        "soak",
        help="replay the arena in a loop against the service; RSS, drops, lag, latency",
        description=(
            "Run `travmap serve` against the simulated arena replayed in a loop at --rate times "
            "real time (the clock jumps back at every loop) and sample the service's RSS, drops "
            "and queue depth per stream, event-loop lag, scan-to-grid latency and clock jumps. "
            "Targets: RSS grows <= 10 % after the warm-up, no LiDAR scan dropped, the clock "
            "jump seen at every loop, camera drops counted. Exit 0 when met, 1 when not. "
            "Writes soak.json and soak.png to --out."
        ),
    )
    p.add_argument(
        "--minutes",
        type=float,
        default=10.0,
        metavar="M",
        help="wall-clock length, and at least into a second loop (default 10)",
    )
    p.add_argument("--rate", type=float, default=2.0, help="playback speed (default 2)")
    p.add_argument("--scene", metavar="FILE", help="scene file (default: the shipped paper-arena)")
    p.add_argument(
        "--sample-s", type=float, default=5.0, metavar="S", help="sample every S s (default 5)"
    )
    p.add_argument(
        "--warmup-min",
        type=float,
        default=None,
        metavar="W",
        help="minutes before the RSS baseline is taken (default a fifth of the run, <= 2)",
    )
    p.add_argument("--out", type=Path, default=Path("out/soak"), help="output folder")
    p.add_argument(
        "--small-sensors",
        action="store_true",
        help="a 212x120 camera and a 32x256 LiDAR (a quick soak)",
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    p.add_argument(
        "--json", action="store_true", help="print the report JSON as the last stdout line"
    )
    p.set_defaults(func=main)
    return p


def _table(r: dict[str, Any]) -> str:
    def f(v: Any) -> str:
        return "-" if v is None else str(v)

    rows = [
        ("scene / rate", f"{r['scene']} / {r['rate']}x"),
        ("loops started (played out)", f"{r['loops']} ({r['loops_done']})"),
        ("wall s", r["wall_s"]),
        ("rate achieved", r["rate_achieved"]),
        ("RSS MiB start", r["rss_mib_start"]),
        ("RSS MiB after warm-up", r["rss_mib_after_warmup"]),
        ("RSS MiB end / peak", f"{f(r['rss_mib_end'])} / {f(r['rss_mib_peak'])}"),
        ("RSS growth %", f"{f(r['rss_growth_pct'])} (peak {f(r['rss_peak_growth_pct'])})"),
        ("LiDAR published/received", f"{r['scans_published']} / {r['scans_received']}"),
        ("LiDAR dropped", r["scans_dropped"]),
        (
            "LiDAR integrated/empty",
            f"{r['scans_integrated']} / {r['scans_empty']} (no_pose {r['no_pose']})",
        ),
        ("camera published/recv", f"{r['frames_published']} / {r['frames_received']}"),
        (
            "camera dropped (queue)",
            f"{r['frames_dropped_queue']} colour, {r['depth_dropped_queue']} depth",
        ),
        ("camera skipped/segmented", f"{r['frames_skipped']} / {r['frames_segmented']}"),
        ("clock jumps", r["clock_jumps"]),
        ("loop lag p99 ms (worst)", r["loop_lag_ms_p99"]),
        ("latency p50 ms", r["latency_ms_p50"]),
        ("latency p99 ms (worst)", r["latency_ms_p99"]),
    ]
    lines = [f"  {k:<26} {f(v)}" for k, v in rows]
    lines.append("  drops per stream:")
    lines += [f"    {k:<32} {v}" for k, v in r["drops"].items()]
    lines.append("  queue depth max:")
    lines += [f"    {k:<32} {v}" for k, v in r["queue_depth_max"].items()]
    lines.append("  targets:")
    lines += [f"    {k:<32} {'met' if v else 'NOT MET'}" for k, v in r["targets"].items()]
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    def bad(msg: str) -> int:
        print(f"travmap soak: {msg}", file=sys.stderr)
        return 2

    if not (math.isfinite(args.minutes) and args.minutes > 0):
        return bad(f"--minutes must be > 0, got {args.minutes}")
    if not (math.isfinite(args.rate) and args.rate > 0):
        return bad(f"--rate must be > 0, got {args.rate}")
    if not (math.isfinite(args.sample_s) and args.sample_s > 0):
        return bad(f"--sample-s must be > 0, got {args.sample_s}")
    if args.warmup_min is not None and not 0 <= args.warmup_min < args.minutes:
        return bad(f"--warmup-min must be >= 0 and < --minutes, got {args.warmup_min}")
    if args.scene:
        from workers.sim.scene import load_scene

        try:
            load_scene(args.scene)
        except (OSError, ValueError) as exc:
            return bad(str(exc))
    opts = SoakOptions(
        minutes=args.minutes, rate=args.rate, scene=args.scene, sample_s=args.sample_s,
        warmup_min=args.warmup_min, out=args.out, small_sensors=args.small_sensors,
        seed=args.seed,
    )  # fmt: skip
    try:
        report = asyncio.run(run_soak(opts))
    except RuntimeError as exc:
        print(f"travmap soak: {exc}", file=sys.stderr)
        return 1
    print(f"travmap soak: results in {opts.out}/ (soak.json, soak.png)")
    print(_table(report))
    if args.json:
        print(json.dumps(report))
    return 0 if report["ok"] else 1
