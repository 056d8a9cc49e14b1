"""What every pipeline shares: the configuration, the bus, the map and its inputs.

One :class:`Runtime` is built by the orchestrator and handed to each
pipeline. It holds the state that more than one pipeline reads (the map, the
pose buffer, the friction cache, the counters) and the few helpers they all
use (decode-or-count, apply-or-count, wait for a pose). Each pipeline owns
its own inputs and outputs; the map has one writer per layer (geometry
writes the slope layers, friction the friction layers, fusion the
traversability layers).

Kernels run in worker threads, not on the event loop (``apply``,
``in_map``): the numba kernels release the GIL, so the loop keeps answering
queries, publishing and looking up poses while a scan is fitted. Every call
that reads or writes the map's arrays holds ``map_lock``: the map's
structure (its resident window, which slides and grows) changes inside those
calls, so they never overlap; pure kernels that only read a snapshot (the
friction projection) run outside it. The consistency rules are in
docs/DESIGN.md.

The lock is a :class:`PriorityLock`: the scan path (geometry, fusion) asks
with ``priority=True`` and goes before any waiting camera, slope, health or
query work, so a scan waits at most for the one holder already inside, not
for a queue of them (the scan-to-grid tail, issue 22). Every holder's time
is kept per name (``lock_hold_<who>``) for health.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import functools
import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.codec import decode
from schemas.errors import SchemaError
from schemas.limits import MessageLimits, check, check_size
from service.friction_cache import FrictionCache
from service.pipelines.latency import StageStats
from service.runtime.bus import Bus, Sample
from service.runtime.config import ServiceConfig
from service.runtime.keys import Keys
from service.runtime.lograte import RateLimitedLog
from service.runtime.loop_lag import LoopLagMonitor
from service.runtime.poses import PoseBuffer
from workers.friction import FrictionParams
from workers.geometry import SlopeParams
from workers.grid import Window
from workers.terrain_map import MapParams, TerrainMap
from workers.tile_store import TileStore
from workers.traversability import TravParams
from workers.vertical import VerticalParams

__all__ = [
    "PriorityLock",
    "Runtime",
    "loop_time",
    "map_params_from_config",
    "pose_buffer_from_config",
    "tile_store_from_config",
]

log = logging.getLogger(__name__)


def loop_time() -> float:
    """Seconds on the running event loop's clock, for intervals and deadlines.

    ``time.monotonic()`` on asyncio's own loops; simulated time on the virtual
    clock of ``travmap experiment`` (service/experiment/clock.py), where wall
    time barely moves. Outside a running loop: ``time.monotonic()``.
    """
    try:
        return asyncio.get_running_loop().time()
    except RuntimeError:
        return time.monotonic()


Spawn = Callable[[Awaitable[Any], str], None]


class PriorityLock:
    """A mutex whose priority waiters go before the others (none is interrupted).

    ``with lock:`` takes it as a normal waiter; :meth:`hold` with
    ``priority=True`` as a priority one: while any priority waiter waits, a
    released lock goes to one of them, never to a normal waiter. Normal
    waiters can starve only while priority work keeps the lock busy, which
    the scan path (a few ms per scan at 10-20 Hz) never does.
    """

    def __init__(self) -> None:
        self._cv = threading.Condition(threading.Lock())
        self._held = False
        self._urgent = 0

    def acquire(self, priority: bool = False) -> None:
        with self._cv:
            if priority:
                self._urgent += 1
                try:
                    while self._held:
                        self._cv.wait()
                finally:
                    self._urgent -= 1
            else:
                while self._held or self._urgent:
                    self._cv.wait()
            self._held = True

    def release(self) -> None:
        with self._cv:
            self._held = False
            self._cv.notify_all()

    def locked(self) -> bool:
        return self._held

    def __enter__(self) -> PriorityLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    @contextlib.contextmanager
    def hold(self, *, priority: bool = False) -> Any:
        self.acquire(priority)
        try:
            yield self
        finally:
            self.release()


def map_params_from_config(cfg: ServiceConfig) -> MapParams:
    """The map's kernels as configured. ``service.mode = "paper"`` is the paper's
    method throughout: plain 3x3 moment fusion, every LiDAR point in the planes,
    every masked pixel projected (no vertical-face filter, no surface check), and
    no cost where friction is unknown. Improved mode costs slope-only cells with
    the conservative ``trav.mu_assumed`` (marked ``assumed``)."""
    g, f, t = cfg.geometry, cfg.friction, cfg.trav
    paper = cfg.service.mode == "paper"
    return MapParams(
        resolution=cfg.grid.resolution,
        tile_cells=cfg.grid.tile_cells,
        max_extent_m=cfg.grid.max_extent_m,
        max_resident_mb=cfg.grid.max_resident_mb,
        frame=cfg.grid.frame,
        slope=SlopeParams(
            alpha_max_rad=g.alpha_max_rad,
            neighbour_radius=g.neighbour_radius,
            min_points=g.min_points,
            max_weight=g.max_weight,
            fusion_max_dz=math.inf if paper else g.fusion_max_dz,
            fusion_bend_rad=g.fusion_bend_rad,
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
            depth_edge_rel=None if paper else f.depth_edge_rel,
            depth_edge_px=f.depth_edge_px,
        ),
        trav=TravParams(
            mu_max=f.mu_max,
            alpha_max_rad=g.alpha_max_rad,
            mu_default=None if paper else t.mu_assumed,
            mu_default_confidence=t.mu_assumed_confidence,
            step_lethal_m=None if paper else t.step_lethal_m,
        ),
        interpolation=t.interpolation,
        interp_radius=t.interp_radius,
        interp_beside_lethal=paper or t.interp_beside_lethal,
    )


def pose_buffer_from_config(cfg: ServiceConfig) -> PoseBuffer:
    """The pose buffer ``[service]`` describes: history, tolerance, clock jumps, plausibility."""
    sv = cfg.service
    return PoseBuffer(
        horizon_s=sv.pose_buffer_s,
        tolerance_s=sv.pose_tolerance_s,
        jump_back_s=sv.clock_jump_s,
        max_abs_m=sv.pose_max_abs_m,
        max_jump_m=sv.pose_max_jump_m,
        max_speed_m_s=sv.pose_max_speed_m_s,
        confirm_n=sv.pose_confirm_n,
    )


def tile_store_from_config(cfg: ServiceConfig) -> TileStore | None:
    """Where far tiles go: ``[grid] tile_store`` (a folder), else None (memory).

    Raises ``TileStoreError`` for a folder that holds another grid's tiles.
    """
    if not cfg.grid.tile_store:
        return None
    from service.store.tiles import DiskTileStore

    g = cfg.grid
    return DiskTileStore(
        Path(g.tile_store), resolution=g.resolution, tile_cells=g.tile_cells, frame=g.frame
    )


@dataclass
class Runtime:
    """The shared state of one running service (one robot, one map).

    ``stats`` is a :class:`collections.Counter`: a counter a pipeline names
    for the first time starts at zero, so counting can never fail.
    ``clock`` gives seconds (wall clock by default; experiments inject a
    simulated one).
    """

    cfg: ServiceConfig
    bus: Bus
    keys: Keys
    map: TerrainMap
    poses: PoseBuffer
    cache: FrictionCache
    spawn: Spawn
    clock: Callable[[], float] = time.time
    stats: Counter[str] = field(default_factory=Counter)
    #: Set whenever a pipeline changed the map; the fusion pipeline waits on it.
    fusion_wake: asyncio.Event = field(default_factory=asyncio.Event)
    #: Set whenever a transform arrived; pose waits wake on it.
    pose_arrived: asyncio.Event = field(default_factory=asyncio.Event)
    #: :func:`loop_time` of the last dynamic transform (None: none yet), for health.
    last_pose_mono: float | None = None
    #: Held by every call that touches the map's arrays (in worker threads); the scan
    #: path goes first (``in_map(priority=True)``).
    map_lock: PriorityLock = field(default_factory=PriorityLock)
    #: Per-stage scan latency and map-lock hold times (ms), for health.
    stages: StageStats = field(default_factory=StageStats)
    #: The scan path's own threads: geometry and fusion never queue for a thread of
    #: the default pool behind projections and normal waiters at the map lock.
    scan_executor: concurrent.futures.ThreadPoolExecutor = field(
        default_factory=lambda: concurrent.futures.ThreadPoolExecutor(2, "scan-path")
    )
    #: Event-loop lag (p50/p99/max), for health.
    lag: LoopLagMonitor = field(default_factory=LoopLagMonitor)
    #: Warnings about bad input: one line per key and reason per period, counted.
    warn: RateLimitedLog = field(init=False)
    limits: MessageLimits = field(init=False)

    def __post_init__(self) -> None:
        self.warn = RateLimitedLog(log, period_s=self.cfg.limits.log_period_s)
        self.limits = self.cfg.limits.message_limits()

    def decode(self, sample: Sample, expect: type[Any]) -> Any:
        """The message in ``sample``, or None (counted, logged) if it does not decode
        or exceeds the configured size limits."""
        try:
            check_size(len(sample.payload), self.limits, what=f"message on {sample.key}")
            return check(decode(sample.payload, expect), self.limits)
        except SchemaError as exc:
            self.stats["bad_messages"] += 1
            self.warn.warning(sample.key, type(exc).__name__, f"skipping bad message: {exc}")
            return None

    def skip(self, key: str, what: str, exc: BaseException) -> None:
        """Count and (rate-limited) log an input that was skipped for ``exc``."""
        self.stats["bad_messages"] += 1
        self.warn.warning(key, type(exc).__name__, f"skipping {what}: {exc}")

    def counted(self, what: str, update: Callable[[], Window]) -> Window | None:
        """Apply one map update; a bad input (ValueError) or a bug is counted and
        logged, the map keeps what it had, and the pipeline goes on (None)."""
        try:
            return update()
        except ValueError as exc:
            self.skip(what.split(" ", 1)[0], what, exc)
        except Exception:
            self.stats["errors"] += 1
            log.exception("%s failed", what)
        return None

    def _locked(
        self, fn: Callable[[], Any], who: str, priority: bool, on_lock: Callable[[], Any] | None
    ) -> Any:
        with self.map_lock.hold(priority=priority):
            t0 = time.perf_counter()
            try:
                if on_lock is not None:
                    on_lock()
                return fn()
            finally:
                self.stages.add(f"lock_hold_{who}", (time.perf_counter() - t0) * 1e3)

    async def in_map(
        self,
        fn: Callable[[], Any],
        *,
        who: str = "other",
        priority: bool = False,
        on_lock: Callable[[], Any] | None = None,
    ) -> Any:
        """``fn()`` in a worker thread, holding the map lock: the event loop runs on.

        ``who`` names the holder in health (``lock_hold_<who>``); ``priority``:
        the scan path, which goes before waiting normal holders; ``on_lock`` is
        called in the thread once the lock is taken (for stage marks).
        """
        call = functools.partial(self._locked, fn, who, priority, on_lock)
        if priority:
            return await asyncio.get_running_loop().run_in_executor(self.scan_executor, call)
        return await asyncio.to_thread(call)

    async def apply(
        self,
        what: str,
        update: Callable[[], Window],
        *,
        who: str = "other",
        priority: bool = False,
        on_lock: Callable[[], Any] | None = None,
    ) -> Window | None:
        """``counted`` for a map update run in a worker thread (``in_map``); the
        counting stays on the loop."""
        return await self.guard(
            what, self.in_map(update, who=who, priority=priority, on_lock=on_lock)
        )

    async def guard(self, what: str, update: Awaitable[Window]) -> Window | None:
        """``counted`` for an awaitable map update."""
        try:
            window: Window = await update
        except ValueError as exc:
            self.skip(what.split(" ", 1)[0], what, exc)
        except Exception:
            self.stats["errors"] += 1
            log.exception("%s failed", what)
        else:
            return window
        return None

    async def wait_pose(
        self, child: str, stamp_ns: int, *, bracketed: bool = False
    ) -> npt.NDArray[np.float64] | None:
        """T_map_child at ``stamp_ns``, waiting up to ``pose_wait_s`` for its transform.

        As a tf2 message filter does: a sensor message and the pose of its
        stamp travel on different keys and may arrive in either order. Until the
        deadline only a pose at the stamp, or interpolated between poses around
        it, is taken (tf2 never extrapolates); then, unless ``bracketed`` (for
        velocities: never the nearest one), the nearest pose within the
        tolerance (:meth:`PoseBuffer.lookup`). Taking the nearest at once put
        scans at a pose up to 50 ms old whenever a 50 Hz odometry tf had arrived
        before the scan's own: at a ramp's foot the pitch of the instant before
        tilted the scan, and its far points made swaths of false steps
        (tests/test_wait_pose.py).
        """
        target = self.cfg.grid.frame
        deadline = loop_time() + self.cfg.service.pose_wait_s
        while True:
            T = self.poses.lookup(target, child, stamp_ns, bracketed=True)
            remaining = deadline - loop_time()
            if T is not None:
                return T
            if remaining <= 0:
                return None if bracketed else self.poses.lookup(target, child, stamp_ns)
            self.pose_arrived.clear()
            # asyncio.timeout: wait_for (3.11) can lose a cancellation that lands as
            # the event fires, and the task then outlives the service's stop.
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(remaining):
                    await self.pose_arrived.wait()
