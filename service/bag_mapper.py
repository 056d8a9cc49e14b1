"""The whole map pipeline over a bag, in one process, as fast as the machine allows.

:class:`BagMapper` runs the service's own pipelines (:mod:`service.pipelines`)
on messages read from a :class:`service.ros2.bag.Bag` instead of a Zenoh
bus: :class:`~service.pipelines.tf.TfListener` fills the pose buffer,
:class:`~service.pipelines.geometry.GeometryPipeline` integrates every scan
into the :class:`~workers.terrain_map.TerrainMap` built by
:func:`~service.pipelines.context.map_params_from_config`, and
:class:`~service.pipelines.fusion.FusionPipeline` recomputes traversability
over the changed window after every scan — the same calls ``serve`` makes
per message, in log-time order and with no wall-clock waits. Only the
output differs: nothing is published; the map is written once at the end,
every tile that left the resident window included
(:func:`service.store.map_export.export_map`).

A scan whose pose is not in the buffer yet waits (as a tf2 message filter
would) until a transform at or after its stamp has been read, then is
looked up once; a miss is counted (``no_pose``). Reading runs in a second
thread (decompression, deserialisation, point conversion), so the kernels
keep one core busy while the other reads.

Perception: with a recognizer (the VLM) and a segmenter, every paired
camera frame goes through the service's
:class:`~service.pipelines.camera.CameraPairing`,
:class:`~service.pipelines.friction.FrictionPipeline` and
:class:`~service.pipelines.vlm.VlmScheduler`, one frame at a time and
awaited (offline there is no hurry, so no frame is skipped for being slow):
the frame is segmented with the cache's prompts and projected, then the
scheduler judges it, as in the service; a VLM request it starts is awaited,
so the answer serves the next frame. Paper mode asks the VLM for every frame, as
the paper does. The runtime clock is the bag's (log time), so the
scheduler's intervals are in bag seconds. Without them (geometry only),
camera frames are paired and counted; friction stays unknown and
traversability uses the configured ``trav.mu_assumed`` (cells marked
``assumed``), as ``serve`` does before its first segmentation.

World frame: the configured one (``grid.frame``, default ``map``); where the
bag's TF has no such frame and the frame was not asked for explicitly,
``odom`` is used instead and a note says so.
"""

from __future__ import annotations

import asyncio
import logging
import math
import queue
import threading
import time
from collections import Counter, deque
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from schemas.messages import CameraInfo, DepthImage, Image, PointCloud
from service.pipelines.camera import CameraPairing
from service.pipelines.context import Runtime, map_params_from_config, pose_buffer_from_config
from service.pipelines.friction import FrictionPipeline
from service.pipelines.fusion import FusionPipeline
from service.pipelines.geometry import GeometryPipeline
from service.pipelines.publish import MapPublisher
from service.pipelines.tf import TfListener
from service.pipelines.vlm import VlmScheduler
from service.ros2.bag import Bag, BagEvent, TopicChoice
from service.ros2.convert import (
    camera_info_from_ros,
    cloud_from_ros,
    compressed_image_from_ros,
    image_from_ros,
    transforms_from_ros,
)
from service.ros2.errors import BagError, ConversionError
from service.runtime.bus import Bus
from service.runtime.config import ServiceConfig
from workers.grid import Window
from workers.perception.protocols import MaterialRecognizer, Segmenter
from workers.terrain_map import TerrainMap
from workers.tile_store import TileStore

__all__ = [
    "FALLBACK_FRAME",
    "BagMapper",
    "BagPublisher",
    "MapRun",
    "OfflineRuntime",
    "pick_world_frame",
]

log = logging.getLogger(__name__)

FALLBACK_FRAME = "odom"
_PEEK_S = 5.0  # TF read ahead to learn the frames


@dataclass(slots=True)
class MapRun:
    """What a run did. ``error``: the BagError that stopped it early (the map keeps what it had)."""

    world_frame: str
    notes: list[str] = field(default_factory=list)
    stats: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0
    cpu_s: float = 0.0  # process CPU time (both threads), s
    # CPU time of the mapping work (the loop and the worker threads the pipelines run
    # their kernels in, one call at a time): the process's, less the reader's, s
    cpu_main_s: float = 0.0
    cpu_reader_s: float = 0.0  # CPU time of the reader thread (read, decode, convert), s
    #: CPU time per stage, s: the reader's ``read`` (bag I/O, decompression),
    #: ``decode`` (CDR to message), ``convert`` (message to points: no-return drop,
    #: range gate; TF to transforms); the map's ``transform``, ``geometry``,
    #: ``fusion``, ``traversability`` (:attr:`workers.terrain_map.TerrainMap.cpu`);
    #: ``other``: the rest of the mapping thread (pipelines, poses, the loop).
    stages: dict[str, float] = field(default_factory=dict)
    bag_s: float = 0.0
    error: str | None = None


def pick_world_frame(
    bag: Bag, choice: TopicChoice, wanted: str, *, explicit: bool
) -> tuple[str, str | None]:
    """The world frame to map in, and a note when it is not ``wanted``.

    Reads ``/tf_static`` and the first seconds of ``/tf`` for the frame names.
    ``wanted`` missing: ``odom`` if present and ``wanted`` was a default, else BagError.
    """
    tf_only = TopicChoice(tf=choice.tf, tf_static=choice.tf_static)
    frames: set[str] = set()
    if tf_only.roles():
        stop = bag.start_ns + int(_PEEK_S * 1e9)
        try:
            for ev in bag.events(tf_only, stop_ns=stop):
                for ts in ev.msg.transforms:
                    frames.add(str(ts.header.frame_id).lstrip("/"))
                    frames.add(str(ts.child_frame_id).lstrip("/"))
        except BagError as exc:
            log.debug("reading ahead for frames: %s", exc)  # the main pass reports it
        bag.counts.read.clear()
        bag.counts.undecodable.clear()
    if wanted in frames or not frames:
        return wanted, None
    if not explicit and FALLBACK_FRAME in frames:
        return FALLBACK_FRAME, f"the bag has no {wanted!r} frame: mapping in {FALLBACK_FRAME!r}"
    listing = ", ".join(sorted(frames))
    msg = f"{bag.path}: the world frame {wanted!r} is not in the bag's TF (frames: {listing})"
    raise BagError(msg)


class _Converted:
    """A bag event turned into a travmap message by the reader thread (or a reason it failed)."""

    __slots__ = ("event", "no_return", "out_of_range", "total", "value")

    def __init__(
        self, event: BagEvent, value: Any, no_return: int = 0, total: int = 0, out_of_range: int = 0
    ) -> None:
        self.event = event
        self.value = value
        self.no_return = no_return
        self.total = total
        self.out_of_range = out_of_range


def _convert(ev: BagEvent, range_m: tuple[float, float] | None = None) -> _Converted:
    """Pure conversion of one event to travmap messages (runs in the reader thread).

    range_m: the map's range gate, applied here so the mapping thread gets only
    the points it will use (the same test it would apply; the map is unchanged).
    """
    try:
        if ev.kind == "lidar":
            c = cloud_from_ros(ev.msg, range_m=range_m)
            return _Converted(ev, c.cloud, c.no_return, c.total, c.out_of_range)
        if ev.kind in ("color", "depth"):
            compressed = hasattr(ev.msg, "format") and not hasattr(ev.msg, "encoding")
            img = compressed_image_from_ros(ev.msg) if compressed else image_from_ros(ev.msg)
            return _Converted(ev, img)
        if ev.kind == "info":
            return _Converted(ev, camera_info_from_ros(ev.msg))
        return _Converted(ev, transforms_from_ros(ev.msg))
    except ConversionError as exc:
        return _Converted(ev, exc)


_END = object()


def _prefetch(
    events: Iterator[BagEvent],
    depth: int,
    cpu: list[float] | None = None,
    range_m: tuple[float, float] | None = None,
    stages: dict[str, float] | None = None,
) -> Iterator[_Converted]:
    """Read and convert ahead in a thread; a BagError is re-raised in the caller's thread.

    cpu: if given, the reader thread's CPU time (s) is appended when it ends.
    stages: if given, its ``convert`` CPU time (s) is added there.
    """
    q: queue.Queue[Any] = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def work() -> None:
        c0 = time.thread_time()
        t_convert = 0.0
        try:
            for ev in events:
                t0 = time.thread_time()
                item = _convert(ev, range_m)
                t_convert += time.thread_time() - t0
                while not stop.is_set():
                    try:
                        q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(_END)
        except BaseException as exc:  # handed to the consumer, which re-raises it
            q.put(exc)
        finally:
            if stages is not None:
                stages["convert"] = stages.get("convert", 0.0) + t_convert
            if cpu is not None:
                cpu.append(time.thread_time() - c0)

    t = threading.Thread(target=work, name="bag-reader", daemon=True)
    t.start()
    try:
        while True:
            item = q.get()
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        t.join(timeout=5)


class OfflineRuntime(Runtime):
    """The service's runtime, offline: map work runs inline on the loop.

    ``serve`` runs kernels in a worker thread so its event loop keeps receiving
    while a scan is integrated; a bag has nothing else to receive (its reader is
    its own thread), so the hop to a worker thread and back would only cost
    time. The map lock is still taken, as every writer must.
    """

    async def in_map(
        self,
        fn: Callable[[], Any],
        *,
        who: str = "other",
        priority: bool = False,
        on_lock: Callable[[], Any] | None = None,
    ) -> Any:
        """``fn()`` inline, holding the map lock (``who``, ``on_lock`` as the base's;
        ``priority`` means nothing here: there is no other holder to go before)."""
        return self._locked(fn, who, priority, on_lock)


class BagPublisher(MapPublisher):
    """The pipelines' output seam, offline: nothing is sent (the map is written at the end).

    Keeps what the base class tracks for the grids (the newest scan stamp);
    a recorder can subclass this to write grids as they change.
    """

    def __init__(self, rt: Runtime) -> None:  # no bus publishers: the base is not called
        self.rt = rt
        self.stamp_ns = 0
        self.latency_ms: deque[float] = deque(maxlen=1)

    def scan_arrived(self, sent_ns: int, stamp_ns: int) -> None:
        self.stamp_ns = max(self.stamp_ns, stamp_ns)

    def friction_changed(self) -> None:
        """Nothing to schedule offline."""

    def slope(self, changed: Window) -> None:
        """Not published offline."""

    def traversability(self, changed: Window, *, locked_ns: int | None = None) -> None:
        """Not published offline."""

    def secondary(self) -> None:
        """Friction and confidence: not published offline."""

    def trace_scan(self, trace: Any) -> None:
        """Scan latency is not traced offline (no publication ends it)."""

    def latency_gauges(self) -> dict[str, float]:
        return {}


class BagMapper:
    """Maps one bag with the service's pipelines (see the module docstring)."""

    def __init__(
        self,
        cfg: ServiceConfig,
        *,
        world_frame: str,
        progress: Callable[[float, float, Counter[str]], None] | None = None,
        prefetch: int = 8,
        recognizer: MaterialRecognizer | None = None,
        segmenter: Segmenter | None = None,
        bus: Bus | None = None,
        recorder: Any = None,
        record_period_s: float = 1.0,
        store: TileStore | None = None,
        cloud_views: bool = True,
        fuse_period_s: float = 0.5,
    ) -> None:
        """``recognizer`` and ``segmenter`` (both, or neither) turn perception on;
        ``store``: where tiles that leave the resident window go (default memory);
        ``bus`` is where the VLM scheduler announces materials (None: nowhere).
        ``recorder`` (a :class:`service.ros2.record.GridRecorder`, open) gets the
        full traversability, slope and friction grids every ``record_period_s`` of
        bag time and at the end. ``cloud_views``: PointCloud2 parsed from its CDR
        bytes, points a view (:mod:`service.ros2.cdr_cloud`); False: rosbags'
        deserialiser (the peer ``travmap bench bag --baseline`` compares).
        ``fuse_period_s``: bag time between two traversability passes (0: after
        every scan); the outputs are written after a last pass at the end."""
        from service.friction_cache import cache_from_config
        from service.runtime.keys import Keys

        # No wait for a pose: offline none can arrive while a scan waits (the bag's
        # reader feeds this loop), and ``_drain`` holds each scan until the bag's TF
        # has passed its stamp. serve's 50 ms wait made every scan cost that much.
        cfg = cfg.replace(grid={"frame": world_frame}, service={"pose_wait_s": 0.0})
        self.cfg = cfg
        self.world_frame = world_frame
        self.params = map_params_from_config(cfg)
        if (recognizer is None) != (segmenter is None):
            msg = "BagMapper: perception needs both a recognizer and a segmenter, or neither"
            raise ValueError(msg)
        self.perception = recognizer is not None
        self._bag_now_s = 0.0
        self._spawned: list[Awaitable[Any]] = []
        # The pipelines publish nothing offline (BagPublisher); only the VLM scheduler
        # announces materials, on ``bus`` if given, else into a sink.
        on: Any = bus if bus is not None else _NoBus()
        self.rt = OfflineRuntime(
            cfg=cfg, bus=on, keys=Keys(),
            # Slope fits wait for the next read (a fusion pass, a frame, the end): the
            # same layers, fewer fits (TerrainMap's defer_fits).
            map=TerrainMap(self.params, store=store, defer_fits=True),
            poses=pose_buffer_from_config(cfg),
            cache=cache_from_config(cfg, now_s=0.0), spawn=self._spawn,
            clock=lambda: self._bag_now_s,
        )  # fmt: skip
        self.publisher = BagPublisher(self.rt)
        self.recorder = recorder
        self.record_period_s = record_period_s
        self._recorded_s = -float("inf")
        if not (math.isfinite(fuse_period_s) and fuse_period_s >= 0):
            msg = f"fuse_period_s must be a finite number >= 0 s, got {fuse_period_s!r}"
            raise ValueError(msg)
        self.fuse_period_s = fuse_period_s
        self._fused_s = -float("inf")
        self.tf = TfListener(self.rt)
        self.geometry = GeometryPipeline(self.rt, self.publisher)
        self.fusion = FusionPipeline(self.rt, self.publisher)
        self.camera: CameraPairing | None = None
        if recognizer is not None and segmenter is not None:
            self.camera = CameraPairing(self.rt)
            self.vlm = VlmScheduler(self.rt, recognizer)
            self.friction = FrictionPipeline(
                self.rt, segmenter, self.camera, self.vlm, self.publisher
            )
        self.stats = self.rt.stats
        for name in ("scans", "scans_empty", "points", "points_no_return",
                     "points_out_of_range", "no_pose",
                     "bad_messages", "transforms", "frames_camera", "frames_unpaired",
                     "trav_updates", "clock_jumps", "frames_segmented", "vlm_requests",
                     "vlm_failures", "seg_failures"):  # fmt: skip
            self.stats[name] += 0  # every counter shows in the stats, zero or not
        self.progress = progress
        self.prefetch = prefetch
        self.cloud_views = cloud_views
        #: Every frame named in the bag's TF so far.
        self.frames: set[str] = set()
        self._pending: deque[PointCloud] = deque()
        self._newest_tf_ns = -1
        self._color: dict[int, Image] = {}
        self._depth: dict[int, DepthImage] = {}
        self._info: CameraInfo | None = None

    @property
    def map(self) -> TerrainMap:
        return self.rt.map

    # -- the loop ------------------------------------------------------------------------
    def run(self, bag: Bag, choice: TopicChoice) -> MapRun:
        """Read every chosen message and map it; a broken bag ends the run early (``error``)."""
        return asyncio.run(self.run_async(bag, choice))

    async def run_async(self, bag: Bag, choice: TopicChoice) -> MapRun:
        """:meth:`run` on the caller's event loop (perception clients live on it)."""
        return await self._run(bag, choice)

    def warm_up(self) -> None:
        """Load (or compile) every kernel once on a throwaway map, as ``serve`` does at
        start, so the first scans are not timed with numba's start-up."""
        from service.ros2.kernels import warm_up

        warm_up()
        scratch = TerrainMap(self.params)
        rng = np.random.default_rng(0)
        pts = np.column_stack([rng.uniform(-3, 3, (2000, 2)), rng.normal(0, 0.01, 2000)])
        pts[:200, 2] += 0.5  # a step, so the vertical-face filter runs too
        T = np.eye(4)
        T[2, 3] = 1.0
        for dtype in (np.float32, np.float64):
            scratch.integrate_scan((pts - [0, 0, 1.0]).astype(dtype), T, 0.0)
        scratch.update_traversability(scratch.take_dirty())

    async def _run(self, bag: Bag, choice: TopicChoice) -> MapRun:
        from service.friction_cache import cache_from_config

        self.warm_up()
        # The cache's clock is the bag's: restored materials count from its start.
        self._bag_now_s = bag.start_ns * 1e-9
        self.rt.cache = cache_from_config(self.cfg, now_s=self._bag_now_s)
        result = MapRun(world_frame=self.world_frame)
        cpu0 = dict(self.map.cpu)
        t0, c0, m0 = time.perf_counter(), time.process_time(), time.thread_time()
        reader_cpu: list[float] = []
        reader_stages: dict[str, float] = {}
        span = max(bag.end_ns - bag.start_ns, 1)
        last_progress = 0.0
        log_ns = bag.start_ns
        try:
            g = self.cfg.geometry
            gate = (g.min_range_m, g.max_range_m)
            events = bag.events(choice, cloud_views=self.cloud_views, cpu=reader_stages)
            for item in _prefetch(events, self.prefetch, reader_cpu, gate, reader_stages):
                log_ns = item.event.log_ns
                self._bag_now_s = log_ns * 1e-9
                await self._handle(item)
                now = time.perf_counter()
                if self.progress is not None and now - last_progress > 0.1:
                    last_progress = now
                    self.progress((log_ns - bag.start_ns) / 1e9, span / 1e9, self.stats)
        except BagError as exc:
            result.error = str(exc)
        await self._drain(final=True)
        await self.fusion.update()
        self.record()  # the final map
        if self.progress is not None:
            # The end: all of the bag, or as far as a broken one could be read.
            done = (log_ns - bag.start_ns) if result.error else span
            self.progress(done / 1e9, span / 1e9, self.stats)
        result.wall_s = time.perf_counter() - t0
        result.cpu_s = time.process_time() - c0
        main_s = time.thread_time() - m0  # this thread: the loop and every kernel
        result.cpu_reader_s = sum(reader_cpu)
        result.cpu_main_s = max(0.0, result.cpu_s - result.cpu_reader_s)
        stages = {k: reader_stages.get(k, 0.0) for k in ("read", "decode", "convert")}
        stages.update({k: v - cpu0.get(k, 0.0) for k, v in self.map.cpu.items()})
        mapped = sum(stages[k] for k in self.map.cpu)
        stages["other"] = max(0.0, main_s - mapped)
        result.stages = stages
        result.bag_s = (log_ns - bag.start_ns) / 1e9 if result.error else span / 1e9
        result.stats = dict(self.stats)
        return result

    async def _handle(self, item: _Converted) -> None:
        ev, value = item.event, item.value
        if isinstance(value, ConversionError):
            self.stats["bad_messages"] += 1
            self.rt.warn.warning(ev.topic, "ConversionError", f"skipping a message: {value}")
            return
        kind = ev.kind
        if kind in ("tf", "tf_static"):
            for t in value:
                self.frames.update((t.parent, t.child))
                self.tf.handle(t, static=kind == "tf_static")
                if kind == "tf":
                    self._newest_tf_ns = max(self._newest_tf_ns, t.stamp_ns)
            self.stats["transforms"] += len(value)
            await self._drain(final=False)
        elif kind == "lidar":
            self.stats["points"] += item.total
            self.stats["points_no_return"] += item.no_return
            self.stats["points_out_of_range"] += item.out_of_range
            self._pending.append(value)
            await self._drain(final=False)
        elif self.camera is not None and kind in ("info", "color", "depth"):
            await self._perceive(kind, value)
        elif kind == "info":
            self._info = value
            for stamp in sorted(set(self._color) & set(self._depth)):
                self._paired(stamp)
        elif kind == "color" and isinstance(value, Image):
            self._pair(self._color, value)
        elif kind == "depth" and isinstance(value, DepthImage):
            self._pair(self._depth, value)
        else:
            self.stats["bad_messages"] += 1
            self.rt.warn.warning(
                ev.topic, "wrong image", f"skipping {type(value).__name__}: not a {kind} image"
            )

    def _spawn(self, coro: Awaitable[Any], name: str) -> None:
        """Offline, a pipeline's background task (a VLM request) is awaited in turn."""
        self._spawned.append(coro)

    async def _perceive(self, kind: str, value: Any) -> None:
        """The service's camera pairing, then the VLM (when due) and the segmenter."""
        camera = self.camera
        assert camera is not None
        if kind == "info":
            camera.info = value
            return
        if not isinstance(value, Image | DepthImage) or (kind == "color") != isinstance(
            value, Image
        ):
            self.stats["bad_messages"] += 1
            return
        await camera.add(value)
        if camera.latest is None:
            return
        frame = await camera.next_frame()
        if self.cfg.service.mode == "paper":
            ids = await self.vlm.ask(frame)
            cache = self.rt.cache
            prompts = [(i, cache.materials[i].prompt) for i in ids]
            await self._segment(frame, prompts)
            return
        # Improved mode, in the service's order (FrictionPipeline.run): segment with
        # the cached prompts, then let the scheduler judge the frame. A request it
        # starts is awaited here, so its answer serves the next frame.
        await self._segment(frame, self.rt.cache.prompts(self.rt.clock()))
        self.vlm.maybe_ask(frame)
        spawned, self._spawned = self._spawned, []
        for coro in spawned:
            await coro

    async def _segment(self, frame: Any, prompts: list[tuple[int, str]]) -> None:
        if not prompts:
            self.stats["frames_skipped"] += 1
            return
        if await self.friction.segment_and_fuse(frame, prompts):
            await self.fusion.update()

    def _pair(self, store: dict[int, Any], msg: Image | DepthImage) -> None:
        """Colour and depth pair by exact stamp, as in the service; unpaired ones are counted."""
        store[msg.stamp_ns] = msg
        while len(store) > 4:
            del store[min(store)]
            self.stats["frames_unpaired"] += 1
        if msg.stamp_ns in self._color and msg.stamp_ns in self._depth:
            self._paired(msg.stamp_ns)

    def _paired(self, stamp: int) -> None:
        if self._info is None:
            return  # the pair waits for the camera's intrinsics
        del self._color[stamp], self._depth[stamp]
        # Geometry only: a paired frame is counted, not segmented.
        self.stats["frames_camera"] += 1

    async def _drain(self, *, final: bool) -> None:
        """Integrate waiting scans, in order, once the TF has reached their stamps."""
        tol = int(self.rt.poses.tolerance_s * 1e9)
        while self._pending:
            cloud = self._pending[0]
            # As serve's wait_pose: a pose at the stamp or on both sides of it first
            # (tf2 never extrapolates); the nearest one within the tolerance only once
            # the bag's TF is past the stamp by the tolerance, or at the end.
            T = self.rt.poses.lookup(self.world_frame, cloud.frame, cloud.stamp_ns, bracketed=True)
            if T is None:
                if not final and self._newest_tf_ns < cloud.stamp_ns + tol:
                    return  # its pose may still come
                T = self.rt.poses.lookup(self.world_frame, cloud.frame, cloud.stamp_ns)
            self._pending.popleft()
            if T is None:
                self.stats["no_pose"] += 1
                continue
            if len(cloud) == 0:
                self.stats["scans_empty"] += 1
                continue
            # The service's own per-scan path: pose, range gate, moments, refit.
            # The converter kept only finite returns: no second isfinite pass.
            # The pose found above is the one wait_pose would find (no wait offline).
            window = await self.geometry.process(cloud, time.time_ns(), finite=True, pose=T)
            if window is not None and not window.empty:
                stamp_s = cloud.stamp_ns * 1e-9
                record = self.recorder is not None and (
                    stamp_s - self._recorded_s >= self.record_period_s
                )
                # Fusion at its own rate, as serve's fusion cap: the scans between two
                # passes grow one dirty window, fused once. Nothing is lost: the last
                # pass runs at the end, one before every recorded grid, and the map
                # brings the cells that leave for the store up to date first.
                if record or stamp_s - self._fused_s >= self.fuse_period_s:
                    self._fused_s = stamp_s
                    await self.fusion.update()
                if record:
                    self._recorded_s = stamp_s
                    self.record()

    def record(self) -> None:
        """Write the full grids to the recorder, stamped with the newest scan."""
        from schemas.messages import GridMap

        spec = self.map.spec
        if self.recorder is None or spec is None:
            return
        L = self.map.layers
        stamp = self.publisher.stamp_ns
        out = self.layers()
        grids = {
            "traversability": ({"occupancy": out["traversability"]}, {"occupancy": "occupancy"}),
            "slope": ({"alpha": L["alpha"]}, {"alpha": "angle_rad"}),
            "friction": ({"mu": out["friction_mu"]}, {"mu": "friction_mu"}),
        }
        for stream, (layers, kinds) in grids.items():
            self.recorder.write(
                stream, GridMap(stamp_ns=stamp, spec=spec, layers=layers, kinds=kinds)
            )

    # -- results -------------------------------------------------------------------------
    def layers(self) -> dict[str, np.ndarray[Any, Any]]:
        """The output layers over the resident window, (H, W) on the map's grid: slope_deg,
        step_m, roughness_m, friction_mu float32 (NaN unknown); traversability int8 (-1
        unknown, 0..100); assumed bool (traversability from the assumed mu, friction
        unknown there). The whole drive, stored tiles too: :func:`service.store.map_export.
        export_map`."""
        from service.store.map_export import output_layers

        return output_layers(self.map.layers, self.params.friction.mu_max)


class _Sink:
    """A publisher that keeps nothing (counts what it was given)."""

    def __init__(self, key: str) -> None:
        self.key = key
        self.sent = 0

    def put(self, payload: bytes | bytearray, *, attachment: bytes | None = None) -> None:
        self.sent += 1


class _NoBus:
    """No network offline: publishers are sinks."""

    def publisher(self, key: str, **_: Any) -> _Sink:
        return _Sink(key)
