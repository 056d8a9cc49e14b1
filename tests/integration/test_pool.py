"""The perception pool with real worker processes on real Zenoh (loopback).

Each worker is ``python -m service worker segment --backend sim`` in its own
process; this test process serves the simulator's ``sim/labels`` (label
images of registered frames) and runs the pool client, as the service would.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from schemas.codec import decode
from schemas.messages import Health
from service.perception.backends import serve_sim_labels
from service.perception.client import PoolSegmenter, pool_report
from service.runtime.bus import Bus, BusConfig
from service.runtime.keys import Keys
from tests.conftest import eventually, free_tcp_port
from workers.perception.errors import SegmenterError
from workers.sim.frames import FrameRegistry

SCENE = {
    "name": "pool-test",
    "resolution": 0.25,
    "bounds": [[-1.0, -3.0], [11.0, 5.0]],
    "ground": {"material": "concrete"},
    "materials": {
        "concrete": {"friction": 0.75, "color": [128, 128, 128], "aliases": ["grey concrete"]},
        "snow": {"friction": 0.20, "color": [240, 244, 250], "aliases": ["white snow"]},
    },
    "ramps": [],
    "trajectory": {"speed": 0.5, "sensor_height": 0.8, "waypoints": [[0.0, 0.0], [9.0, 0.0]]},
}
H, W = 48, 64
PROMPTS = ("concrete", "snow")


class Workers:
    """Worker processes by name; every one is killed at the end."""

    def __init__(self, endpoint: str, scene: Path, log_dir: Path) -> None:
        self.endpoint = endpoint
        self.scene = scene
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str, *extra: str, latency: float = 0.05) -> subprocess.Popen[bytes]:
        """A ``--backend sim`` worker; ``extra`` options are appended."""
        return self.start_backend(
            name, "sim", "--scene", str(self.scene), "--sim-latency", str(latency),
            "--sim-boundary-px", "0", *extra,
        )  # fmt: skip

    def start_backend(self, name: str, backend: str, *extra: str) -> subprocess.Popen[bytes]:
        cmd = [
            sys.executable, "-m", "service", "worker", "segment", "--backend", backend,
            "--name", name, "--zenoh-connect", self.endpoint, *extra,
        ]  # fmt: skip
        log = (self.log_dir / f"{name}.log").open("wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        self.procs[name] = proc
        return proc

    def kill(self, name: str) -> None:
        proc = self.procs[name]
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)

    def stop_all(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in self.procs.values():
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def log(self, name: str) -> str:
        return (self.log_dir / f"{name}.log").read_text(errors="replace")


@pytest.fixture
def registry() -> FrameRegistry:
    reg = FrameRegistry(maxlen=8)
    labels = np.zeros((H, W), np.int16)
    labels[:, W // 2 :] = 1  # concrete left, snow right
    labels[: H // 4] = -1  # sky
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[labels == 0] = 128
    rgb[labels == 1] = 240
    reg.register(1, rgb, labels)
    return reg


@pytest.fixture
async def bus() -> AsyncIterator[tuple[Bus, str]]:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    async with Bus.open(BusConfig(listen=(ep,), shared_memory=False)) as b:
        yield b, ep


@pytest.fixture
def workers(bus: tuple[Bus, str], tmp_path: Path) -> Iterator[Workers]:
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps(SCENE))
    ws = Workers(bus[1], scene, tmp_path)
    try:
        yield ws
    finally:
        ws.stop_all()


def frame(registry: FrameRegistry) -> np.ndarray:
    rgb = np.zeros((H, W, 3), np.uint8)
    labels = registry.labels_for(1)
    assert labels is not None
    rgb[labels == 0] = 128
    rgb[labels == 1] = 240
    return rgb


async def _ready(client: PoolSegmenter, n: int, workers: Workers) -> None:
    ok = await eventually(lambda: client.workers_alive >= n, timeout_s=40.0, interval_s=0.05)
    assert ok, {name: workers.log(name) for name in workers.procs}


@pytest.mark.timeout(120)
async def test_three_workers_share_ninety_requests(
    bus: tuple[Bus, str], workers: Workers, registry: FrameRegistry
) -> None:
    b, _ = bus
    keys = Keys()
    serve_sim_labels(b, keys, registry)
    client = PoolSegmenter(b, keys, timeout_s=5.0)
    client.start()
    # Equal workers: 0.2 s of model time each, so the machine's load (tens of ms
    # per request here) stays inside the client's 25 % band and the pick is the
    # least recently used one, i.e. round-robin.
    for n in range(3):
        workers.start(f"w{n}", latency=0.2)
    await _ready(client, 3, workers)
    rgb = frame(registry)
    labels = registry.labels_for(1)
    assert labels is not None

    async def one() -> None:
        out = await client.segment(rgb, PROMPTS, stamp_ns=1)
        # The worker's masks are the label image (no boundary noise), through JPEG.
        assert np.array_equal(out.masks[0], labels == 0)
        assert np.array_equal(out.masks[1], labels == 1)

    for _ in range(45):  # two in flight at a time, as the service's friction loops
        await asyncio.gather(one(), one())
    per_worker = dict(client.requests_per_worker)
    share = {name: n / 90 for name, n in per_worker.items()}
    assert sum(per_worker.values()) == 90
    assert set(share) == {"w0", "w1", "w2"}
    # Round-robin is 30/30/30; a load spike that pushes one worker out of the
    # band for a request or three is allowed (measured: 30/30/30, 29/30/31).
    assert all(27 <= n <= 33 for n in per_worker.values()), per_worker
    assert client.retries == 0
    assert client.bad_replies == 0
    print("share per worker:", {k: round(v, 3) for k, v in sorted(share.items())})
    await client.aclose()


@pytest.mark.timeout(120)
async def test_a_worker_killed_mid_request_is_retried_on_another(
    bus: tuple[Bus, str], workers: Workers, registry: FrameRegistry
) -> None:
    b, _ = bus
    keys = Keys()
    serve_sim_labels(b, keys, registry)
    client = PoolSegmenter(b, keys, timeout_s=5.0)
    client.start()
    for n in range(2):
        workers.start(f"k{n}", latency=1.0)
    await _ready(client, 2, workers)
    task = asyncio.create_task(client.segment(frame(registry), PROMPTS, stamp_ns=1))
    assert await eventually(
        lambda: any(w.in_flight for w in client.pool.workers.values()), timeout_s=2.0
    )
    [victim] = [w.name for w in client.pool.workers.values() if w.in_flight]
    t0 = time.monotonic()
    workers.kill(victim)
    out = await task
    elapsed = time.monotonic() - t0
    assert out.masks.shape == (2, H, W)
    assert client.retries == 1
    [survivor] = [n for n in ("k0", "k1") if n != victim]
    assert client.requests_per_worker == {survivor: 1}
    assert elapsed < 5.0  # within the caller's deadline: the retry took ~1 s of sim latency
    assert await eventually(lambda: client.workers_alive == 1, timeout_s=2.0)
    await client.aclose()


@pytest.mark.timeout(120)
async def test_no_worker_is_stale_and_a_returning_worker_takes_load_at_once(
    bus: tuple[Bus, str], workers: Workers, registry: FrameRegistry
) -> None:
    b, _ = bus
    keys = Keys()
    serve_sim_labels(b, keys, registry)
    client = PoolSegmenter(b, keys, timeout_s=1.0)
    client.start()
    workers.start("a0")
    await _ready(client, 1, workers)
    await client.segment(frame(registry), PROMPTS, stamp_ns=1)
    assert not client.stale
    workers.kill("a0")
    assert await eventually(lambda: client.workers_alive == 0, timeout_s=3.0)
    assert client.stale
    with pytest.raises(SegmenterError, match="no segment worker alive"):
        await client.segment(frame(registry), PROMPTS, stamp_ns=1)
    assert client.no_worker == 1

    counters, gauges, stale = pool_report(client, None)  # what the service's health shows
    assert stale
    assert gauges == {"seg_workers_alive": 0.0, "friction_stale": 1.0}
    assert counters["seg_no_worker"] == 1
    assert counters["seg_requests[a0]"] == 1
    # A worker returns: a request already waiting for one goes to it as its token appears.
    client.timeout_s = 30.0
    pending = asyncio.create_task(client.segment(frame(registry), PROMPTS, stamp_ns=1))
    workers.start("a1")
    await _ready(client, 1, workers)
    t_token = time.monotonic()
    await pending
    assert time.monotonic() - t_token < 1.0
    assert client.requests_per_worker["a1"] == 1
    assert not client.stale
    assert pool_report(client, None)[1]["friction_stale"] == 0.0
    await client.aclose()


@pytest.mark.timeout(150)
async def test_bad_replies_are_counted_logged_once_and_skipped(
    bus: tuple[Bus, str],
    workers: Workers,
    registry: FrameRegistry,
    caplog: pytest.LogCaptureFixture,
) -> None:
    b, _ = bus
    keys = Keys()
    serve_sim_labels(b, keys, registry)
    client = PoolSegmenter(b, keys, timeout_s=5.0)
    client.start()
    faults = ("wrong-size", "few-masks", "confidence", "wrong-id")
    for f in faults:
        workers.start(f"bad-{f}", "--fault", f)
    workers.start("good")
    await _ready(client, 5, workers)
    rgb = frame(registry)
    answered = failed = 0
    reasons: list[str] = []
    with caplog.at_level(logging.WARNING, logger="service.perception.client"):
        for _ in range(30):
            try:
                out = await client.segment(rgb, PROMPTS, stamp_ns=1)
            except SegmenterError as exc:
                failed += 1  # two bad workers in a row: the request is skipped
                reasons.append(str(exc))
                continue
            answered += 1
            assert out.masks.shape == (2, H, W)
            assert out.prompts == PROMPTS
            assert float(out.confidences.max()) <= 1.0
    bad_by_worker = {w.name: w.bad for w in client.pool.workers.values()}
    assert all(bad_by_worker[f"bad-{f}"] >= 1 for f in faults), bad_by_worker
    assert bad_by_worker["good"] == 0
    assert client.bad_replies == sum(bad_by_worker.values())
    assert set(client.requests_per_worker) == {"good"}  # no bad reply was ever returned
    assert answered == client.requests_per_worker["good"] >= 20
    assert answered + failed == 30
    assert all("bad reply" in r for r in reasons), reasons
    logged = [r for r in caplog.records if "skipping a bad reply" in r.getMessage()]
    assert len(logged) == len(faults)  # once per worker
    reasons = " ".join(r.getMessage() for r in logged)
    for why in ("masks are", "reply is for prompts", "must be in [0, 1]", "is for request"):
        assert why in reasons
    await client.aclose()


@pytest.mark.timeout(150)
async def test_service_maps_geometry_only_while_no_worker_and_resumes(tmp_path: Path) -> None:
    """The real orchestrator, the simulated robot, and one worker process killed mid-run."""
    from schemas.messages import GridMap, GridWindow
    from service.pipelines import Orchestrator
    from service.runtime.config import ServiceConfig
    from service.sim_node import run_sim_node
    from tests.integration.test_service import SHORT_SCENE, SMALL_CAMERA, SMALL_LIDAR, _scene
    from workers.perception.openai_vlm import OpenAIVLM

    port, vport = free_tcp_port(), free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    scene_file = tmp_path / "scene.json"
    scene_file.write_text(json.dumps(SHORT_SCENE))
    keys = Keys()
    cfg = ServiceConfig().replace(
        vlm={"base_url": f"http://127.0.0.1:{vport}/v1", "min_interval_s": 0.2},
        segmenter={"timeout_s": 1.0},
    )
    ws = Workers(ep, scene_file, tmp_path)
    phases: dict[str, dict[str, Any]] = {}
    # The service's session routes, so the worker reaches the simulator's sim/labels.
    async with Bus.open(BusConfig(mode="router", listen=(ep,), shared_memory=False)) as sbus:
        vlm = OpenAIVLM(base_url=cfg.vlm.base_url, timeout_s=20.0)
        seg = PoolSegmenter(sbus, keys, timeout_s=1.0)
        seg.start()
        orch = Orchestrator(cfg, sbus, keys, vlm, seg)
        health: list[Health] = []
        health_sub = sbus.subscribe(keys.health("travmap"), maxsize=8)
        stop = asyncio.Event()
        service = asyncio.create_task(orch.run(stop))
        slopes: list[float] = []
        # Full grids (1 Hz) and the windows between them: every slope update.
        slope_sub = sbus.subscribe(Keys.stream(keys.map_slope), maxsize=64)

        async def watch() -> None:
            async for s in slope_sub:
                assert isinstance(decode(s.payload), GridMap | GridWindow)
                slopes.append(time.monotonic())

        async def watch_health() -> None:
            async for s in health_sub:
                health.append(decode(s.payload, Health))

        watcher = asyncio.gather(watch(), watch_health())
        ws.start("only", latency=0.05)
        await _ready(seg, 1, ws)
        robot_bus = BusConfig(mode="client", connect=(ep,), shared_memory=False)
        # The 18 s path bounds the drill; the robot stops as soon as the phases are seen.
        robot_stop = asyncio.Event()
        robot = asyncio.create_task(
            run_sim_node(
                _scene(waypoints=[[0.0, 0.0], [9.0, 0.0]]), robot_bus, rate=1.0, vlm_port=vport,
                vlm_latency_s=(0.3, 0.3), camera=SMALL_CAMERA,
                lidar=SMALL_LIDAR, segmenter=False, stop=robot_stop,
            )
        )  # fmt: skip

        def snap() -> dict[str, Any]:
            return {
                "t": time.monotonic(), "segmented": orch.stats["frames_segmented"],
                "slopes": len(slopes), "health": len(health),
            }  # fmt: skip

        try:
            assert await eventually(lambda: orch.stats["frames_segmented"] >= 5, timeout_s=20.0)
            ws.kill("only")
            assert await eventually(lambda: seg.stale, timeout_s=3.0)
            phases["gone"] = snap()
            await asyncio.sleep(3.0)  # the service's health reports every second
            phases["gone_end"] = snap()
            ws.start("back", latency=0.05)
            await _ready(seg, 1, ws)
            assert await eventually(
                lambda: orch.stats["frames_segmented"] >= phases["gone_end"]["segmented"] + 5,
                timeout_s=10.0,
            ), ws.log("back")
            phases["back"] = snap()
            # The next health report (every second) says friction is fresh again.
            assert await eventually(
                lambda: any(
                    h.gauges["friction_stale"] == 0.0 for h in health[phases["back"]["health"] :]
                ),
                timeout_s=3.0,
            )
            phases["back_health"] = {"health": len(health)}
        finally:
            robot_stop.set()
            ws.stop_all()
            await robot
            stop.set()
            await service
            watcher.cancel()
            await asyncio.gather(watcher, return_exceptions=True)
            await seg.aclose()
            await vlm.aclose()
    gone, gone_end, back = phases["gone"], phases["gone_end"], phases["back"]
    # No worker: geometry kept publishing (~10 Hz LiDAR), friction did not move, and the
    # service's health said why.
    assert gone_end["slopes"] - gone["slopes"] >= 15
    assert gone_end["segmented"] - gone["segmented"] <= 2  # at most the requests in flight
    while_gone = health[gone["health"] + 1 : gone_end["health"]]
    assert while_gone
    for h in while_gone:
        assert h.status == "degraded"
        assert h.gauges["friction_stale"] == 1.0
        assert h.gauges["degraded_friction_stale"] == 1.0
        assert h.gauges["seg_workers_alive"] == 0.0
    fresh = [
        h for h in health[back["health"] : phases["back_health"]["health"]]
        if h.gauges["friction_stale"] == 0.0
    ]  # fmt: skip
    assert fresh
    assert fresh[-1].counters["seg_requests[back]"] >= 5
    assert seg.requests_per_worker["back"] >= 5
    assert seg.no_worker >= 1


@pytest.mark.timeout(120)
async def test_a_sam3_onnx_worker_process_answers_like_the_backend_in_process(
    bus: tuple[Bus, str], workers: Workers, tmp_path: Path
) -> None:
    """``travmap worker segment --backend sam3-onnx`` on SAM3-format tiny ONNX graphs."""
    pytest.importorskip("onnx", reason="the tiny SAM3 graphs are built with the onnx package")
    from tests.test_sam3_onnx import frame as sam3_frame
    from tests.test_sam3_onnx import spec
    from workers.perception.sam3_onnx import Sam3OnnxSegmenter
    from workers.perception.sam3_tiny import write_tiny_sam3

    model = write_tiny_sam3(tmp_path / "sam3", spec())
    b, _ = bus
    keys = Keys()
    client = PoolSegmenter(b, keys, timeout_s=20.0, transport="raw")  # raw: bit-exact frames
    client.start()
    workers.start_backend("onnx0", "sam3-onnx", "--model", str(model), "--device", "cpu")
    ok = await eventually(lambda: client.workers_alive == 1, timeout_s=60.0, interval_s=0.05)
    assert ok, workers.log("onnx0")
    assert client.pool.workers["onnx0"].backend == "sam3-onnx"
    rgb = sam3_frame()
    prompts = ("grass", "snow", "rock")
    remote = await client.segment(rgb, prompts, stamp_ns=7)
    local = await Sam3OnnxSegmenter(model).segment(rgb, list(prompts), stamp_ns=7)
    assert remote.masks.shape == (3, 30, 50)
    assert np.array_equal(remote.masks, local.masks)
    np.testing.assert_array_equal(remote.confidences, local.confidences)
    assert remote.masks[0].any()  # grass is found, snow gated out by presence
    assert not remote.masks[1].any()
    await client.aclose()
