"""The service end to end, on real Zenoh sessions on loopback.

The robot side is :func:`service.sim_node.run_sim_node` (the simulator, the
VLM simulator over real HTTP, the simulated segmenter behind the real
``perception/segment`` queryable); the service side is the real
:class:`service.pipelines.Orchestrator` with the real OpenAI-compatible
client and the Zenoh segmenter client. Small sensors keep it quick.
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
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from schemas.codec import decode, encode
from schemas.messages import CellExplanationMsg, CellQuery, GridMap, GridWindow, Health
from schemas.windows import GridAssembler
from service.cli.demo import free_port as free_tcp_port
from service.perception import PoolSegmenter as ZenohSegmenter
from service.pipelines import Orchestrator
from service.runtime.bus import Bus, BusConfig
from service.runtime.config import ServiceConfig
from service.runtime.keys import Keys
from service.sim_node import run_sim_node
from tests.conftest import eventually
from workers.perception.openai_vlm import OpenAIVLM
from workers.sim.ground_truth import ground_truth
from workers.sim.scene import Scene, parse_scene
from workers.sim.sensors import CameraConfig, LidarConfig

SHORT_SCENE: dict[str, Any] = {
    "name": "short-test",
    "resolution": 0.25,
    "bounds": [[-1.0, -3.0], [11.0, 5.0]],
    "ground": {"material": "concrete"},
    "materials": {
        "concrete": {"friction": 0.75, "color": [128, 128, 128], "aliases": ["grey concrete"]},
        "snow": {"friction": 0.20, "color": [240, 244, 250], "aliases": ["white snow"]},
        "rubber": {"friction": 0.80, "color": [40, 40, 45], "aliases": ["black rubber"]},
    },
    "ramps": [
        {"center": [5.0, 2.0], "length": 3.0, "width": 1.5, "yaw_deg": 0.0, "slope_deg": 16.15,
         "material": "snow"},
        {"center": [5.0, -2.0], "length": 3.0, "width": 1.5, "yaw_deg": 0.0, "slope_deg": 8.86,
         "material": "rubber"},
    ],
    "trajectory": {"speed": 0.5, "sensor_height": 0.8, "waypoints": [[0.0, 0.0], [9.0, 0.0]]},
}  # fmt: skip

SMALL_CAMERA = CameraConfig(width=212, height=120, fx=107.0, fy=107.0, pitch_deg=25.0)
SMALL_LIDAR = LidarConfig(beams=32, columns=256)


def _scene(**traj: Any) -> Scene:
    data = json.loads(json.dumps(SHORT_SCENE))
    data["trajectory"].update(traj)
    return parse_scene(data)


async def _run(
    scene: Scene,
    *,
    vlm_latency_s: float,
    rate: float = 1.0,
    duration_s: float | None = None,
    junk: bool = False,
) -> tuple[Orchestrator, dict[str, Any]]:
    """Robot and service on two sessions; returns the orchestrator and what a monitor saw."""
    port, vport = free_tcp_port(), free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys()
    cfg = ServiceConfig().replace(
        vlm={"base_url": f"http://127.0.0.1:{vport}/v1", "min_interval_s": 0.2}
    )
    seen: dict[str, Any] = {"slope_times": [], "trav": None}
    async with Bus.open(BusConfig(listen=(ep,), shared_memory=False)) as sbus:
        vlm = OpenAIVLM(base_url=cfg.vlm.base_url, timeout_s=20.0)
        seg = ZenohSegmenter(sbus, keys, timeout_s=2.0)
        orch = Orchestrator(cfg, sbus, keys, vlm, seg)
        stop = asyncio.Event()
        service = asyncio.create_task(orch.run(stop))
        # Full grids (1 Hz) and the windows in between, assembled as any subscriber does.
        slope_sub = sbus.subscribe(Keys.stream(keys.map_slope), maxsize=64)
        trav_sub = sbus.subscribe(Keys.stream(keys.map_traversability), maxsize=256)
        trav = GridAssembler()

        async def watch() -> None:
            async def slopes() -> None:
                last = -1
                async for s in slope_sub:
                    # A geometry update is a grid that includes a newer scan than the last one;
                    # grids re-published for friction changes do not count.
                    stamp = decode(s.payload).stamp_ns  # type: ignore[union-attr]
                    if stamp > last:
                        last = stamp
                        seen["slope_times"].append(time.monotonic())

            async def travs() -> None:
                async for s in trav_sub:
                    msg = decode(s.payload)
                    assert isinstance(msg, GridMap | GridWindow)
                    if trav.push(msg):
                        seen["trav"] = trav.grid

            await asyncio.gather(slopes(), travs())

        watcher = asyncio.create_task(watch())
        robot_cfg = BusConfig(connect=(ep,), shared_memory=False)
        junk_task = None
        if junk:
            junk_task = asyncio.create_task(_publish_junk(robot_cfg, keys))
        counts = await run_sim_node(
            scene, robot_cfg, rate=rate, duration_s=duration_s, vlm_port=vport,
            vlm_latency_s=(vlm_latency_s, vlm_latency_s), seg_latency_s=0.05, mu_noise=0.05,
            camera=SMALL_CAMERA, lidar=SMALL_LIDAR,
        )  # fmt: skip
        await asyncio.sleep(0.5)
        # Ask the real map/explain queryable about a snow-ramp cell and one off the map.
        seen["explain"] = [
            await sbus.get(keys.map_explain, encode(CellQuery(x=x, y=y)), timeout_s=2.0)
            for x, y in ((5.4, 2.1), (500.0, 0.0))
        ]
        if junk_task is not None:
            junk_task.cancel()
            await asyncio.gather(junk_task, return_exceptions=True)
        stop.set()
        await service
        watcher.cancel()
        await asyncio.gather(watcher, return_exceptions=True)
        await vlm.aclose()
    seen["counts"] = counts
    return orch, seen


async def _publish_junk(cfg: BusConfig, keys: Keys) -> None:
    """Garbage and foreign messages on the sensor keys, 20 Hz."""
    from schemas.codec import encode
    from schemas.messages import Health

    foreign = encode(Health(node="x", stamp_ns=1, status="ok", counters={}, gauges={}))
    async with Bus.open(cfg) as bus:
        pubs = [
            bus.publisher(k) for k in (keys.lidar, keys.camera_color, keys.camera_depth, keys.tf)
        ]
        rng = np.random.default_rng(0)
        while True:
            for p in pubs:
                p.put(rng.bytes(64))
                p.put(foreign)
                p.put(b"\x81\xa6schema\xb0travmap/PointCloud\xa1v\x01")  # truncated real header
            await asyncio.sleep(0.05)


def _ramp_errors(scene: Scene, grid: GridMap) -> tuple[np.ndarray, float]:
    gt = ground_truth(scene)
    est = np.full(gt.spec.shape, np.nan)
    occ = grid.layers["occupancy"].astype(np.float64)
    occ[occ < 0] = np.nan
    di, dj = gt.spec.offset_of(grid.spec)
    h, w = occ.shape
    i0, j0, i1, j1 = max(0, di), max(0, dj), min(gt.spec.height, di + h), min(gt.spec.width, dj + w)
    est[i0:i1, j0:j1] = occ[i0 - di : i1 - di, j0 - dj : j1 - dj]
    ramp = gt.ramp_mask
    known = np.isfinite(est) & ramp
    coverage = known.sum() / ramp.sum()
    return np.abs(est - gt.trav)[known], float(coverage)


@pytest.mark.timeout(90)
async def test_ramps_are_mapped_end_to_end() -> None:
    scene = _scene()
    orch, seen = await _run(scene, vlm_latency_s=0.5, rate=2.0)
    assert (
        orch.stats["scans"] >= 0.5 * seen["counts"]["scans"]
    )  # drop-oldest under load is by design
    assert orch.stats["frames_segmented"] > 10
    assert orch.stats["vlm_requests"] >= 1
    grid = seen["trav"]
    assert grid is not None
    err, coverage = _ramp_errors(scene, grid)
    assert coverage > 0.6, f"ramp coverage {coverage:.2f}"
    # GT on ramps: snow 16.15 deg -> 100 (slides), rubber 8.86 deg -> 36.4.
    assert np.median(err) < 12.0, f"median |error| on ramps {np.median(err):.1f}"
    on_ramp, off_map = seen["explain"]
    fields = decode(on_ramp[0].payload, CellExplanationMsg).fields
    assert fields["source"] in ("measured", "interpolated")
    assert "snow" in str(fields["material"])
    assert fields["alpha_deg"] == pytest.approx(16.15, abs=3.0)
    assert fields["o_trav"] == pytest.approx(100.0, abs=5.0)
    assert not off_map[0].ok
    assert "outside" in (off_map[0].error or "")


@pytest.mark.serial  # compares two runs' geometry rates within 10 %
@pytest.mark.timeout(90)
async def test_slow_vlm_does_not_slow_geometry() -> None:
    scene = _scene(waypoints=[[0.0, 0.0], [3.0, 0.0]])  # 6 s of driving
    _, fast = await _run(scene, vlm_latency_s=0.3)
    _, slow = await _run(scene, vlm_latency_s=3.0)

    def rate(times: list[float]) -> float:
        return (len(times) - 1) / (times[-1] - times[0])

    r_fast, r_slow = rate(fast["slope_times"]), rate(slow["slope_times"])
    assert r_fast > 5.0  # LiDAR at 10 Hz
    assert abs(r_slow - r_fast) / r_fast < 0.10, f"geometry {r_fast:.2f} Hz vs {r_slow:.2f} Hz"


@pytest.mark.timeout(90)
async def test_malformed_and_foreign_messages_are_counted_and_skipped() -> None:
    scene = _scene(waypoints=[[0.0, 0.0], [2.5, 0.0]])
    orch, seen = await _run(scene, vlm_latency_s=0.3, junk=True)
    assert orch.stats["bad_messages"] >= 20
    assert (
        orch.stats["scans"] >= 0.5 * seen["counts"]["scans"]
    )  # drop-oldest under load is by design
    assert seen["trav"] is not None
    assert int((seen["trav"].layers["occupancy"] >= 0).sum()) > 100


def _serve(port: int, *extra: str, code: str | None = None) -> subprocess.Popen[bytes]:
    """``travmap serve`` as a process; ``code`` runs first in it (a fault to inject)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    args = ["serve", "--zenoh-listen", f"tcp/127.0.0.1:{port}", *extra]
    if code is None:
        cmd = [sys.executable, "-m", "service", *args]
    else:
        run = f"{code}\nimport sys\nfrom service.cli import main\nsys.exit(main({args!r}))"
        cmd = [sys.executable, "-c", run]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


#: How long a ``serve`` may take to publish its first health: loading the numba
#: kernels takes about 1-7 s, but on a fresh clone whose cache ``make test`` did
#: not warm (a single test run alone) the first process compiles them, 60-70 s of
#: CPU, minutes on a loaded machine. Only the wait is long; nothing timed starts
#: before the first health.
FIRST_HEALTH_S = 240.0


async def _first_health(bus: Bus, keys: Keys) -> Health:
    sub = bus.subscribe(keys.health("travmap"))
    return decode((await asyncio.wait_for(sub.get(), FIRST_HEALTH_S)).payload, Health)


def _flat_scan(seed: int, half_m: float = 20.0, n: int = 20_000) -> np.ndarray:
    """A flat ground 1 m below the sensor, ``2 half_m`` m square around it."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-half_m, half_m, (n, 2))
    return np.column_stack([xy, np.full(n, -1.0)]).astype(np.float32)


@pytest.mark.serial  # times the stop
@pytest.mark.timeout(FIRST_HEALTH_S + 120)
@pytest.mark.parametrize(
    ("sig", "full"), [(signal.SIGINT, False), (signal.SIGTERM, True)], ids=["SIGINT", "SIGTERM"]
)
async def test_signals_stop_the_service_within_two_seconds(
    sig: signal.Signals, full: bool, tmp_path: Path
) -> None:
    """SIGINT on an empty map; SIGTERM (the same handler) with a full map, 120 m x 120 m
    (230,400 cells), and a snapshot to write on the way out.

    The bound is the README's: 2 s, plus the time this disk takes to write the
    last snapshot, measured here after the stop (the write is fsync-bound:
    0.8-0.9 s for 34 MB here); a periodic snapshot still in flight when the
    signal comes is finished first, so up to two writes.
    """
    from service.store.snapshot import load_snapshot, save_snapshot

    snap_path = tmp_path / "map.snap"
    cfg_path = tmp_path / "travmap.toml"
    cfg_path.write_text(
        f'[store]\nsnapshot_path = "{snap_path}"\nsnapshot_period_s = 0.5\n'
        '[vlm]\nbase_url = "http://127.0.0.1:9/v1"\n'
    )
    port = free_tcp_port()
    keys = Keys()
    proc = _serve(port, *(["--config", str(cfg_path)] if full else []))
    try:
        async with Bus.open(
            BusConfig(connect=(f"tcp/127.0.0.1:{port}",), shared_memory=False)
        ) as bus:
            health = await _first_health(bus, keys)
            # No robot yet: once health_pose_timeout_s has passed, that is the one
            # reason for "degraded" (health follows the counters).
            reasons = sorted(k for k in health.gauges if k.startswith("degraded_"))
            assert (health.status, reasons) in [("ok", []), ("degraded", ["degraded_no_pose"])]
            # Kernels run off the event loop; its lag and the map's tiles are in health.
            for gauge in ("loop_lag_p99_ms", "map_resident_tiles", "map_stored_tiles"):
                assert gauge in health.gauges, sorted(health.gauges)
            assert health.gauges["loop_lag_p99_ms"] >= 0.0
            if full:
                await _fill_the_map(bus, keys, snap_path)
        t0 = time.monotonic()
        proc.send_signal(sig)
        rc = await asyncio.to_thread(proc.wait, 30.0)
        elapsed = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    out = proc.stdout.read().decode() if proc.stdout else ""
    assert rc == 0, out
    assert "Traceback" not in out
    write_s = 0.0
    if full:
        snap = load_snapshot(snap_path)
        assert snap.scans == 10, "the stop wrote the last state"
        h, w = snap.spec.shape
        assert h * w >= 480 * 480, snap.spec  # 120 m at 0.25 m
        t1 = time.monotonic()
        await asyncio.to_thread(
            save_snapshot, tmp_path / "probe.snap", spec=snap.spec, layers=snap.layers,
            cache=snap.cache, stamp_ns=snap.stamp_ns, scans=snap.scans,
        )  # fmt: skip
        write_s = time.monotonic() - t1
        logging.getLogger(__name__).info(
            "stopped in %.2f s with a %dx%d map; a %.1f MB snapshot takes %.2f s to write",
            elapsed, h, w, snap_path.stat().st_size / 1e6, write_s,
        )  # fmt: skip
    assert elapsed < 2.0 + 2 * write_s, f"took {elapsed:.2f} s to stop (write {write_s:.2f} s)"


async def _fill_the_map(bus: Bus, keys: Keys, snap_path: Path) -> None:
    """A 3 x 3 tour of 40 m squares 40 m apart, then one more scan after the periodic
    snapshot has the nine, so the stop has a snapshot of its own to write. (A tour
    that jumped 89 m in 1 s had its poses refused as implausible, and no scan
    after the third was mapped.)"""
    from schemas.messages import PointCloud, Transform
    from service.store.snapshot import load_snapshot

    tf = bus.publisher(keys.tf, congestion="block")
    lidar = bus.publisher(keys.lidar, congestion="block")
    assert await lidar.wait_matching(10.0)
    # A snake, 1 s a leg: every move is one the pose check takes as driven
    # (service/runtime/poses.py: within 20 m + 30 m/s dt of the last pose); all
    # ten poses within the pose buffer's 10 s horizon.
    centres = [(x, y) for y in (-40.0, 0.0, 40.0) for x in (-40.0, 0.0, 40.0)[:: 1 - 2 * (y == 0)]]
    tour = [*centres, (40.0, 0.0)]
    stamps = [1_000_000_000 * (k + 1) for k in range(len(tour))]
    # The poses first, as a robot's tf runs ahead of its scans: a scan that came
    # before its own pose (the two keys are separate streams) would be dropped.
    sub = bus.subscribe(keys.health("travmap"))
    for stamp, (x, y) in zip(stamps, tour, strict=True):
        T = np.eye(4)
        T[:2, 3] = (x, y)
        tf.put(encode(Transform(stamp_ns=stamp, parent="map", child="lidar", matrix=T)))
    tf_key = f"bus_{keys.tf}:received"
    while True:
        h = decode((await asyncio.wait_for(sub.get(), 30.0)).payload, Health)
        if h.counters.get(tf_key, 0) >= len(tour):
            break
    for k, stamp in enumerate(stamps):
        lidar.put(encode(PointCloud(stamp_ns=stamp, frame="lidar", xyz=_flat_scan(k), fields={})))
        if k == len(centres) - 1:

            def nine() -> bool:
                return snap_path.exists() and load_snapshot(snap_path).scans >= 9

            assert await eventually(nine, timeout_s=60.0, interval_s=0.2)
    while True:  # the tenth scan is in the map
        h = decode((await asyncio.wait_for(sub.get(), 30.0)).payload, Health)
        if h.counters.get("scans", 0) >= 10:
            return


#: Run in the ``serve`` process before its main: the fusion task fails (a bug
#: reaching the task's top, as nothing in the pipelines should) after 3 s.
FAILING_FUSION = """
import asyncio
from service.pipelines.fusion import FusionPipeline

async def _failing_run(self):
    await asyncio.sleep(3.0)  # health (1 Hz) has gone out by then
    raise RuntimeError("injected fault in the fusion task")

FusionPipeline.run = _failing_run
"""


@pytest.mark.timeout(FIRST_HEALTH_S + 60)
async def test_a_failed_task_stops_serve_with_exit_status_1() -> None:
    """README: "a failed worker task stops it with status 1 so a supervisor restarts it"."""
    port = free_tcp_port()
    proc = _serve(port, code=FAILING_FUSION)
    try:
        async with Bus.open(
            BusConfig(connect=(f"tcp/127.0.0.1:{port}",), shared_memory=False)
        ) as bus:
            sub = bus.subscribe(Keys().health("travmap"))
            rc = await asyncio.to_thread(proc.wait, FIRST_HEALTH_S)
            assert sub.received >= 1, "it was up and serving before the fault"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    out = proc.stdout.read().decode() if proc.stdout else ""
    assert rc == 1, out
    assert "travmap serve: orchestrator task 'fusion' failed: injected fault" in out, out
    assert "task fusion failed; stopping" in out, out  # logged with its traceback


@pytest.mark.timeout(120)
def test_demo_command_writes_results(tmp_path: Path) -> None:
    scene_file = tmp_path / "short.json"
    scene_file.write_text(json.dumps(SHORT_SCENE))
    out = tmp_path / "out"
    # 10 s of the 18 s path (the robot at the ramps' centre line, both in view): the
    # demo's full-size sensors cost CPU per simulated second (measured under load:
    # 22 CPU-s for 10 s, 35 for the whole path), and the map's scores are the same
    # (rmse 20.8 at 10 s, 21.2 at 12 s; ramp coverage 100 %).
    proc = subprocess.run(
        [sys.executable, "-m", "service", "demo", "--scene", str(scene_file), "--rate", "2.0",
         "--duration", "10", "--vlm-latency", "0.5,1.0", "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=110, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads(proc.stdout.strip().splitlines()[-1])
    for key in ("rmse", "coverage_pct", "slope_mae_deg", "scans_lidar", "frames_camera",
                "frames_segmented", "vlm_requests", "trav_updates", "trav_latency_ms_p50",
                "trav_latency_ms_p99", "wall_s", "mode", "scene"):  # fmt: skip
        assert key in metrics
    assert metrics["scene"] == "short-test"
    assert metrics["coverage_pct"] > 50
    assert metrics["rmse"] < 25
    for name in (
        "traversability.png",
        "slope.png",
        "friction.png",
        "ground_truth.png",
        "comparison.png",
        "metrics.json",
    ):
        assert (out / name).stat().st_size > 0
