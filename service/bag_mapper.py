"""The whole map pipeline over a bag, in one process, as fast as the machine allows.

:class:`BagMapper` drives the map the way the service does — the same
:class:`workers.terrain_map.TerrainMap` built by
:func:`service.orchestrator.map_params_from_config`, the same
:class:`service.poses.PoseBuffer`, the same per-scan range gate, and fusion
(traversability + interpolation) over the changed window after every scan
— but reads messages from a :class:`service.ros2.bag.Bag` in log-time order
instead of a Zenoh bus, with no wall-clock waits.

A scan whose pose is not in the buffer yet waits (as a tf2 message filter
would) until a transform at or after its stamp has been read, then is
looked up once; a miss is counted (``no_pose``). Reading runs in a second
thread (deserialisation and point conversion), so the kernels keep one core
busy while the other reads.

World frame: the configured one (``grid.frame``, default ``map``); where the
bag's TF has no such frame and the frame was not asked for explicitly,
``odom`` is used instead and a note says so.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from schemas.messages import CameraInfo, DepthImage, Image, PointCloud
from service.config import ServiceConfig
from service.poses import PoseBuffer
from service.ros2.bag import Bag, BagEvent, TopicChoice
from service.ros2.convert import (
    add_tf_message,
    camera_info_from_ros,
    cloud_from_ros,
    compressed_image_from_ros,
    image_from_ros,
)
from service.ros2.errors import BagError, ConversionError
from workers.terrain_map import TerrainMap

__all__ = ["FALLBACK_FRAME", "BagMapper", "MapRun", "pick_world_frame"]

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

    __slots__ = ("event", "no_return", "total", "value")

    def __init__(self, event: BagEvent, value: Any, no_return: int = 0, total: int = 0) -> None:
        self.event = event
        self.value = value
        self.no_return = no_return
        self.total = total


def _convert(ev: BagEvent) -> _Converted:
    """Pure conversion of one event (runs in the reader thread). TF stays a ROS message."""
    try:
        if ev.kind == "lidar":
            c = cloud_from_ros(ev.msg)
            return _Converted(ev, c.cloud, c.no_return, c.total)
        if ev.kind in ("color", "depth"):
            compressed = hasattr(ev.msg, "format") and not hasattr(ev.msg, "encoding")
            img = compressed_image_from_ros(ev.msg) if compressed else image_from_ros(ev.msg)
            return _Converted(ev, img)
        if ev.kind == "info":
            return _Converted(ev, camera_info_from_ros(ev.msg))
        return _Converted(ev, ev.msg)
    except ConversionError as exc:
        return _Converted(ev, exc)


_END = object()


def _prefetch(events: Iterator[BagEvent], depth: int) -> Iterator[_Converted]:
    """Read and convert ahead in a thread; a BagError is re-raised in the caller's thread."""
    q: queue.Queue[Any] = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def work() -> None:
        try:
            for ev in events:
                item = _convert(ev)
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


class BagMapper:
    """Maps one bag into a :class:`TerrainMap` (see the module docstring).

    Perception: geometry only. Friction stays unknown; traversability uses
    ``mu_assumed`` for every cell with a slope (and says so).
    """

    def __init__(
        self,
        cfg: ServiceConfig,
        *,
        world_frame: str,
        mu_assumed: float | None,
        progress: Callable[[float, float, dict[str, int]], None] | None = None,
        prefetch: int = 8,
    ) -> None:
        from service.orchestrator import map_params_from_config

        params = map_params_from_config(cfg)
        trav = params.trav
        if mu_assumed is not None:
            trav = dataclasses.replace(trav, mu_default=mu_assumed)
        self.params = dataclasses.replace(params, frame=world_frame, trav=trav)
        self.map = TerrainMap(self.params)
        self.cfg = cfg
        self.world_frame = world_frame
        self.poses = PoseBuffer(
            horizon_s=cfg.service.pose_buffer_s, tolerance_s=cfg.service.pose_tolerance_s
        )
        self.progress = progress
        self.prefetch = prefetch
        self.stats: dict[str, int] = {
            "scans": 0,
            "scans_empty": 0,
            "points": 0,
            "points_no_return": 0,
            "no_pose": 0,
            "bad_messages": 0,
            "transforms": 0,
            "frames_camera": 0,
            "frames_unpaired": 0,
            "trav_updates": 0,
        }
        self._pending: deque[PointCloud] = deque()
        self._newest_tf_ns = -1
        self._color: dict[int, Image] = {}
        self._depth: dict[int, DepthImage] = {}
        self._info: CameraInfo | None = None

    # -- the loop ------------------------------------------------------------------------
    def run(self, bag: Bag, choice: TopicChoice) -> MapRun:
        """Read every chosen message and map it; a broken bag ends the run early (``error``)."""
        result = MapRun(world_frame=self.world_frame)
        t0 = time.perf_counter()
        span = max(bag.end_ns - bag.start_ns, 1)
        last_progress = 0.0
        log_ns = bag.start_ns
        try:
            for item in _prefetch(bag.events(choice), self.prefetch):
                log_ns = item.event.log_ns
                self._handle(item)
                now = time.perf_counter()
                if self.progress is not None and now - last_progress > 0.1:
                    last_progress = now
                    self.progress((log_ns - bag.start_ns) / 1e9, span / 1e9, self.stats)
        except BagError as exc:
            result.error = str(exc)
        self._drain(final=True)
        self._fuse()
        if self.progress is not None:
            self.progress((log_ns - bag.start_ns) / 1e9, span / 1e9, self.stats)
        result.wall_s = time.perf_counter() - t0
        result.bag_s = (log_ns - bag.start_ns) / 1e9 if result.error else span / 1e9
        result.stats = dict(self.stats)
        return result

    def _handle(self, item: _Converted) -> None:
        ev, value = item.event, item.value
        if isinstance(value, ConversionError):
            self.stats["bad_messages"] += 1
            log.warning("skipping a message on %s: %s", ev.topic, value)
            return
        kind = ev.kind
        if kind in ("tf", "tf_static"):
            try:
                tfs = add_tf_message(self.poses, value, static=kind == "tf_static")
            except ConversionError as exc:
                self.stats["bad_messages"] += 1
                log.warning("skipping a transform on %s: %s", ev.topic, exc)
                return
            self.stats["transforms"] += len(tfs)
            if kind == "tf" and tfs:
                self._newest_tf_ns = max(self._newest_tf_ns, *(t.stamp_ns for t in tfs))
            self._drain(final=False)
        elif kind == "lidar":
            self.stats["points"] += item.total
            self.stats["points_no_return"] += item.no_return
            self._pending.append(value)
            self._drain(final=False)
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
            log.warning("skipping %s on %s: not a %s image", type(value).__name__, ev.topic, kind)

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

    def _drain(self, *, final: bool) -> None:
        """Integrate waiting scans, in order, once the TF has reached their stamps."""
        tol = int(self.poses.tolerance_s * 1e9)
        while self._pending:
            cloud = self._pending[0]
            T = self.poses.lookup(self.world_frame, cloud.frame, cloud.stamp_ns)
            if T is None and not final and self._newest_tf_ns < cloud.stamp_ns + tol:
                return  # its pose may still come
            self._pending.popleft()
            if T is None:
                self.stats["no_pose"] += 1
                continue
            self._integrate(cloud, T)

    def _integrate(self, cloud: PointCloud, T: Any) -> None:
        g = self.cfg.geometry
        if len(cloud) == 0:
            self.stats["scans_empty"] += 1
            return
        try:
            self.map.integrate_scan(
                cloud.xyz,
                T,
                cloud.stamp_ns * 1e-9,
                min_range=g.min_range_m,
                max_range=g.max_range_m,
            )
        except ValueError as exc:
            self.stats["bad_messages"] += 1
            log.warning("skipping scan %d: %s", cloud.stamp_ns, exc)
            return
        self.stats["scans"] += 1
        self._fuse()

    def _fuse(self) -> None:
        window = self.map.take_dirty()
        if window.empty:
            return
        self.map.update_traversability(window)
        self.stats["trav_updates"] += 1

    # -- results -------------------------------------------------------------------------
    def layers(self) -> dict[str, np.ndarray[Any, Any]]:
        """The output layers: slope_deg float32 (NaN unknown), friction_mu float32 (NaN
        unknown), traversability int8 (-1 unknown, 0..100)."""
        from workers.traversability import to_occupancy_int8

        L = self.map.layers
        return {
            "slope_deg": np.degrees(L["alpha"]).astype(np.float32),
            "friction_mu": self.map.mu_layer().astype(np.float32),
            "traversability": to_occupancy_int8(L["trav"]),
        }
