"""Snapshots: the map survives ``kill -9``; a corrupt snapshot is set aside, never half-loaded.

The crash test runs the real ``travmap serve`` as a process on loopback Zenoh,
feeds it scans of a 15 degree ramp from a robot session, waits for a
snapshot, kills the service with SIGKILL, starts it again and compares the
slope grids it republishes (every layer: alpha, step, roughness) with the
last snapshot, cell for cell; the snapshot that survived is then restored into
an in-process service and every layer of its map (moments, heights, friction,
traversability and the rest) compared with the file's, cell for cell.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import eventually, free_tcp_port

from schemas.codec import decode, encode
from schemas.grid import GridSpec
from schemas.messages import GridMap, GridWindow, PointCloud, Transform
from schemas.windows import GridAssembler
from service.pipelines import Orchestrator
from service.pipelines.persistence import MapPersistence
from service.pipelines.publish import MapPublisher
from service.runtime.bus import Bus, BusConfig
from service.runtime.config import ServiceConfig
from service.runtime.keys import Keys
from service.store.snapshot import SnapshotError, load_snapshot, save_snapshot
from workers.perception.fake import ScriptedRecognizer, ScriptedSegmenter

SPEC = GridSpec(resolution=0.25, origin_x=0.0, origin_y=0.0, width=4, height=3)


def _layers() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1)
    return {
        "alpha": rng.random((3, 4)).astype(np.float32),
        "moments": rng.random((3, 4, 10)),
        "material": np.full((3, 4), -1, np.int16),
    }


def test_a_snapshot_reads_back_exactly(tmp_path: Path) -> None:
    path = tmp_path / "map.snap"
    n = save_snapshot(path, spec=SPEC, layers=_layers(), cache={"format": 1}, stamp_ns=7, scans=3)
    assert path.stat().st_size == n
    snap = load_snapshot(path)
    assert snap.spec == SPEC
    assert snap.stamp_ns == 7
    assert snap.scans == 3
    assert snap.cache == {"format": 1}
    for k, v in _layers().items():
        np.testing.assert_array_equal(snap.layers[k], v)
        assert snap.layers[k].dtype == v.dtype
    assert not list(tmp_path.glob(".map.snap.*")), "no temporary file left behind"


@pytest.mark.parametrize(
    ("damage", "why"),
    [
        (lambda b: b[: len(b) // 2], "truncated"),
        (lambda b: b[:40] + bytes([b[40] ^ 0xFF]) + b[41:], "checksum mismatch"),
        (lambda b: b"NOTASNAP" + b[8:], "not a TRAVSNAP file"),
        (lambda b: b[:8] + (99).to_bytes(4, "little") + b[12:], "format version 99"),
        (lambda b: b[:10], "truncated"),
    ],
)
def test_a_damaged_snapshot_is_detected(tmp_path: Path, damage: object, why: str) -> None:
    path = tmp_path / "map.snap"
    save_snapshot(path, spec=SPEC, layers=_layers(), cache=None, stamp_ns=1)
    path.write_bytes(damage(path.read_bytes()))  # type: ignore[operator]
    with pytest.raises(SnapshotError, match=why):
        load_snapshot(path)


async def test_a_corrupt_snapshot_is_set_aside_and_the_service_starts_empty(
    tmp_path: Path,
) -> None:
    path = tmp_path / "map.snap"
    save_snapshot(path, spec=SPEC, layers=_layers(), cache=None, stamp_ns=1)
    raw = path.read_bytes()
    path.write_bytes(raw[:-5])  # torn
    cfg = ServiceConfig().replace(store={"snapshot_path": str(path)})
    port = free_tcp_port()
    async with Bus.open(BusConfig(listen=(f"tcp/127.0.0.1:{port}",), shared_memory=False)) as bus:
        orch = Orchestrator(
            cfg, bus, Keys(robot="snap"), ScriptedRecognizer([]), ScriptedSegmenter({})
        )
        stop = asyncio.Event()
        task = asyncio.create_task(orch.run(stop))
        await asyncio.sleep(0.5)
        stop.set()
        await task
    assert orch.stats["snapshots_set_aside"] == 1
    assert orch.stats["snapshots_restored"] == 0
    assert orch.map.spec is None, "nothing half-loaded"
    [aside] = await asyncio.to_thread(lambda: list(tmp_path.glob("map.snap.corrupt-*")))
    assert await asyncio.to_thread(aside.read_bytes) == raw[:-5], "the evidence is kept"
    assert not await asyncio.to_thread(path.exists)


def _ramp_scan(seed: int) -> np.ndarray:
    """Points of a 15 degree ramp rising along +x, in a sensor frame 1 m above the foot."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform([0.5, -2.0], [4.5, 2.0], (6000, 2))
    z = xy[:, 0] * math.tan(math.radians(15.0)) - 1.0
    return np.column_stack([xy, z + rng.normal(0, 0.005, len(z))]).astype(np.float32)


def _serve(cfg_path: Path, port: int, log: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "service", "-v", "serve", "--config", str(cfg_path),
         "--robot", "snap", "--zenoh-listen", f"tcp/127.0.0.1:{port}"],
        stdout=log.open("ab"), stderr=subprocess.STDOUT, env=env,
    )  # fmt: skip


class SlopeStream:
    """The service's slope map as a subscriber sees it: full grids and windows, assembled."""

    def __init__(self, bus: Bus, keys: Keys) -> None:
        self.sub = bus.subscribe(Keys.stream(keys.map_slope), maxsize=64, history=1)
        self.asm = GridAssembler()

    async def next(self, timeout_s: float) -> GridMap:
        """The assembled grid after the next full grid or window that changed it."""
        async with asyncio.timeout(timeout_s):
            while True:
                msg = decode((await self.sub.get()).payload)
                if isinstance(msg, GridMap | GridWindow) and self.asm.push(msg):
                    grid = self.asm.grid
                    if grid is not None:
                        return grid


@pytest.mark.timeout(120)
async def test_after_kill_9_the_map_is_restored_from_the_last_snapshot(tmp_path: Path) -> None:
    snap_path = tmp_path / "map.snap"
    cfg_path = tmp_path / "travmap.toml"
    cfg_path.write_text(
        f'[store]\nsnapshot_path = "{snap_path}"\nsnapshot_period_s = 0.2\n'
        '[vlm]\nbase_url = "http://127.0.0.1:9/v1"\n'
    )
    port = free_tcp_port()
    keys = Keys(robot="snap")
    log = tmp_path / "serve.log"
    proc = _serve(cfg_path, port, log)
    try:
        async with Bus.open(
            BusConfig(connect=(f"tcp/127.0.0.1:{port}",), shared_memory=False)
        ) as bus:
            tf = bus.publisher(keys.tf, congestion="block")
            lidar = bus.publisher(keys.lidar, congestion="block")
            deadline = time.monotonic() + 30
            while not await lidar.wait_matching(0.5):
                assert time.monotonic() < deadline, log.read_text()
            for k in range(5):
                stamp = 1_000_000_000 * (k + 1)
                tf.put(encode(Transform(stamp_ns=stamp, parent="map", child="lidar",
                                        matrix=np.eye(4))))  # fmt: skip
                lidar.put(encode(PointCloud(stamp_ns=stamp, frame="lidar", xyz=_ramp_scan(k),
                                            fields={})))  # fmt: skip
                await asyncio.sleep(0.1)
            # The snapshot follows the last scan within a period or two.
            before = None
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:
                await asyncio.sleep(0.3)
                if snap_path.exists():
                    before = load_snapshot(snap_path)
                    if before.scans >= 5:
                        break
            assert before is not None, log.read_text()
            assert before.scans >= 5, before.scans
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            last = load_snapshot(snap_path)  # what survived the crash
            survived = tmp_path / "survived.snap"
            shutil.copyfile(snap_path, survived)  # the restarted service writes new ones

            proc = _serve(cfg_path, port, log)
            slope = SlopeStream(bus, keys)  # what the restarted service publishes
            grid = await slope.next(40.0)
            while grid.stamp_ns != last.stamp_ns:
                grid = await slope.next(20.0)
            assert grid.spec == last.spec, (grid.spec, last.spec)
            # Every layer of the slope stream, as published, equals the snapshot's.
            assert set(grid.layers) == {"alpha", "step", "roughness"}, sorted(grid.layers)
            for published, stored in (("alpha", "alpha"), ("step", "step"),
                                      ("roughness", "rough")):  # fmt: skip
                np.testing.assert_array_equal(
                    grid.layers[published], last.layers[stored],
                    err_msg=f"{published}: {log.read_text()[-2000:]}",
                )  # fmt: skip
            alpha = grid.layers["alpha"]
            ramp = alpha[np.isfinite(alpha)]
            assert ramp.size > 100
            assert abs(math.degrees(float(np.median(ramp))) - 15.0) < 1.0
            # ... and it goes on mapping from there.
            stamp = 10_000_000_000
            shifted = _ramp_scan(9) + np.array([0.0, 3.0, 0.0], np.float32)
            deadline = time.monotonic() + 20
            while grid.stamp_ns != stamp:
                # Sent until it lands: the restored grid goes out before the
                # service's sensor subscriptions have reached this session.
                assert time.monotonic() < deadline, log.read_text()
                tf.put(encode(Transform(stamp_ns=stamp, parent="map", child="lidar",
                                        matrix=np.eye(4))))  # fmt: skip
                lidar.put(encode(PointCloud(stamp_ns=stamp, frame="lidar", xyz=shifted,
                                            fields={})))  # fmt: skip
                with contextlib.suppress(TimeoutError):
                    grid = await slope.next(0.5)
            known = int(np.isfinite(grid.layers["alpha"]).sum())
            assert known > ramp.size, (known, ramp.size, grid.spec, log.read_text()[-2000:])
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
    await _restores_every_layer(survived)


async def _restores_every_layer(path: Path) -> None:
    """The snapshot a crashed ``serve`` left, restored in process: all layers, every cell
    (compared as the restore leaves them, before fusion runs over the dirty map: a full
    recompute there can differ from the incremental map at the edge's interpolated and
    assumed-mu cells, a known issue); then a running orchestrator restores it too."""
    snap = load_snapshot(path)
    assert len(snap.layers) >= 10, sorted(snap.layers)  # the whole map, not the slope only
    cfg = ServiceConfig().replace(store={"snapshot_path": str(path)})
    port = free_tcp_port()
    async with Bus.open(BusConfig(listen=(f"tcp/127.0.0.1:{port}",), shared_memory=False)) as bus:
        orch = Orchestrator(
            cfg, bus, Keys(robot="snap"), ScriptedRecognizer([]), ScriptedSegmenter({})
        )
        # The orchestrator's own restore step (run() calls it first), alone, with the
        # service's own publisher (it republishes the restored slope).
        publisher = MapPublisher(orch.rt)
        try:
            assert MapPersistence(orch.rt, publisher).restore()
        finally:
            publisher.close()
        assert orch.map.spec == snap.spec
        layers = {k: np.array(v) for k, v in orch.map.layers.items()}
        fresh = Orchestrator(
            cfg, bus, Keys(robot="snap2"), ScriptedRecognizer([]), ScriptedSegmenter({})
        )
        stop = asyncio.Event()
        task = asyncio.create_task(fresh.run(stop))
        assert await eventually(lambda: fresh.stats["snapshots_restored"] == 1, timeout_s=30.0)
        stop.set()
        await task
    assert fresh.map.spec == snap.spec
    assert set(layers) == set(snap.layers), (sorted(layers), sorted(snap.layers))
    for name, stored in snap.layers.items():
        restored = layers[name]
        assert restored.dtype == stored.dtype, name
        assert restored.shape == stored.shape, name
        assert np.array_equal(restored, stored, equal_nan=stored.dtype.kind == "f"), name
