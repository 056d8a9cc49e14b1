"""The orchestrator: asyncio tasks that turn sensor frames into published grids.

Tasks (all on one event loop; CPU work is a few milliseconds per message):

* **poses**: ``tf`` and ``tf_static`` -> :class:`service.poses.PoseBuffer`.
* **geometry**: every LiDAR scan -> pose lookup -> moments and slope refit of
  the touched cells -> fusion signalled. Never awaits perception.
* **camera**: pairs colour and depth by stamp, keeps only the newest frame.
* **friction** (improved): the newest frame is segmented with the friction
  cache's prompts at the segmenter's own rate, projected and fused.
* **VLM scheduler** (improved): asks the VLM only when the cache is empty, the
  robot moved, ground pixels are unexplained, the colours changed, or the
  answer is stale; at most ``vlm.max_in_flight`` requests; it only ever writes
  into the cache.
* **paper** (``--mode paper``): one image at a time — VLM, then segmentation,
  then projection — skipping frames that arrive meanwhile, as in the paper.
* **fusion**: on any change, recomputes traversability and interpolation over
  the changed window and publishes ``map/traversability``, at most every
  ``trav.publish_min_interval_s``; ``map/friction`` and ``map/confidence``
  follow at their own capped rates, and the geometry worker publishes
  ``map/slope`` after each scan (capped at ``service.slope_publish_hz``).
* **explain** queryable and **health** publisher.

Bad messages are counted (``stats``) and skipped; nothing already in the map
is lost.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import math
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.codec import decode, encode, publish_time, read_publish_time
from schemas.errors import SchemaError
from schemas.messages import (
    CameraInfo,
    CellExplanationMsg,
    CellQuery,
    DepthImage,
    GridMap,
    Health,
    Image,
    MaterialEstimate,
    MaterialInfo,
    PointCloud,
    Transform,
)
from service.bus import Bus, Sample
from service.config import ServiceConfig
from service.friction_cache import FrictionCache
from service.keys import Keys
from service.poses import PoseBuffer
from workers.friction import CameraIntrinsics, FrictionParams
from workers.geometry import SlopeParams
from workers.grid import Window
from workers.perception.errors import PerceptionError
from workers.perception.protocols import MaterialRecognizer, SegmentationOutput, Segmenter
from workers.terrain_map import MapParams, TerrainMap
from workers.traversability import TravParams, to_occupancy_int8
from workers.vertical import VerticalParams

__all__ = ["CameraFrame", "Orchestrator", "OrchestratorError", "map_params_from_config"]

log = logging.getLogger(__name__)


class OrchestratorError(RuntimeError):
    """A worker task failed on something other than a bad message."""


def map_params_from_config(cfg: ServiceConfig) -> MapParams:
    """The map's kernels as configured. ``service.mode = "paper"`` is the paper's
    method throughout: plain 3x3 moment fusion, every LiDAR point in the planes,
    every masked pixel projected (no vertical-face filter, no surface check)."""
    g, f, t = cfg.geometry, cfg.friction, cfg.trav
    paper = cfg.service.mode == "paper"
    return MapParams(
        resolution=cfg.grid.resolution,
        tile_cells=cfg.grid.tile_cells,
        max_extent_m=cfg.grid.max_extent_m,
        frame=cfg.grid.frame,
        slope=SlopeParams(
            alpha_max_rad=g.alpha_max_rad,
            neighbour_radius=g.neighbour_radius,
            min_points=g.min_points,
            max_weight=g.max_weight,
            fusion_max_dz=math.inf if paper else g.fusion_max_dz,
            min_spread_cells=g.min_spread_cells,
        ),
        vertical=None if paper or not g.vertical_filter else VerticalParams(),
        surface_check=not paper and f.surface_check,
        friction=FrictionParams(
            mu_max=f.mu_max,
            d_max=f.d_max,
            conf_eps=f.conf_eps,
            pixel_stride=f.pixel_stride,
            surface_tol=f.surface_tol,
        ),
        trav=TravParams(mu_max=f.mu_max, alpha_max_rad=g.alpha_max_rad, mu_default=t.mu_default),
        interpolation=t.interpolation,
        interp_radius=t.interp_radius,
    )


@dataclass(frozen=True, slots=True)
class CameraFrame:
    """One colour+depth pair with everything needed to project it."""

    stamp_ns: int
    rgb: npt.NDArray[np.uint8]
    depth: npt.NDArray[np.float32]
    intrinsics: CameraIntrinsics
    T_w_c: npt.NDArray[np.float64]
    recv_s: float


def _histogram(rgb: npt.NDArray[np.uint8]) -> npt.NDArray[np.float64]:
    """A coarse, normalised joint colour histogram of the lower (ground) half."""
    lower = rgb[rgb.shape[0] // 2 :: 4, ::4].reshape(-1, 3) // 64
    idx = lower[:, 0].astype(np.int64) * 16 + lower[:, 1] * 4 + lower[:, 2]
    h: npt.NDArray[np.float64] = np.bincount(idx, minlength=64).astype(np.float64)
    return h / max(float(h.sum()), 1.0)


class Orchestrator:
    """Runs the service's tasks on one bus until ``stop`` is set."""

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
        self.bus = bus
        self.keys = keys
        self.recognizer = recognizer
        self.segmenter = segmenter
        self.clock = clock
        self.node = node
        c = cfg.cache
        self.cache = cache or FrictionCache(
            continuity="paper" if cfg.service.mode == "paper" else c.continuity,
            mu_window=1 if cfg.service.mode == "paper" else c.mu_window,
            max_prompts=c.max_prompts,
            stale_s=c.stale_s,
        )
        self.map = TerrainMap(map_params_from_config(cfg))
        self.poses = PoseBuffer(
            horizon_s=cfg.service.pose_buffer_s, tolerance_s=cfg.service.pose_tolerance_s
        )
        self.stats: dict[str, int] = {
            "scans": 0,
            "frames_camera": 0,
            "frames_segmented": 0,
            "frames_skipped": 0,
            "vlm_requests": 0,
            "vlm_failures": 0,
            "seg_failures": 0,
            "trav_updates": 0,
            "bad_messages": 0,
            "no_pose": 0,
            "explain_queries": 0,
            "errors": 0,
        }
        self._fusion_wake = asyncio.Event()
        self._pose_arrived = asyncio.Event()
        self._frame_wake = asyncio.Event()
        self._latest: CameraFrame | None = None
        self._latest_seq = 0
        self._color: dict[int, Image] = {}
        self._depth: dict[int, DepthImage] = {}
        self._info: CameraInfo | None = None
        self._newest_scan_ns = 0
        self._vlm_in_flight = 0
        self._vlm_last_s = -1e9
        self._vlm_last_pos: npt.NDArray[np.float64] | None = None
        self._vlm_last_hist: npt.NDArray[np.float64] | None = None
        self._unexplained = 0.0
        self._seq = 0
        self._last_pub: dict[str, float] = {}
        # Reception times of scans not yet in a published grid, and the last
        # latencies (ms) from reception to publication, for health.
        self._pending_scans: list[int] = []
        self._latency_ms: deque[float] = deque(maxlen=500)
        self._friction_changed = False
        self._tasks: list[asyncio.Task[Any]] = []
        self._stop: asyncio.Event | None = None
        self._failure: tuple[str, BaseException] | None = None
        self._pubs: dict[str, Any] = {}

    # -- life cycle ---------------------------------------------------------------
    def warm_up(self) -> None:
        """Run every kernel once on a throwaway map, so the first real scan does not
        pay for loading (or, on a fresh checkout, compiling) the numba kernels."""
        scratch = TerrainMap(self.map.params)
        rng = np.random.default_rng(0)
        pts = np.column_stack([rng.uniform(-3, 3, (2000, 2)), rng.normal(0, 0.01, 2000)])
        pts[:200, 2] += 0.5  # a step, so the vertical-face filter runs too
        T = np.eye(4)
        T[2, 3] = 1.0
        scratch.integrate_scan(pts - [0, 0, 1.0], T, 0.0)
        intr = CameraIntrinsics(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)
        T_c = np.eye(4)
        T_c[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking down from 1 m
        T_c[2, 3] = 1.0
        scratch.integrate_friction(
            masks=np.ones((1, 48, 64), bool), confidences=np.array([0.9], np.float32),
            material_ids=np.array([0]), mu=np.array([0.5]), depth=np.ones((48, 64), np.float32),
            intrinsics=intr, T_w_c=T_c, stamp_s=0.0,
        )  # fmt: skip
        scratch.update_traversability(scratch.take_dirty())

    async def run(self, stop: asyncio.Event) -> None:
        k = self.keys
        t0 = time.perf_counter()
        self.warm_up()
        log.info("kernels warm in %.2f s", time.perf_counter() - t0)
        for key in (k.map_traversability, k.map_slope, k.map_friction, k.map_confidence):
            self._pubs[key] = self.bus.publisher(key, congestion="block")
        self._pubs["health"] = self.bus.publisher(k.health(self.node), congestion="drop")
        self._pubs["materials"] = self.bus.publisher(k.perception_materials, congestion="block")
        sv = self.cfg.service
        subs = {
            "tf": self.bus.subscribe(k.tf, maxsize=256),
            "tf_static": self.bus.subscribe(k.tf_static, maxsize=16),
            "lidar": self.bus.subscribe(k.lidar, maxsize=sv.lidar_queue),
            "color": self.bus.subscribe(k.camera_color, maxsize=max(2, sv.camera_queue)),
            "depth": self.bus.subscribe(k.camera_depth, maxsize=max(2, sv.camera_queue)),
            "info": self.bus.subscribe(k.camera_info, maxsize=2),
        }
        self._subs = subs
        self.bus.queryable(k.map_explain, self._explain)
        spawn = self._spawn
        spawn(self._tf_loop(subs["tf"], static=False), "tf")
        spawn(self._tf_loop(subs["tf_static"], static=True), "tf-static")
        spawn(self._lidar_loop(subs["lidar"]), "geometry")
        spawn(self._camera_loop(subs["color"], "color"), "camera-color")
        spawn(self._camera_loop(subs["depth"], "depth"), "camera-depth")
        spawn(self._info_loop(subs["info"]), "camera-info")
        spawn(self._fusion_loop(), "fusion")
        spawn(self._health_loop(), "health")
        if sv.mode == "paper":
            spawn(self._paper_loop(), "paper")
        else:
            for n in range(self.cfg.segmenter.max_in_flight):
                spawn(self._friction_loop(), f"friction-{n}")
            spawn(self._vlm_scheduler(), "vlm-scheduler")
        self._stop = stop
        try:
            await stop.wait()
        finally:
            for t in self._tasks:
                t.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            if self.cfg.cache.path and len(self.cache):
                with contextlib.suppress(OSError):
                    self.cache.save(self.cfg.cache.path)
        if self._failure is not None:
            name, exc = self._failure
            msg = f"orchestrator task {name!r} failed: {exc}"
            raise OrchestratorError(msg) from exc

    def _spawn(self, coro: Awaitable[Any], name: str) -> None:
        async def guarded() -> None:
            try:
                await coro
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                # Per-message errors are handled inside the loops; reaching here is
                # a bug. Stop the service (exit status 1) so a supervisor restarts
                # it, rather than serve a map that silently stopped updating.
                log.exception("task %s failed; stopping", name)
                if self._failure is None:
                    self._failure = (name, exc)
                if self._stop is not None:
                    self._stop.set()

        self._tasks.append(asyncio.create_task(guarded(), name=name))

    def _counted(self, what: str, update: Callable[[], Window]) -> Window | None:
        """Apply one map update; a bad input (ValueError) or a bug is counted and
        logged, the map keeps what it had, and the worker goes on (None)."""
        try:
            return update()
        except ValueError as exc:
            self.stats["bad_messages"] += 1
            log.warning("skipping %s: %s", what, exc)
        except Exception:
            self.stats["errors"] += 1
            log.exception("%s failed", what)
        return None

    def _decode(self, sample: Sample, expect: type[Any]) -> Any:
        try:
            return decode(sample.payload, expect)
        except SchemaError as exc:
            self.stats["bad_messages"] += 1
            log.warning("skipping bad message on %s: %s", sample.key, exc)
            return None

    # -- inputs -------------------------------------------------------------------
    async def _tf_loop(self, sub: Any, *, static: bool) -> None:
        async for sample in sub:
            msg = self._decode(sample, Transform)
            if msg is None:
                continue
            try:
                self.poses.add(msg.parent, msg.child, msg.stamp_ns, msg.matrix, static=static)
                self._pose_arrived.set()
            except ValueError as exc:
                self.stats["bad_messages"] += 1
                log.warning("skipping bad transform: %s", exc)

    async def _lidar_loop(self, sub: Any) -> None:
        g = self.cfg.geometry
        async for sample in sub:
            msg = self._decode(sample, PointCloud)
            if msg is None:
                continue
            T = await self._wait_pose(msg.frame, msg.stamp_ns)
            if T is None:
                self.stats["no_pose"] += 1
                continue
            xyz = msg.xyz
            finite = np.isfinite(xyz).all(axis=1)
            if not finite.all():
                # Organized clouds mark "no return" with NaN: drop and count them.
                self.stats["nonfinite_points"] += int((~finite).sum())
                xyz = xyz[finite]
            window = self._counted(
                f"scan {msg.stamp_ns}",
                functools.partial(
                    self.map.integrate_scan,
                    xyz,
                    T,
                    msg.stamp_ns * 1e-9,
                    min_range=g.min_range_m,
                    max_range=g.max_range_m,
                ),
            )
            if window is None:
                continue
            self.stats["scans"] += 1
            sent = read_publish_time(sample.attachment)
            self._pending_scans.append(sent if sent is not None else sample.recv_ns)
            self._newest_scan_ns = max(self._newest_scan_ns, msg.stamp_ns)
            self._fusion_wake.set()
            # Let the fusion worker publish traversability first; slope is not on
            # the latency path.
            await asyncio.sleep(0)
            self._publish_slope(window)

    async def _info_loop(self, sub: Any) -> None:
        async for sample in sub:
            msg = self._decode(sample, CameraInfo)
            if msg is not None:
                self._info = msg

    async def _camera_loop(self, sub: Any, kind: str) -> None:
        async for sample in sub:
            msg = self._decode(sample, Image if kind == "color" else DepthImage)
            if msg is None:
                continue
            store = self._color if kind == "color" else self._depth
            store[msg.stamp_ns] = msg
            while len(store) > 4:
                del store[min(store)]
            await self._pair(msg.stamp_ns)

    async def _wait_pose(self, child: str, stamp_ns: int) -> npt.NDArray[np.float64] | None:
        """T_map_child at ``stamp_ns``, waiting up to ``pose_wait_s`` for its transform.

        As a tf2 message filter does: a sensor message and the pose of its
        stamp travel on different keys and may arrive in either order.
        """
        target = self.cfg.grid.frame
        deadline = time.monotonic() + self.cfg.service.pose_wait_s
        while True:
            T = self.poses.lookup(target, child, stamp_ns)
            remaining = deadline - time.monotonic()
            if T is not None or remaining <= 0:
                return T
            self._pose_arrived.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._pose_arrived.wait(), remaining)

    async def _pair(self, stamp_ns: int) -> None:
        color = self._color.get(stamp_ns)
        depth = self._depth.get(stamp_ns)
        if color is None or depth is None or self._info is None:
            return
        del self._color[stamp_ns], self._depth[stamp_ns]
        self.stats["frames_camera"] += 1
        T = await self._wait_pose(depth.frame, stamp_ns)
        if T is None:
            self.stats["no_pose"] += 1
            return
        rgb = color.data if color.encoding == "rgb8" else color.data[..., ::-1]
        info = self._info
        try:
            intr = CameraIntrinsics.from_matrix(info.K, info.width, info.height)
            metres = depth.metres()
        except ValueError as exc:
            self.stats["bad_messages"] += 1
            log.warning("skipping camera frame: %s", exc)
            return
        if self._latest is not None:
            self.stats["frames_skipped"] += 1  # replaced before anyone took it
        self._latest = CameraFrame(
            stamp_ns, np.ascontiguousarray(rgb), metres, intr, T, self.clock()
        )
        self._latest_seq += 1
        self._frame_wake.set()

    async def _next_frame(self) -> CameraFrame:
        while self._latest is None:
            self._frame_wake.clear()
            await self._frame_wake.wait()
        frame, self._latest = self._latest, None
        return frame

    # -- perception -----------------------------------------------------------------
    async def _segment_and_fuse(self, frame: CameraFrame, prompts: list[tuple[int, str]]) -> None:
        if not prompts:
            return
        try:
            out: SegmentationOutput = await asyncio.wait_for(
                self.segmenter.segment(frame.rgb, [p for _, p in prompts], stamp_ns=frame.stamp_ns),
                timeout=self.cfg.segmenter.timeout_s,
            )
        except (PerceptionError, TimeoutError, SchemaError) as exc:
            self.stats["seg_failures"] += 1
            log.warning("segmentation failed: %s", str(exc) or type(exc).__name__)
            return
        keep = [k for k in range(len(prompts)) if out.masks[k].any()]  # empty mask: not there
        valid = (frame.depth > 0) & np.isfinite(frame.depth)
        ground = valid[valid.shape[0] // 3 :]
        if ground.any():
            covered = (
                out.masks[:, valid.shape[0] // 3 :].any(axis=0) if len(prompts) else ground & False
            )
            self._unexplained = float((ground & ~covered).sum() / ground.sum())
        if not keep:
            return
        ids = np.array([prompts[k][0] for k in keep], dtype=np.int64)
        mu = np.array([self.cache.mu_of(int(i)) for i in ids], dtype=np.float64)
        fused = self._counted(
            f"camera frame {frame.stamp_ns}",
            lambda: self.map.integrate_friction(
                masks=out.masks[keep],
                confidences=np.asarray(out.confidences, dtype=np.float32)[keep],
                material_ids=ids,
                mu=mu,
                depth=frame.depth,
                intrinsics=frame.intrinsics,
                T_w_c=frame.T_w_c,
                stamp_s=frame.stamp_ns * 1e-9,
            ),
        )
        if fused is None:
            return
        self.stats["frames_segmented"] += 1
        self._friction_changed = True
        self._fusion_wake.set()

    async def _friction_loop(self) -> None:
        while True:
            frame = await self._next_frame()
            prompts = self.cache.prompts(self.clock())
            if not prompts:
                self.stats["frames_skipped"] += 1
                self._maybe_ask_vlm(frame)
                continue
            await self._segment_and_fuse(frame, prompts)

    def _vlm_due(self, frame: CameraFrame, now: float) -> str | None:
        v = self.cfg.vlm
        if self._vlm_in_flight >= v.max_in_flight or now - self._vlm_last_s < v.min_interval_s:
            return None
        if len(self.cache) == 0:
            return "empty"
        pos = frame.T_w_c[:3, 3]
        if (
            self._vlm_last_pos is not None
            and np.linalg.norm(pos - self._vlm_last_pos) > v.refresh_distance_m
        ):
            return "moved"
        if self._unexplained > v.refresh_unexplained:
            return "unexplained"
        if self._vlm_last_hist is not None:
            change = float(np.abs(_histogram(frame.rgb) - self._vlm_last_hist).sum())
            if change > v.refresh_image_change:
                return "image"
        if now - self._vlm_last_s > v.stale_s:
            return "stale"
        return None

    def _maybe_ask_vlm(self, frame: CameraFrame) -> None:
        now = self.clock()
        reason = self._vlm_due(frame, now)
        if reason is None:
            return
        self._vlm_in_flight += 1
        self._vlm_last_s = now
        self._vlm_last_pos = frame.T_w_c[:3, 3].copy()
        self._vlm_last_hist = _histogram(frame.rgb)
        self._unexplained = 0.0
        log.info("asking the VLM (%s)", reason)
        self._spawn(self._ask_vlm(frame), f"vlm-{self.stats['vlm_requests']}")

    async def _ask_vlm(self, frame: CameraFrame) -> list[int]:
        self.stats["vlm_requests"] += 1
        try:
            answer = await self.recognizer.recognize(frame.rgb, hints=self.cache.hints())
        except PerceptionError as exc:
            self.stats["vlm_failures"] += 1
            log.warning("VLM request failed: %s", exc)
            return []
        finally:
            self._vlm_in_flight -= 1
        ids = self.cache.update(answer, self.clock())
        if self.cfg.cache.path:
            # Small file, written atomically: a restart starts from what was learnt.
            try:
                self.cache.save(self.cfg.cache.path)
            except OSError as exc:
                log.warning("could not save the friction cache: %s", exc)
        msg = MaterialEstimate(
            stamp_ns=frame.stamp_ns,
            materials=tuple(
                MaterialInfo(name=self.cache.name_of(i), mu=self.cache.mu_of(i), confidence=None)
                for i in ids
            ),
            source=answer.model,
            latency_s=answer.latency_s,
        )
        self._pubs["materials"].put(encode(msg))
        return ids

    async def _vlm_scheduler(self) -> None:
        """Looks at each new frame and decides whether the VLM should see it."""
        seen = 0
        while True:
            await asyncio.sleep(0.05)
            if self._latest is not None and self._latest_seq != seen:
                seen = self._latest_seq
                self._maybe_ask_vlm(self._latest)

    async def _paper_loop(self) -> None:
        """The paper's pipeline: VLM, then SAM, then projection, one image at a time."""
        while True:
            frame = await self._next_frame()
            self._vlm_in_flight += 1
            ids = await self._ask_vlm(frame)
            if not ids:
                continue
            prompts = [(i, self.cache.materials[i].prompt) for i in ids]
            await self._segment_and_fuse(frame, prompts)
            # Frames that arrived meanwhile are skipped: only the newest is kept.

    # -- outputs --------------------------------------------------------------------
    async def _fusion_loop(self) -> None:
        min_dt = self.cfg.trav.publish_min_interval_s
        last = 0.0
        while True:
            await self._fusion_wake.wait()
            self._fusion_wake.clear()
            wait = last + min_dt - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
                self._fusion_wake.clear()
            last = time.monotonic()
            window = self.map.take_dirty()
            if window.empty:
                continue
            try:
                changed = self.map.update_traversability(window)
                self._publish(changed)
            except Exception:
                self.stats["errors"] += 1
                log.exception("fusion of window %s failed", window)
                continue
            self.stats["trav_updates"] += 1

    def _grid(self, layers: dict[str, Any], kinds: dict[str, str], changed: Window) -> bytes:
        spec = self.map.spec
        assert spec is not None
        self._seq += 1
        return encode(
            GridMap(
                stamp_ns=self._newest_scan_ns, spec=spec, layers=layers, kinds=kinds,
                seq=self._seq, window=(changed.i0, changed.i1, changed.j0, changed.j1),
            )
        )  # fmt: skip

    def _due(self, topic: str, hz: float) -> bool:
        """Rate limit per topic: at most ``hz`` publications a second."""
        now = time.monotonic()
        if now - self._last_pub.get(topic, -1e9) < 1.0 / hz:
            return False
        self._last_pub[topic] = now
        return True

    def _publish_slope(self, changed: Window) -> None:
        """The geometry worker's output, at LiDAR rate (capped)."""
        if self.map.spec is None or not self._due("slope", self.cfg.service.slope_publish_hz):
            return
        L = self.map.layers
        self._pubs[self.keys.map_slope].put(
            self._grid(
                {"alpha": L["alpha"], "step": L["step"], "roughness": L["rough"]},
                {"alpha": "angle_rad", "step": "meters", "roughness": "meters"},
                changed,
            )
        )

    def _publish(self, changed: Window) -> None:
        """The fusion worker's output: traversability every update, the rest capped."""
        if self.map.spec is None:
            return
        L = self.map.layers
        k = self.keys
        sv = self.cfg.service
        grid = self._grid(
            {"occupancy": to_occupancy_int8(L["trav"]), "interpolated": L["interp"]},
            {"occupancy": "occupancy", "interpolated": "mask"},
            changed,
        )
        now_ns = time.time_ns()
        self._pubs[k.map_traversability].put(grid, attachment=publish_time(now_ns))
        self._latency_ms.extend((now_ns - r) / 1e6 for r in self._pending_scans)
        self._pending_scans.clear()
        if self._friction_changed and self._due("friction", sv.friction_publish_hz):
            self._friction_changed = False
            self._pubs[k.map_friction].put(
                self._grid(
                    {"mu": self.map.mu_layer(), "material": L["material"]},
                    {"mu": "friction_mu", "material": "label"},
                    changed,
                )
            )
        if self._due("confidence", sv.confidence_publish_hz):
            self._pubs[k.map_confidence].put(
                self._grid({"confidence": L["trav_c"]}, {"confidence": "confidence"}, changed)
            )

    async def _explain(self, query: Any) -> bytes | None:
        self.stats["explain_queries"] += 1
        try:
            q = decode(query.payload, CellQuery)
            ex = self.map.explain(q.x, q.y, self.clock(), self.cache.names())
        except (SchemaError, ValueError) as exc:
            msg = f"cannot explain: {exc}"
            raise ValueError(msg) from None
        return encode(CellExplanationMsg(fields=ex.to_dict()))

    def _latency_gauges(self) -> dict[str, float]:
        if not self._latency_ms:
            return {}
        lat = np.fromiter(self._latency_ms, dtype=np.float64)
        return {
            "scan_to_grid_ms_p50": float(np.percentile(lat, 50)),
            "scan_to_grid_ms_p99": float(np.percentile(lat, 99)),
        }

    async def _health_loop(self) -> None:
        while True:
            await asyncio.sleep(self.cfg.service.health_period_s)
            counters = dict(self.stats)
            counters.update(
                {f"bus_{k}": v for k, v in self.bus.stats().items() if isinstance(v, int)}
            )
            msg = Health(
                node=self.node,
                stamp_ns=time.time_ns(),
                status="ok",
                counters=counters,
                gauges={
                    "unexplained": self._unexplained,
                    "materials": float(len(self.cache)),
                    **self._latency_gauges(),
                },
            )
            self._pubs["health"].put(encode(msg))
