"""Fault drills: real processes and real Zenoh on loopback, the map must keep updating.

* The VLM is down, slow (30 s), in a 429 storm, or answers garbage: the
  simulated robot drives on (real sensor streams, real HTTP VLM simulator
  with its fault plan) and the service keeps integrating scans and
  segmenting frames with the cached frictions.
* The router process is killed (SIGKILL) and restarted: clients reconnect and
  grids flow again within 5 s of its return. That is the bound zenoh's
  clients guarantee: they retry a lost router after 1 s, then 2 s, then every
  4 s (``connect/retry`` defaults ``period_init_ms: 1000``,
  ``period_max_ms: 4000``, ``period_increase_factor: 2``), so a router back
  just after an attempt waits up to 4 s plus the handshake; 0.2-1.4 s measured.
* The edge is cut off from the cloud (the cloud router dies): the edge
  service keeps publishing grids to the edge's subscribers at the LiDAR's
  10 Hz (one traversability update per scan), and keeps integrating scans.

Clock jumps and out-of-order stamps are drilled in ``test_faults.py``; a
segmentation worker killed mid-request in the worker-pool tests.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import signal
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from schemas.codec import encode
from schemas.messages import PointCloud, Transform
from service.cli.serve import vlm_client
from service.friction_cache import FrictionCache
from service.perception import PoolSegmenter as ZenohSegmenter
from service.pipelines import Orchestrator
from service.runtime.bus import Bus, BusConfig
from service.runtime.config import ServiceConfig
from service.runtime.keys import Keys
from service.sim_node import run_sim_node
from tests.conftest import free_tcp_port
from workers.perception.fake import ScriptedRecognizer, ScriptedSegmenter
from workers.perception.protocols import MaterialAnswer, MaterialGuess
from workers.sim.scene import Scene, parse_scene
from workers.sim.sensors import CameraConfig, LidarConfig
from workers.sim.vlm_server import FaultPlan

SCENE: dict[str, Any] = {
    "name": "drill",
    "resolution": 0.25,
    "bounds": [[-1.0, -3.0], [11.0, 5.0]],
    "ground": {"material": "concrete"},
    "materials": {
        "concrete": {"friction": 0.75, "color": [128, 128, 128], "aliases": ["grey concrete"]},
        "snow": {"friction": 0.20, "color": [240, 244, 250], "aliases": ["white snow"]},
    },
    "ramps": [
        {"center": [5.0, 2.0], "length": 3.0, "width": 1.5, "yaw_deg": 0.0, "slope_deg": 16.15,
         "material": "snow"},
    ],
    "trajectory": {"speed": 0.5, "sensor_height": 0.8, "waypoints": [[0.0, 0.0], [9.0, 0.0]]},
}  # fmt: skip
CAMERA = CameraConfig(width=212, height=120, fx=107.0, fy=107.0, pitch_deg=25.0)
LIDAR = LidarConfig(beams=32, columns=256)


def _scene() -> Scene:
    return parse_scene(json.loads(json.dumps(SCENE)))


class Trace:
    """The service's counters sampled over time; ``reached`` is set once ``until`` holds."""

    def __init__(
        self, orch: Orchestrator, until: Callable[[Trace], bool] = lambda t: False
    ) -> None:
        self.orch = orch
        self.until = until
        self.reached = asyncio.Event()
        self.samples: list[dict[str, int]] = []

    async def run(self) -> None:
        while True:
            self.samples.append(dict(self.orch.stats))
            if self.until(self):
                self.reached.set()
            await asyncio.sleep(0.1)

    def first(self, key: str, at_least: int) -> int:
        """Index of the first sample with ``key >= at_least`` (or -1)."""
        return next((i for i, s in enumerate(self.samples) if s[key] >= at_least), -1)

    def grew(self, key: str, since: int) -> int:
        return self.samples[-1][key] - self.samples[since][key]


#: What each VLM drill must see once the VLM has started failing: geometry at the
#: LiDAR's rate (scans, traversability updates) and frames segmented with the cached
#: frictions. The drive ends as soon as the counters have all grown this much, or at
#: the end of its path (18 s of sim time, 9 s at rate 2), whichever is first.
DRILL_GROWTH = {"scans": 20, "trav_updates": 10, "frames_segmented": 5}


def _drill_start(trace: Trace, fault: str) -> int:
    """The sample of the first failing request: the second one; every one when down."""
    return trace.first("vlm_requests", 1 if fault == "down" else 2)


def _drill_done(trace: Trace, fault: str) -> bool:
    """The drill has seen what it asserts: a failure, then the growth of DRILL_GROWTH."""
    if not trace.samples or trace.samples[-1]["vlm_failures"] < 1:
        return False
    start = _drill_start(trace, fault)
    return start >= 0 and all(trace.grew(k, start) >= n for k, n in DRILL_GROWTH.items())


@pytest.mark.timeout(120)
@pytest.mark.parametrize("fault", ["down", "slow", "429 storm", "garbage"])
async def test_the_map_keeps_updating_whatever_the_vlm_does(fault: str, tmp_path: Path) -> None:
    port, vport = free_tcp_port(), free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys(robot="drill")
    vlm_cfg: dict[str, Any] = {
        "base_url": f"http://127.0.0.1:{vport}/v1", "min_interval_s": 0.2, "stale_s": 1.0,
        "timeout_s": 2.0, "timeout_min_s": 2.0, "timeout_max_s": 2.0, "max_retries": 1,
    }  # fmt: skip
    cache_cfg: dict[str, Any] = {}
    plan = None
    if fault == "down":
        # Nothing listens there: a robot rebooted with its cloud down, starting from
        # the friction cache it saved before.
        vlm_cfg["base_url"] = f"http://127.0.0.1:{free_tcp_port()}/v1"
        path = tmp_path / "friction.json"
        cache = FrictionCache()
        cache.update(
            MaterialAnswer(
                materials=(MaterialGuess(name="grey concrete", mu=0.75, confidence=0.9),
                           MaterialGuess(name="white snow", mu=0.2, confidence=0.9)),
                latency_s=3.0, model="earlier",
            ),
            time.time() - 3600,
        )  # fmt: skip
        cache.save(path)
        cache_cfg["path"] = str(path)
    else:
        kind = {"slow": "timeout", "429 storm": "429", "garbage": "malformed"}[fault]
        # The first answer fills the cache; every later request fails this way.
        plan = FaultPlan(script=("ok",), probabilities={kind: 1.0}, hang_s=30.0,
                         retry_after_s=0.2)  # fmt: skip
    cfg = ServiceConfig().replace(vlm=vlm_cfg, cache=cache_cfg)
    from service.friction_cache import cache_from_config

    async with Bus.open(BusConfig(listen=(ep,), shared_memory=False)) as sbus:
        vlm = vlm_client(cfg)
        seg = ZenohSegmenter(sbus, keys, timeout_s=2.0)
        orch = Orchestrator(
            cfg, sbus, keys, vlm, seg, cache=cache_from_config(cfg, now_s=time.time())
        )
        stop = asyncio.Event()
        service = asyncio.create_task(orch.run(stop))
        # The robot stops once the drill has seen what it asserts (a wait on the
        # condition, not on the whole path); the assertions below are checked as before.
        trace = Trace(orch, until=lambda t: _drill_done(t, fault))
        tracer = asyncio.create_task(trace.run())
        await run_sim_node(
            _scene(), BusConfig(connect=(ep,), shared_memory=False), robot="drill", rate=2.0,
            vlm_port=vport, vlm_latency_s=(0.2, 0.2), seg_latency_s=0.05, camera=CAMERA,
            lidar=LIDAR, vlm_faults=plan, stop=trace.reached,
        )  # fmt: skip
        await asyncio.sleep(0.3)
        tracer.cancel()
        stop.set()
        await asyncio.gather(tracer, return_exceptions=True)
        await service  # raises if a task failed
        await vlm.aclose()
    # From the first failing request on (the second one; every one when down) ...
    start = _drill_start(trace, fault)
    assert start >= 0, trace.samples[-1]
    assert trace.samples[-1]["vlm_failures"] >= 1, trace.samples[-1]
    # ... geometry goes on at the LiDAR's rate and frames are segmented with the
    # cached frictions.
    for key, n in DRILL_GROWTH.items():
        assert trace.grew(key, start) >= n, (key, trace.samples[-1])


# --- routers ---------------------------------------------------------------------------


@contextlib.contextmanager
def router(port: int, *connect: int) -> Iterator[subprocess.Popen[str]]:
    """``travmap router`` on ``port`` (dialling the routers on ``connect``)."""
    args = [sys.executable, "-m", "service", "router", "--listen", f"tcp/127.0.0.1:{port}"]
    for c in connect:
        args += ["--connect", f"tcp/127.0.0.1:{c}"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "listening on" in line, line
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        proc.wait(10)


def _client(port: int) -> BusConfig:
    return BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",), shared_memory=False)


def _flat_scan(k: int) -> np.ndarray:
    rng = np.random.default_rng(k)
    xy = rng.uniform(-4, 4, (3000, 2))
    return np.column_stack([xy, np.full(3000, -1.0)]).astype(np.float32)


async def _robot(bus: Bus, keys: Keys) -> None:
    """A robot standing still: pose and a scan at 10 Hz, stamps increasing."""
    tf = bus.publisher(keys.tf, congestion="drop")
    lidar = bus.publisher(keys.lidar, congestion="drop")
    k = 0
    while True:
        stamp = time.time_ns()
        tf.put(encode(Transform(stamp_ns=stamp, parent="map", child="lidar", matrix=np.eye(4))))
        lidar.put(encode(PointCloud(stamp_ns=stamp, frame="lidar", xyz=_flat_scan(k), fields={})))
        k += 1
        await asyncio.sleep(0.1)


@contextlib.asynccontextmanager
async def _service(bus: Bus, keys: Keys) -> AsyncIterator[Orchestrator]:
    cfg = ServiceConfig().replace(service={"pose_wait_s": 0.2})
    orch = Orchestrator(cfg, bus, keys, ScriptedRecognizer([]), ScriptedSegmenter({}))
    stop = asyncio.Event()
    task = asyncio.create_task(orch.run(stop))
    try:
        yield orch
    finally:
        stop.set()
        await task


class Arrivals:
    """Monotonic arrival times of the grids a subscriber received."""

    def __init__(self) -> None:
        self.times: list[float] = []

    async def run(self, sub: Any) -> None:
        async for _ in sub:
            self.times.append(time.monotonic())

    def after(self, t: float) -> float | None:
        return next((a for a in self.times if a > t), None)


@pytest.mark.timeout(90)
async def test_clients_reconnect_within_5_s_when_the_router_restarts() -> None:
    port = free_tcp_port()
    keys = Keys(robot="drill")
    grids = Arrivals()
    with router(port) as r:
        async with (
            Bus.open(_client(port)) as sbus,
            Bus.open(_client(port)) as rbus,
            Bus.open(_client(port)) as mbus,
            _service(sbus, keys) as orch,
        ):
            watch = asyncio.create_task(
                grids.run(mbus.subscribe(Keys.stream(keys.map_traversability)))
            )
            robot = asyncio.create_task(_robot(rbus, keys))
            deadline = time.monotonic() + 30
            while len(grids.times) < 5:
                assert time.monotonic() < deadline, dict(orch.stats)
                await asyncio.sleep(0.1)
            r.send_signal(signal.SIGKILL)
            r.wait(10)
            await asyncio.sleep(1.0)  # a second without a router
            with router(port):
                up = time.monotonic()
                deadline = up + 10
                while time.monotonic() < deadline:
                    if grids.after(up) is not None:
                        break
                    await asyncio.sleep(0.05)
                resumed = grids.after(up)
                assert resumed is not None, "no grid after the router came back"
                assert resumed - up <= 5.0, f"grids resumed {resumed - up:.2f} s after the restart"
                logging.getLogger(__name__).info(
                    "grids resumed %.2f s after the restart", resumed - up
                )
                robot.cancel()
                watch.cancel()
                await asyncio.gather(robot, watch, return_exceptions=True)


@pytest.mark.timeout(90)
async def test_the_edge_keeps_publishing_when_the_cloud_is_cut_off() -> None:
    edge_port, cloud_port = free_tcp_port(), free_tcp_port()
    keys = Keys(robot="drill")
    at_edge = Arrivals()
    with router(edge_port):
        cloud = router(cloud_port, edge_port)
        c = cloud.__enter__()
        try:
            async with (
                Bus.open(_client(edge_port)) as sbus,
                Bus.open(_client(edge_port)) as rbus,
                Bus.open(_client(edge_port)) as mbus,
                Bus.open(_client(cloud_port)) as cloud_monitor,
                _service(sbus, keys) as orch,
            ):
                at_cloud = Arrivals()
                tasks = [
                    asyncio.create_task(
                        at_edge.run(mbus.subscribe(Keys.stream(keys.map_traversability)))
                    ),
                    asyncio.create_task(
                        at_cloud.run(cloud_monitor.subscribe(Keys.stream(keys.map_traversability)))
                    ),
                    asyncio.create_task(_robot(rbus, keys)),
                ]
                deadline = time.monotonic() + 30
                while len(at_cloud.times) < 3:  # the link works: grids reach the cloud
                    assert time.monotonic() < deadline, dict(orch.stats)
                    await asyncio.sleep(0.1)
                c.send_signal(signal.SIGKILL)  # the uplink is gone
                c.wait(10)
                cut = time.monotonic()
                scans_at_cut = orch.stats["scans"]
                await asyncio.sleep(3.0)  # the observation window itself, not a wait
                after = [t for t in at_edge.times if t > cut]
                scans = orch.stats["scans"] - scans_at_cut
                gaps = np.diff([cut, *after])
                logging.getLogger(__name__).info(
                    "edge: %d grids and %d scans in 3 s after the cut, longest gap %.2f s",
                    len(after), scans, gaps.max() if len(gaps) else math.inf,
                )  # fmt: skip
                # "Every 0.1 s": 30 grids in 3 s at the robot's 10 Hz; 80 % of them, and
                # no gap longer than four periods (measured: 31 grids, longest 0.17 s).
                assert len(after) >= 24, f"{len(after)} grids at the edge in 3 s after the cut"
                assert float(np.median(gaps)) <= 0.15, f"median gap {np.median(gaps):.2f} s"
                assert float(gaps.max()) <= 0.4, f"longest gap {gaps.max():.2f} s"
                # ... because the service goes on integrating the robot's scans.
                assert scans >= 24, f"{scans} scans integrated in 3 s after the cut"
                for t in tasks:
                    t.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
        finally:
            cloud.__exit__(None, None, None)
