"""A faithful Python model of Nav2's StaticLayer and the costmap update cycle around it.

Read from navigation2's ``jazzy`` branch (commit f4108e5b1, as stored); each
behaviour names the file and function it copies:

* ``nav2_costmap_2d/plugins/static_layer.cpp``: ``incomingMap`` (the first
  map is processed at once, every later one only buffered in
  ``map_buffer_``, under the layer's mutex), ``incomingUpdate`` (pasted into
  the layer's own ``costmap_`` at once, after the bounds and frame checks;
  sets ``has_updated_data_``), ``updateBounds`` (processes the buffered map,
  then reports the whole layer ``x_, y_, width_, height_`` when
  ``has_updated_data_``), ``updateCosts`` (true overwrite or maximum into the
  master), ``processMap`` (resize master or layer, ``interpretValue`` every
  cell, bounds to the whole map), ``interpretValue`` (unknown / lethal /
  trinary / scaled).
* ``nav2_costmap_2d/src/layered_costmap.cpp``: ``LayeredCostmap`` (master
  default value 255 with ``track_unknown_space`` else 0, size not locked),
  ``updateMap`` (bounds from every plugin, ``worldToMapEnforceBounds``,
  ``resetMap`` of the area, then ``updateCosts``), ``resizeMap`` (locks the
  size, resets the master, ``matchSize`` on every plugin).
* ``nav2_costmap_2d/src/costmap_2d_ros.cpp``: ``mapUpdateLoop`` (a
  ``WallRate`` at ``update_frequency``, default 5 Hz, calling ``updateMap``),
  its thread apart from the executor that runs the subscription callbacks.
* ``nav2_costmap_2d/src/costmap_2d.cpp``: ``mapToWorld`` (cell centres),
  ``worldToMapEnforceBounds``, ``resetMapToValue``; the layer's mutex is a
  ``std::recursive_mutex`` (``costmap_2d.hpp``, ``mutex_t``).
* ``nav2_util/include/nav2_util/validate_messages.hpp``: ``validateMsg`` for
  OccupancyGrid (non-empty frame, ``nanosec < 1e9``, resolution > 1e-6,
  non-empty, ``data.size() == width * height``, sides <= INT16_MAX).
* rmw_zenoh's subscription queue (``rmw_subscription_data.cpp``,
  ``SubscriptionData::add_new_message``): KEEP_LAST depth, the oldest message
  dropped when full; the map subscription is KEEP_LAST 1 (static_layer.cpp
  ``onInitialize``, transient local), updates SystemDefaultsQoS (rmw_zenoh's
  default depth, 42). rclcpp's executor takes ready subscriptions in
  registration order (map first, then updates), one message each.

Only the non-rolling global costmap with ``subscribe_to_updates: true`` is
modelled (the case a map from travmap feeds); footprint clearing and extra
bounds are off (their defaults).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

NO_INFORMATION = 255
LETHAL_OBSTACLE = 254
FREE_SPACE = 0
EPSILON = 1e-5  # static_layer.cpp: #define EPSILON 1e-5
INT16_MAX = 32767
RMW_ZENOH_DEFAULT_DEPTH = 42  # rmw_zenoh qos.cpp: the depth of a SYSTEM_DEFAULT history


@dataclass(frozen=True, kw_only=True)
class Params:
    """The costmap parameters the StaticLayer reads (costmap_2d_ros.cpp defaults)."""

    track_unknown_space: bool = False
    use_maximum: bool = False
    lethal_cost_threshold: int = 100
    unknown_cost_value: int = 255
    trinary_costmap: bool = True
    update_frequency: float = 5.0


def interpret(values: npt.NDArray[np.int8], p: Params) -> npt.NDArray[np.uint8]:
    """``StaticLayer::interpretValue`` on an int8 array (as unsigned char: -1 -> 255)."""
    v = values.astype(np.int8).view(np.uint8).astype(np.int32)
    lethal = max(min(p.lethal_cost_threshold, 100), 0)  # getParameters: "Enforce bounds"
    # double scale = value / lethal; return scale * LETHAL_OBSTACLE (truncated to uchar)
    with np.errstate(divide="ignore", invalid="ignore"):
        scaled = np.floor(v.astype(np.float64) / lethal * LETHAL_OBSTACLE)
    out = np.where(v >= lethal, LETHAL_OBSTACLE, FREE_SPACE if p.trinary_costmap else scaled)
    unknown = v == p.unknown_cost_value
    out = np.where(unknown, NO_INFORMATION if p.track_unknown_space else FREE_SPACE, out)
    return out.astype(np.uint8)


def valid_map(m: Any) -> bool:
    """``nav2_util::validateMsg(const nav_msgs::msg::OccupancyGrid &)``."""
    info = m.info
    return bool(
        m.header.frame_id
        and m.header.stamp.nanosec < 1_000_000_000
        and info.resolution > 1e-6
        and info.width > 0
        and info.height > 0
        and len(m.data) == info.width * info.height
        and info.width <= INT16_MAX
        and info.height <= INT16_MAX
    )


class Costmap2D:
    """The parts of ``Costmap2D`` the cycle uses: a uint8 grid, origin, resolution."""

    def __init__(self, default_value: int = 0) -> None:
        self.size_x = self.size_y = 0
        self.resolution = 0.0
        self.origin_x = self.origin_y = 0.0
        self.default_value = default_value
        self.costmap: npt.NDArray[np.uint8] = np.zeros((0, 0), np.uint8)
        self.mutex = threading.RLock()  # costmap_2d.hpp: typedef std::recursive_mutex mutex_t

    def resize_map(self, sx: int, sy: int, res: float, ox: float, oy: float) -> None:
        """``Costmap2D::resizeMap``: new size, every cell ``default_value`` (resetMaps)."""
        self.resolution, self.origin_x, self.origin_y = res, ox, oy
        with self.mutex:
            self.size_x, self.size_y = sx, sy
            self.costmap = np.full((sy, sx), self.default_value, np.uint8)

    def map_to_world(self, mx: int, my: int) -> tuple[float, float]:
        """``Costmap2D::mapToWorld``: the cell's centre."""
        return (
            self.origin_x + (mx + 0.5) * self.resolution,
            self.origin_y + (my + 0.5) * self.resolution,
        )

    def world_to_map_enforce_bounds(self, wx: float, wy: float) -> tuple[int, int]:
        """``Costmap2D::worldToMapEnforceBounds``."""

        def one(w: float, o: float, n: int) -> int:
            if w < o:
                return 0
            if w > self.resolution * n + o:
                return n - 1
            return int((w - o) / self.resolution)

        return one(wx, self.origin_x, self.size_x), one(wy, self.origin_y, self.size_y)


class StaticLayer(Costmap2D):
    """``nav2_costmap_2d::StaticLayer`` with ``subscribe_to_updates: true``, not rolling."""

    def __init__(self, layered: LayeredCostmap, p: Params) -> None:
        super().__init__()
        self.layered = layered
        self.p = p
        self.map_received = False
        self.map_received_in_update_bounds = False
        self.map_buffer: Any = None
        self.has_updated_data = False
        self.x = self.y = self.width = self.height = 0
        self.map_frame = ""
        self.current = False
        # What the model saw, for the tests: updates ignored, maps rejected or buffered over.
        self.ignored_updates = 0
        self.rejected_maps = 0
        self.replaced_buffers = 0
        self.buffered_maps = 0

    def match_size(self) -> None:
        """``CostmapLayer::matchSize`` / ``StaticLayer::matchSize``: the master's size."""
        m = self.layered.master
        self.resize_map(m.size_x, m.size_y, m.resolution, m.origin_x, m.origin_y)

    def process_map(self, new_map: Any) -> None:
        """``StaticLayer::processMap``."""
        sx, sy = int(new_map.info.width), int(new_map.info.height)
        res = float(new_map.info.resolution)
        ox, oy = float(new_map.info.origin.position.x), float(new_map.info.origin.position.y)
        master = self.layered.master

        def differs(a: float, b: float) -> bool:
            return not abs(a - b) < EPSILON  # StaticLayer::isEqual

        if (
            master.size_x != sx
            or master.size_y != sy
            or differs(master.resolution, res)
            or differs(master.origin_x, ox)
            or differs(master.origin_y, oy)
            or not self.layered.size_locked
        ):
            self.layered.resize_map(sx, sy, res, ox, oy, size_locked=True)
        elif (
            self.size_x != sx
            or self.size_y != sy
            or differs(self.resolution, res)
            or differs(self.origin_x, ox)
            or differs(self.origin_y, oy)
        ):
            self.resize_map(sx, sy, res, ox, oy)
        with self.mutex:
            data = np.asarray(new_map.data, dtype=np.int8).reshape(sy, sx)
            self.costmap = interpret(data, self.p)
            self.map_frame = new_map.header.frame_id
            self.x = self.y = 0
            self.width, self.height = self.size_x, self.size_y
            self.has_updated_data = True
            self.current = True

    def incoming_map(self, new_map: Any) -> None:
        """``StaticLayer::incomingMap``: the first map at once, later ones buffered."""
        if not valid_map(new_map):
            self.rejected_maps += 1
            return
        if not self.map_received:
            self.process_map(new_map)
            self.map_received = True
            return
        with self.mutex:
            if self.map_buffer is not None:
                self.replaced_buffers += 1
            self.map_buffer = new_map
            self.buffered_maps += 1

    def incoming_update(self, update: Any) -> None:
        """``StaticLayer::incomingUpdate``: pasted into this layer's grid at once."""
        with self.mutex:
            ux, uy, uw, uh = int(update.x), int(update.y), int(update.width), int(update.height)
            if (
                uy < self.y
                or self.y + self.height < uy + uh
                or ux < self.x
                or self.x + self.width < ux + uw
            ):
                self.ignored_updates += 1  # "Map update ignored. Exceeds bounds of static layer."
                return
            if update.header.frame_id != self.map_frame:
                self.ignored_updates += 1  # "Map update ignored. Current map is in frame ..."
                return
            data = np.asarray(update.data, dtype=np.int8).reshape(uh, uw)
            self.costmap[uy : uy + uh, ux : ux + uw] = interpret(data, self.p)
            self.has_updated_data = True

    def update_bounds(self, bounds: list[float]) -> None:
        """``StaticLayer::updateBounds`` (not rolling); ``bounds``: [min_x, min_y, max_x, max_y]."""
        if not self.map_received:
            self.map_received_in_update_bounds = False
            return
        self.map_received_in_update_bounds = True
        with self.mutex:
            if self.map_buffer is not None:  # "If there is a new available map, load it."
                self.process_map(self.map_buffer)
                self.map_buffer = None
            if not self.has_updated_data:  # has_extra_bounds_ is false (no extra bounds)
                return
            wx, wy = self.map_to_world(self.x, self.y)
            bounds[0], bounds[1] = min(wx, bounds[0]), min(wy, bounds[1])
            wx, wy = self.map_to_world(self.x + self.width, self.y + self.height)
            bounds[2], bounds[3] = max(wx, bounds[2]), max(wy, bounds[3])
            self.has_updated_data = False

    def update_costs(self, master: Costmap2D, i0: int, j0: int, i1: int, j1: int) -> None:
        """``StaticLayer::updateCosts`` -> ``CostmapLayer::updateWithTrueOverwrite`` / ``Max``."""
        with self.mutex:
            if not self.map_received_in_update_bounds:
                return  # "Can't update static costmap layer, no map received"
            src = self.costmap[j0:j1, i0:i1]
            if not self.p.use_maximum:
                master.costmap[j0:j1, i0:i1] = src
            else:
                dst = master.costmap[j0:j1, i0:i1]
                take = (src != NO_INFORMATION) & ((dst == NO_INFORMATION) | (dst < src))
                dst[take] = src[take]
            self.current = True


class LayeredCostmap:
    """``nav2_costmap_2d::LayeredCostmap`` with one plugin (the StaticLayer), no filters."""

    def __init__(self, p: Params) -> None:
        self.master = Costmap2D(NO_INFORMATION if p.track_unknown_space else FREE_SPACE)
        self.size_locked = False
        self.layer = StaticLayer(self, p)
        self.initialized = False

    def resize_map(
        self, sx: int, sy: int, res: float, ox: float, oy: float, *, size_locked: bool
    ) -> None:
        """``LayeredCostmap::resizeMap``."""
        with self.master.mutex:
            self.size_locked = size_locked
            self.master.resize_map(sx, sy, res, ox, oy)
            self.layer.match_size()

    def update_map(self) -> None:
        """``LayeredCostmap::updateMap`` (not rolling; the robot pose plays no part)."""
        with self.master.mutex:
            b = [float("inf"), float("inf"), -float("inf"), -float("inf")]
            self.layer.update_bounds(b)
            if self.master.size_x == 0:
                return
            x0, y0 = self.master.world_to_map_enforce_bounds(b[0], b[1])
            xn, yn = self.master.world_to_map_enforce_bounds(b[2], b[3])
            x0, y0 = max(0, x0), max(0, y0)
            xn = min(self.master.size_x, xn + 1)
            yn = min(self.master.size_y, yn + 1)
            if xn < x0 or yn < y0:
                return
            self.master.costmap[y0:yn, x0:xn] = self.master.default_value  # resetMap
            self.layer.update_costs(self.master, x0, y0, xn, yn)
            self.initialized = True


class Costmap2DROS:
    """A global costmap node: an executor thread for the callbacks, the update loop's thread.

    ``deliver_map`` / ``deliver_update`` are what rmw_zenoh does on a sample
    (queue it, KEEP_LAST); the executor runs the callbacks; ``mapUpdateLoop``
    calls ``updateMap`` at ``update_frequency`` on a ``WallRate``. After each
    cycle, ``on_cycle(t, master copy)`` is called (``t`` monotonic seconds).
    """

    def __init__(self, p: Params, on_cycle: Any = None) -> None:
        self.p = p
        self.costmap = LayeredCostmap(p)
        self.on_cycle = on_cycle
        self._maps: deque[Any] = deque(maxlen=1)  # KEEP_LAST 1 (transient local)
        self._updates: deque[Any] = deque(maxlen=RMW_ZENOH_DEFAULT_DEPTH)
        self._cv = threading.Condition()
        self._stop = False
        self.lost = {"maps": 0, "updates": 0}  # pushed out of a full KEEP_LAST queue
        self.cycles = 0
        self._threads = [
            threading.Thread(target=self._executor, name="nav2-executor", daemon=True),
            threading.Thread(target=self._map_update_loop, name="nav2-update", daemon=True),
        ]

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        for t in self._threads:
            t.join(timeout=5.0)

    def _deliver(self, q: deque[Any], kind: str, msg: Any) -> None:
        with self._cv:
            if len(q) == q.maxlen:
                self.lost[kind] += 1
            q.append(msg)
            self._cv.notify_all()

    def deliver_map(self, msg: Any) -> None:
        self._deliver(self._maps, "maps", msg)

    def deliver_update(self, msg: Any) -> None:
        self._deliver(self._updates, "updates", msg)

    def _executor(self) -> None:
        layer = self.costmap.layer
        while True:
            with self._cv:
                while not (self._maps or self._updates or self._stop):
                    self._cv.wait()
                if self._stop:
                    return
                # Ready subscriptions in registration order, one message each.
                m = self._maps.popleft() if self._maps else None
                u = self._updates.popleft() if self._updates else None
            if m is not None:
                layer.incoming_map(m)
            if u is not None:
                layer.incoming_update(u)

    def _map_update_loop(self) -> None:
        period = 1.0 / self.p.update_frequency
        next_t = time.monotonic()
        while True:
            self.costmap.update_map()
            self.cycles += 1
            if self.on_cycle is not None:
                with self.costmap.master.mutex:
                    snap = self.costmap.master.costmap.copy()
                self.on_cycle(time.monotonic(), snap)
            # rclcpp::WallRate::sleep: until the next period boundary (resets if late).
            next_t += period
            now = time.monotonic()
            next_t = max(next_t, now)
            with self._cv:
                if self._cv.wait_for(lambda: self._stop, timeout=max(0.0, next_t - now)):
                    return
