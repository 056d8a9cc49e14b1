"""The running service survives what real robots send, on real Zenoh sessions on loopback.

One service (the real :class:`service.pipelines.Orchestrator`, the real
:class:`service.perception.PoolSegmenter`) and one robot session that
publishes exactly the messages a real robot's drivers would: organised LiDAR
clouds full of NaN, a bag loop that sends time backwards, camera frames in
mono8 or empty. The segmentation worker is the real
:class:`service.perception.SegmentWorker` behind the real
queryable; the model behind it is scripted to reply like a buggy remote one
(masks at another size, a prompt missing, a confidence just above 1). Each
fault must be counted and skipped, and the service must keep mapping.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from schemas.codec import decode, encode
from schemas.messages import CameraInfo, DepthImage, GridMap, Health, Image, PointCloud, Transform
from service.cli.demo import free_port
from service.friction_cache import FrictionCache
from service.perception import PoolSegmenter as ZenohSegmenter
from service.perception import SegmentWorker as SegmentationWorker
from service.pipelines import Orchestrator
from service.runtime.bus import Bus, BusConfig
from service.runtime.config import ServiceConfig
from service.runtime.keys import Keys
from tests.conftest import eventually
from workers.perception.errors import VLMError
from workers.perception.fake import ScriptedRecognizer
from workers.perception.protocols import MaterialAnswer, MaterialGuess, SegmentationOutput

S = 1_000_000_000
H, W = 48, 64  # camera pixels
RINGS, COLUMNS = 16, 360  # an organised LiDAR cloud (Ouster-like rows x columns)
CAMERA_K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])


def _organised_ground_scan(rng: np.random.Generator, *, nan_rows: int) -> npt.NDArray[np.float32]:
    """(RINGS * COLUMNS, 3) lidar-frame points on flat ground 1 m below; the top
    ``nan_rows`` rings see the sky: NaN, as organised drivers mark "no return"."""
    az = np.linspace(-np.pi, np.pi, COLUMNS, endpoint=False)
    rng_m = np.linspace(0.8, 6.0, RINGS)[:, None] + rng.uniform(0, 0.05, (RINGS, COLUMNS))
    xyz = np.stack(
        [rng_m * np.cos(az), rng_m * np.sin(az), np.full_like(rng_m, -1.0)], axis=-1
    ).astype(np.float32)
    xyz[RINGS - nan_rows :] = np.nan
    return xyz.reshape(-1, 3)


class ScriptedRemoteSegmenter:
    """A segmentation model whose replies go wrong as a remote worker's do.

    ``script``: per call, one of ``good``, ``small`` (masks at half size),
    ``drop_prompt`` (one prompt and its mask missing), ``conf_above_1``.
    The replies are built without validation, as a buggy worker sends them.
    """

    def __init__(self, script: Sequence[str]) -> None:
        self.script = list(script)
        self.calls = 0

    async def segment(
        self, rgb: npt.NDArray[np.uint8], prompts: Sequence[str], *, stamp_ns: int = 0
    ) -> SegmentationOutput:
        kind = self.script[min(self.calls, len(self.script) - 1)]
        self.calls += 1
        k, (h, w) = len(prompts), rgb.shape[:2]
        names = tuple(prompts)
        conf = np.full(k, 0.9, np.float32)
        if kind == "small":
            h, w = h // 2, w // 2
        elif kind == "drop_prompt":
            names, k = names[:-1], k - 1
            conf = conf[:k]
        elif kind == "conf_above_1":
            conf[:] = np.nextafter(np.float32(1.0), np.float32(2.0))
        out = object.__new__(SegmentationOutput)
        object.__setattr__(out, "prompts", names)
        object.__setattr__(out, "masks", np.ones((k, h, w), np.bool_))
        object.__setattr__(out, "confidences", conf)
        object.__setattr__(out, "latency_s", 0.0)
        return out

    async def aclose(self) -> None:
        return None


@dataclass
class Robot:
    """The robot's session: publishes sensor messages like its drivers would."""

    bus: Bus
    keys: Keys
    pubs: dict[str, Any] = field(default_factory=dict)
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))

    def __post_init__(self) -> None:
        k = self.keys
        for name, key in (
            ("tf", k.tf), ("tf_static", k.tf_static), ("lidar", k.lidar),
            ("color", k.camera_color), ("depth", k.camera_depth), ("info", k.camera_info),
        ):  # fmt: skip
            self.pubs[name] = self.bus.publisher(key, congestion="block")

    def mounts(self) -> None:
        cam = np.eye(4)
        cam[:3, :3] = np.diag([1.0, -1.0, -1.0])  # optical frame looking straight down
        for child, T in (("lidar", np.eye(4)), ("camera", cam)):
            self.pubs["tf_static"].put(
                encode(Transform(stamp_ns=0, parent="base_link", child=child, matrix=T))
            )

    def pose(self, stamp_ns: int, x: float) -> None:
        T = np.eye(4)
        T[0, 3], T[2, 3] = x, 1.0
        self.pubs["tf"].put(
            encode(Transform(stamp_ns=stamp_ns, parent="map", child="base_link", matrix=T))
        )

    def scan(self, stamp_ns: int, *, nan_rows: int = 6, all_nan: bool = False) -> None:
        xyz = _organised_ground_scan(self.rng, nan_rows=RINGS if all_nan else nan_rows)
        msg = PointCloud(stamp_ns=stamp_ns, frame="lidar", xyz=xyz, fields={})
        self.pubs["lidar"].put(encode(msg))

    def frame(
        self, stamp_ns: int, *, encoding: str = "rgb8", shape: tuple[int, int] = (H, W)
    ) -> None:
        h, w = shape
        self.pubs["info"].put(
            encode(
                CameraInfo(
                    stamp_ns=stamp_ns, frame="camera", width=W, height=H, K=CAMERA_K,
                    distortion_model="none", D=np.zeros(0),
                )
            )
        )  # fmt: skip
        data = np.full((h, w) if encoding == "mono8" else (h, w, 3), 128, np.uint8)
        self.pubs["color"].put(
            encode(Image(stamp_ns=stamp_ns, frame="camera", encoding=encoding, data=data))  # type: ignore[arg-type]
        )
        depth = np.ones((H, W), np.float32)
        self.pubs["depth"].put(encode(DepthImage(stamp_ns=stamp_ns, frame="camera", data=depth)))


@dataclass
class Service:
    orch: Orchestrator
    robot: Robot
    grids: list[GridMap]
    health: list[Health]
    worker: SegmentationWorker
    task: asyncio.Task[None]


def _config(**service: Any) -> ServiceConfig:
    return ServiceConfig().replace(
        service={"health_period_s": 0.2, "pose_wait_s": 0.5, **service},
        vlm={"min_interval_s": 0.1, "stale_s": 0.3},
        segmenter={"max_in_flight": 1, "timeout_s": 2.0},
    )


@contextlib.asynccontextmanager
async def running(
    segmenter: ScriptedRemoteSegmenter,
    cfg: ServiceConfig | None = None,
    *,
    vlm_fails: bool = False,
) -> AsyncIterator[Service]:
    cfg = cfg or _config()
    keys = Keys()
    ep = f"tcp/127.0.0.1:{free_port()}"
    # The VLM already named the ground: segmentation runs from the first frame.
    cache = FrictionCache()
    answer = MaterialAnswer(
        materials=(MaterialGuess(name="concrete", mu=0.7, confidence=0.9),),
        latency_s=0.0,
        model="scripted",
    )
    recognizer = ScriptedRecognizer(
        [VLMError("HTTP 503") if vlm_fails else answer], repeat_last=True
    )
    async with (
        Bus.open(BusConfig(listen=(ep,), shared_memory=False)) as sbus,
        Bus.open(BusConfig(connect=(ep,), shared_memory=False)) as rbus,
    ):
        orch = Orchestrator(
            cfg, sbus, keys, recognizer, ZenohSegmenter(sbus, keys, timeout_s=2.0), cache=cache
        )
        if not vlm_fails:
            cache.update(answer, orch.rt.clock())
        worker = SegmentationWorker(rbus, keys, segmenter)
        worker.start()
        grids: list[GridMap] = []
        health: list[Health] = []
        trav = rbus.subscribe(keys.map_traversability, maxsize=512)
        hsub = rbus.subscribe(keys.health("travmap"), maxsize=512)

        async def watch() -> None:
            async def g() -> None:
                async for s in trav:
                    grids.append(decode(s.payload, GridMap))

            async def h() -> None:
                async for s in hsub:
                    health.append(decode(s.payload, Health))

            await asyncio.gather(g(), h())

        stop = asyncio.Event()
        task = asyncio.create_task(orch.run(stop))
        watcher = asyncio.create_task(watch())
        robot = Robot(rbus, keys)
        assert await eventually(lambda: bool(health), timeout_s=20.0)  # kernels warm
        robot.mounts()
        try:
            yield Service(orch, robot, grids, health, worker, task)
        finally:
            stop.set()
            await asyncio.wait_for(task, 10.0)  # raises OrchestratorError if a task died
            watcher.cancel()
            await asyncio.gather(watcher, return_exceptions=True)


async def _drive(svc: Service, t0_s: float, n: int, *, frames: bool = True, **scan: Any) -> None:
    """``n`` steps of 0.1 s from ``t0_s``: pose, scan, and (optionally) a camera frame."""
    for k in range(n):
        stamp = int((t0_s + 0.1 * k) * S)
        svc.robot.pose(stamp, x=0.05 * k)
        svc.robot.scan(stamp, **scan)
        if frames:
            svc.robot.frame(stamp)
        await asyncio.sleep(0.1)


@pytest.mark.timeout(90)
async def test_organised_clouds_full_of_nan_are_mapped_not_fatal() -> None:
    # Regression: counting the NaN points raised KeyError('nonfinite_points') and
    # the geometry task's failure stopped the service on the first organised scan.
    async with running(ScriptedRemoteSegmenter(["good"])) as svc:
        await _drive(svc, 100.0, 10, frames=False, nan_rows=6)
        for k in range(3):  # a scan that is all "no return" (covered lens, sky only)
            svc.robot.pose(int((102.0 + k) * S), x=0.0)
            svc.robot.scan(int((102.0 + k) * S), all_nan=True)
        await _drive(svc, 103.0, 5, frames=False, nan_rows=6)
        stats = svc.orch.stats
        assert await eventually(lambda: stats["scans"] >= 12, timeout_s=5.0), dict(stats)
        assert stats["nonfinite_points"] >= 12 * 6 * COLUMNS
        assert stats["bad_messages"] >= 1  # the all-NaN scans: counted, skipped
        assert not svc.task.done()
        # The finite points were mapped: slope known around the robot.
        assert int(np.isfinite(svc.orch.map.layers["alpha"]).sum()) > 200
        assert await eventually(lambda: bool(svc.grids), timeout_s=5.0)


@pytest.mark.timeout(90)
async def test_perception_faults_are_counted_and_skipped_at_the_seam() -> None:
    seg = ScriptedRemoteSegmenter(["small", "drop_prompt", "conf_above_1", "good"])
    async with running(seg) as svc:
        stats = svc.orch.stats
        t = 100.0
        # Each bad reply: counted, and the next frame is segmented again.
        for want in (1, 2, 3):
            await _drive(svc, t, 3)
            t += 0.3
            assert await eventually(lambda w=want: stats["seg_failures"] >= w, timeout_s=5.0), dict(
                stats
            )
        await _drive(svc, t, 5)
        t += 0.5
        assert await eventually(lambda: stats["frames_segmented"] >= 1, timeout_s=5.0)
        assert stats["seg_failures"] == 3
        # Images perception cannot use: mono8, empty, depth at another size.
        before = stats["frames_camera"]
        for k, (enc, shape) in enumerate((("mono8", (H, W)), ("rgb8", (0, 0)), ("rgb8", (24, 32)))):
            stamp = int((t + 0.1 * k) * S)
            svc.robot.pose(stamp, x=0.0)
            svc.robot.frame(stamp, encoding=enc, shape=shape)
            await asyncio.sleep(0.1)
        assert await eventually(lambda: stats["bad_frames"] >= 3, timeout_s=5.0), dict(stats)
        assert stats["frames_camera"] >= before + 3
        segmented = stats["frames_segmented"]
        await _drive(svc, t + 1.0, 5)
        assert await eventually(lambda: stats["frames_segmented"] > segmented, timeout_s=5.0)
        assert not svc.task.done()
        # The friction that did get in is on the map, as 0.7 (concrete) says.
        L = svc.orch.map.layers
        assert np.isfinite(L["fric_o"]).any()


@pytest.mark.timeout(90)
async def test_time_going_backwards_is_detected_and_the_map_keeps_updating() -> None:
    # A bag loop: 3 s of data at t = 100 s, then the stamps start over at 1 s.
    async with running(ScriptedRemoteSegmenter(["good"])) as svc:
        stats = svc.orch.stats
        await _drive(svc, 100.0, 30)
        assert await eventually(lambda: stats["frames_segmented"] >= 3, timeout_s=5.0)
        scans, segmented, no_pose = stats["scans"], stats["frames_segmented"], stats["no_pose"]
        await _drive(svc, 1.0, 30)
        assert await eventually(lambda: stats["scans"] >= scans + 25, timeout_s=5.0), dict(stats)
        assert stats["clock_jumps"] >= 3  # tf, camera pairing, grid stamp
        assert svc.orch.poses.jumps == 1
        assert stats["no_pose"] - no_pose <= 2  # the new time line is posed at once
        # Camera pairing follows the new time line (it used to delete each new frame).
        assert await eventually(lambda: stats["frames_segmented"] > segmented + 3, timeout_s=5.0)
        # The grid stamp follows it too (it used to freeze at the old newest).
        assert await eventually(lambda: svc.grids[-1].stamp_ns < 10 * S, timeout_s=5.0)
        assert svc.grids[-1].stamp_ns >= 3 * S


@pytest.mark.timeout(90)
async def test_health_follows_the_counters() -> None:
    cfg = _config(health_pose_timeout_s=0.6, health_window_s=1.0)
    seg = ScriptedRemoteSegmenter(["good"])
    async with running(seg, cfg) as svc:

        def reasons() -> set[str]:
            return {k for k in svc.health[-1].gauges if k.startswith("degraded_")}

        # Poses flow, segmentation works: ok (checked while the robot drives).
        driving = asyncio.create_task(_drive(svc, 100.0, 30))
        assert await eventually(lambda: svc.health[-1].status == "ok", timeout_s=3.0), svc.health[
            -1
        ]
        await driving
        # The robot goes quiet: no poses.
        assert await eventually(
            lambda: svc.health[-1].status == "degraded" and reasons() == {"degraded_no_pose"},
            timeout_s=5.0,
        ), svc.health[-1]
        # It comes back, and the segmenter starts failing: degraded for that reason only.
        seg.script = ["small"]
        driving = asyncio.create_task(_drive(svc, 104.0, 30))
        assert await eventually(
            lambda: reasons() == {"degraded_segmentation_failing"}, timeout_s=3.0
        ), svc.health[-1]
        assert svc.health[-1].status == "degraded"
        await driving


@pytest.mark.timeout(90)
async def test_a_failing_vlm_degrades_health_and_its_tasks_do_not_pile_up() -> None:
    cfg = _config(health_window_s=1.0)
    async with running(ScriptedRemoteSegmenter(["good"]), cfg, vlm_fails=True) as svc:
        stats = svc.orch.stats
        await _drive(svc, 100.0, 30)
        assert await eventually(lambda: stats["vlm_failures"] >= 5, timeout_s=5.0), dict(stats)
        last = svc.health[-1]
        assert last.status == "degraded"
        assert "degraded_vlm_failing" in last.gauges
        # One task per VLM request, each pruned when done: the set stays small.
        assert len(svc.orch._tasks) <= 12, len(svc.orch._tasks)
        # Geometry goes on regardless.
        assert stats["scans"] >= 20


@pytest.mark.timeout(90)
async def test_a_map_at_its_extent_cap_is_degraded_health() -> None:
    # 4 m x 4 m at most; the LiDAR sees 6 m around: the map cannot grow.
    cfg = _config().replace(grid={"tile_cells": 16, "max_extent_m": 4.0})
    async with running(ScriptedRemoteSegmenter(["good"]), cfg) as svc:
        await _drive(svc, 100.0, 10)
        assert await eventually(
            lambda: "degraded_map_at_extent_cap" in svc.health[-1].gauges, timeout_s=5.0
        ), svc.health[-1]
        assert svc.health[-1].status == "degraded"


@pytest.mark.timeout(60)
async def test_scans_that_add_no_cells_leave_nothing_pending(bus: Bus) -> None:
    # Regression: every scan queued its reception time for the next grid's latency,
    # but a scan that changed no cell never caused a grid: the list grew for ever.
    from service.pipelines.context import Runtime, map_params_from_config
    from service.pipelines.geometry import GeometryPipeline
    from service.pipelines.publish import MapPublisher
    from service.runtime.poses import PoseBuffer
    from workers.terrain_map import TerrainMap

    cfg = _config()
    rt = Runtime(
        cfg=cfg, bus=bus, keys=Keys(), map=TerrainMap(map_params_from_config(cfg)),
        poses=PoseBuffer(), cache=FrictionCache(), spawn=lambda coro, name: None,
    )  # fmt: skip
    rt.poses.add("map", "lidar", 0, np.eye(4), static=True)
    publisher = MapPublisher(rt)
    geometry = GeometryPipeline(rt, publisher)
    far = np.full((500, 3), 500.0, np.float32)  # beyond max_range_m: no cell changes
    for k in range(200):
        msg = PointCloud(stamp_ns=k * S // 10, frame="lidar", xyz=far, fields={})
        window = await geometry.process(msg, sent_ns=k)
        assert window is not None
        assert window.empty
    assert rt.stats["scans_empty"] == 200  # counted apart, and nothing pending
    assert len(publisher._pending_scans) == 0
