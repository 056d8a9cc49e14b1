"""The orchestrator: wires the pipelines on one bus and runs them until stopped.

Each concurrent job is one small class that owns its inputs and outputs:

* :class:`~service.pipelines.tf.TfListener`: ``tf``, ``tf_static`` -> pose buffer;
* :class:`~service.pipelines.geometry.GeometryPipeline`: LiDAR -> slope window;
* :class:`~service.pipelines.camera.CameraPairing`: colour + depth -> newest frame;
* :class:`~service.pipelines.friction.FrictionPipeline`: frame -> segmentation -> friction;
* :class:`~service.pipelines.vlm.VlmScheduler`: when to ask the VLM (improved mode);
* :class:`~service.pipelines.paper.PaperPipeline`: the paper's one-image loop (paper mode);
* :class:`~service.pipelines.fusion.FusionPipeline`: dirty windows -> traversability;
* :class:`~service.pipelines.slip.SlipPipeline`: wheel odometry + pose -> learnt mu,
  shared with the fleet through :class:`~service.fleet.link.FleetLink` (``learning.fleet``);
* :class:`~service.pipelines.publish.MapPublisher`: every ``map/*`` grid;
* :class:`~service.pipelines.health.HealthReporter`, :class:`~service.pipelines.health.Explainer`;
* :class:`~service.pipelines.persistence.MapPersistence`: snapshots, restored at start.

All run on one event loop; the map has one writer per layer. Bad messages
are counted (``stats``) and skipped; nothing already in the map is lost. A
task that fails on anything else stops the service (exit status 1), so a
supervisor restarts it rather than serve a map that silently stopped.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import sys
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np

from schemas.codec import decode, encode
from schemas.messages import DepthImage, Image, PointCloud
from service.friction_cache import FrictionCache, cache_from_config
from service.pipelines.camera import CameraPairing
from service.pipelines.context import (
    Runtime,
    map_params_from_config,
    pose_buffer_from_config,
    tile_store_from_config,
)
from service.pipelines.friction import FrictionPipeline
from service.pipelines.fusion import FusionPipeline
from service.pipelines.geometry import GeometryPipeline
from service.pipelines.health import Explainer, HealthReporter
from service.pipelines.paper import PaperPipeline
from service.pipelines.persistence import MapPersistence
from service.pipelines.planning import Planner
from service.pipelines.publish import MapPublisher
from service.pipelines.slip import SLIP_COUNTERS, SlipPipeline
from service.pipelines.tf import TfListener
from service.pipelines.vlm import VlmScheduler
from service.runtime.bus import Bus
from service.runtime.config import ServiceConfig
from service.runtime.keys import Keys
from service.runtime.poses import PoseBuffer
from workers.friction import CameraIntrinsics
from workers.perception.protocols import MaterialRecognizer, Segmenter
from workers.terrain_map import TerrainMap

__all__ = ["Orchestrator", "OrchestratorError"]

log = logging.getLogger(__name__)

#: Counters every health message shows, even before they first count.
COUNTERS = (
    "scans", "frames_camera", "frames_segmented", "frames_skipped", "vlm_requests",
    "vlm_failures", "seg_failures", "trav_updates", "bad_messages", "bad_frames", "no_pose",
    "nonfinite_points", "clock_jumps", "explain_queries", "errors", "poses_refused",
    "pose_relocalised", *SLIP_COUNTERS,
)  # fmt: skip


class OrchestratorError(RuntimeError):
    """A pipeline task failed on something other than a bad message."""


class Orchestrator:
    """Builds the runtime and the pipelines; ``run`` serves until ``stop`` is set."""

    def __init__(
        self,
        cfg: ServiceConfig,
        bus: Bus,
        keys: Keys,
        recognizer: MaterialRecognizer,
        segmenter: Segmenter,
        *,
        cache: FrictionCache | None = None,
        clock: Callable[[], float] = time.time,
        node: str = "travmap",
    ) -> None:
        self.cfg = cfg
        self.node = node
        self.recognizer = recognizer
        self.segmenter = segmenter
        if cache is None:
            cache = cache_from_config(cfg, now_s=clock())
        self.rt = Runtime(
            cfg=cfg,
            bus=bus,
            keys=keys,
            map=TerrainMap(map_params_from_config(cfg), store=tile_store_from_config(cfg)),
            poses=pose_buffer_from_config(cfg),
            cache=cache,
            spawn=self._spawn,
            clock=clock,
            stats=Counter(dict.fromkeys(COUNTERS, 0)),
        )
        self._tasks: set[asyncio.Task[Any]] = set()
        self._stop: asyncio.Event | None = None
        self._failure: tuple[str, BaseException] | None = None

    # The runtime's state, for callers and tests.
    @property
    def stats(self) -> Counter[str]:
        return self.rt.stats

    @property
    def map(self) -> TerrainMap:
        return self.rt.map

    @property
    def cache(self) -> FrictionCache:
        return self.rt.cache

    @property
    def poses(self) -> PoseBuffer:
        return self.rt.poses

    # -- life cycle ---------------------------------------------------------------
    def warm_up(self) -> None:
        """Run every kernel once on a throwaway map, so the first real scan does not
        pay for loading (or, on a fresh checkout, compiling) the numba kernels.

        The inputs are the wire's: float32 clouds that decode as read-only views
        (numba compiles a specialisation per dtype and writability), and writable
        copies, which a cloud becomes once its NaN points are dropped.
        """
        scratch = TerrainMap(self.rt.map.params)
        rng = np.random.default_rng(0)
        pts = np.column_stack([rng.uniform(-3, 3, (2000, 2)), rng.normal(0, 0.01, 2000) - 1.0])
        pts[:200, 2] += 0.5  # a step, so the vertical-face filter runs too
        T = np.eye(4)
        T[2, 3] = 1.0
        cloud = PointCloud(stamp_ns=0, frame="warm-up", xyz=pts.astype(np.float32), fields={})
        wire = decode(encode(cloud), PointCloud).xyz
        for xyz in (wire, wire.copy(), pts):
            scratch.integrate_scan(xyz, T, 0.0)
        intr = CameraIntrinsics(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)
        T_c = np.eye(4)
        T_c[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking down from 1 m
        T_c[2, 3] = 1.0
        depth = decode(
            encode(DepthImage(stamp_ns=0, frame="warm-up", data=np.ones((48, 64), np.float32))),
            DepthImage,
        ).metres()
        scratch.integrate_friction(
            masks=np.ones((1, 48, 64), bool), confidences=np.array([0.9], np.float32),
            material_ids=np.array([0]), mu=np.array([0.5]), depth=depth,
            intrinsics=intr, T_w_c=T_c, stamp_s=0.0,
        )  # fmt: skip
        scratch.update_traversability(scratch.take_dirty())

    async def run(self, stop: asyncio.Event) -> None:
        rt = self.rt
        k, sv, bus = rt.keys, self.cfg.service, rt.bus
        t0 = time.perf_counter()
        self.warm_up()
        log.info("kernels warm in %.2f s", time.perf_counter() - t0)
        publisher = MapPublisher(rt)
        tf = TfListener(rt)
        fusion = FusionPipeline(rt, publisher)
        # With no fusion rate cap a scan's grid is fused in the scan's own lock hold.
        geometry = GeometryPipeline(
            rt, publisher, fusion if self.cfg.trav.publish_min_interval_s == 0 else None
        )
        camera = CameraPairing(rt)
        vlm = VlmScheduler(rt, self.recognizer)
        friction = FrictionPipeline(rt, self.segmenter, camera, vlm, publisher)
        health = HealthReporter(
            rt, self.node, publisher, vlm, segmenter=self.segmenter, recognizer=self.recognizer
        )
        persistence = MapPersistence(rt, publisher)
        persistence.restore()
        bus.queryable(k.map_explain, Explainer(rt))
        Planner.warm_up()
        bus.queryable(k.map_plan, Planner.for_runtime(rt))
        cam_q = max(2, sv.camera_queue)
        spawn = self._spawn
        spawn(tf.run(bus.subscribe(k.tf, maxsize=256), static=False), "tf")
        spawn(tf.run(bus.subscribe(k.tf_static, maxsize=16), static=True), "tf-static")
        spawn(geometry.run(bus.subscribe(k.lidar, maxsize=sv.lidar_queue)), "geometry")
        spawn(camera.run_images(bus.subscribe(k.camera_color, maxsize=cam_q), Image), "color")
        spawn(camera.run_images(bus.subscribe(k.camera_depth, maxsize=cam_q), DepthImage), "depth")
        spawn(camera.run_info(bus.subscribe(k.camera_info, maxsize=2)), "camera-info")
        spawn(fusion.run(), "fusion")
        if rt.cache.learning is not None:
            await self._start_learning(rt.cache.learning)
        spawn(health.run(), "health")
        if persistence.path is not None:
            spawn(persistence.run(), "snapshots")
        if sv.mode == "paper":
            spawn(PaperPipeline(camera, vlm, friction).run(), "paper")
        else:
            for n in range(self.cfg.segmenter.max_in_flight):
                spawn(friction.run(), f"friction-{n}")
        self._stop = stop
        # Kernels run in worker threads; their Python glue holds the GIL for up to
        # the switch interval at a time (5 ms by default), which the loop feels.
        switch = sys.getswitchinterval()
        sys.setswitchinterval(min(switch, 0.001))
        rt.lag.start()
        try:
            await stop.wait()
        finally:
            tasks = list(self._tasks)
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            await rt.lag.stop()
            sys.setswitchinterval(switch)
            await persistence.save()  # the last state, on an orderly stop
            await asyncio.to_thread(publisher.close)  # the last grids out, off the loop
            rt.scan_executor.shutdown(wait=False)
            if self.cfg.cache.path and len(rt.cache):
                with contextlib.suppress(OSError):
                    rt.cache.save(self.cfg.cache.path)
        if self._failure is not None:
            name, exc = self._failure
            msg = f"orchestrator task {name!r} failed: {exc}"
            raise OrchestratorError(msg) from exc

    async def _start_learning(self, params: Any) -> None:
        """Slip evidence from odometry; with ``learning.fleet``, shared with the other robots."""
        rt, k, spawn = self.rt, self.rt.keys, self._spawn
        link = None
        slip = SlipPipeline(rt, params, footprint_m=self.cfg.learning.footprint_m)
        if self.cfg.learning.fleet:
            from service.fleet.link import FleetLink

            def changed(names: set[str]) -> None:
                spawn(slip.refresh(names), "fleet-refresh")

            link = FleetLink(
                rt.bus, k, rt.cache, period_s=self.cfg.learning.fleet_period_s, on_change=changed
            )
            await link.start()
            fleet_link = link

            def report() -> None:
                fleet_link.publish(rt.clock())

            async def periodic() -> None:
                # Evidence throttled by the period is sent at the next tick.
                while True:
                    await asyncio.sleep(self.cfg.learning.fleet_period_s)
                    report()

            slip.on_evidence = report
            spawn(link.listen(), "fleet")
            spawn(periodic(), "fleet-reports")
        spawn(slip.run_odom(rt.bus.subscribe(k.odom, maxsize=256)), "odom")
        spawn(slip.run_cmd(rt.bus.subscribe(k.cmd_vel, maxsize=16)), "cmd-vel")

    def _spawn(self, coro: Awaitable[Any], name: str) -> None:
        async def guarded() -> None:
            try:
                await coro
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                # Per-message errors are handled inside the pipelines; reaching
                # here is a bug. Stop the service (exit status 1) so a supervisor
                # restarts it, rather than serve a map that silently stopped.
                log.exception("task %s failed; stopping", name)
                if self._failure is None:
                    self._failure = (name, exc)
                if self._stop is not None:
                    self._stop.set()

        task = asyncio.create_task(guarded(), name=name)
        self._tasks.add(task)
        # Finished tasks (one per VLM request) leave the set, so it stays bounded.
        task.add_done_callback(self._tasks.discard)
