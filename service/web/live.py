"""What a live viewer keeps of a running service: map layers, pose, path, plan, health, workers.

:class:`LiveMap` is fed decoded messages by the monitor (``travmap monitor
--web/--foxglove``) and read by the web page's server and the Foxglove
bridge. It holds, per map topic, the newest *full* grid, rebuilt from the stream's
full grids and windows (``map/<layer>/**``) by a
:class:`schemas.windows.GridAssembler`; readers learn what changed
from :attr:`LiveMap.version` and the per-layer :class:`LayerState` windows,
so they send changed rectangles, not whole maps.

Frames: grids, the path and the plan are in the map frame (metres); the
pose is ``T_map_base`` from the ``tf`` key. The plan is the service's newest
``map/plan`` reply for a goal an operator set (:meth:`LiveMap.on_plan`).
Times: ``*_ns`` are Unix nanoseconds (the messages' stamps and publish
times), ``*_s`` monotonic seconds of this process (ages).

The page's binary frame (:func:`layer_frame`) is::

    u32 little-endian header length | header (UTF-8 JSON) | codes | [interpolated]

``codes``: one uint8 per cell of ``header.window`` = ``(i0, i1, j0, j1)``,
rows i0..i1-1 (south to north), each columns j0..j1-1; the colour codes of
:func:`service.render.codes` (0 unknown). For ``traversability`` the masks
the grid has follow as planes of the same size, named in ``header.planes``:
``interpolated`` (1 where eqs. 16-18 filled the cell) and ``assumed`` (1
where the friction is the service's assumption, not a measurement).
"""

from __future__ import annotations

import asyncio
import json
import math
import struct
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from schemas.messages import GridMap, GridWindow, Health, MaterialEstimate, PointCloud, Transform
from schemas.windows import GridAssembler
from service.render import LAYERS, LayerStyle, codes

__all__ = [
    "LayerState",
    "LiveMap",
    "Window",
    "layer_frame",
    "pose_xy_yaw",
]

Window = tuple[int, int, int, int]  # (i0, i1, j0, j1), half-open cell rectangle

#: The map topics under the robot's root.
MAP_TOPICS: Final = ("map/traversability", "map/slope", "map/friction", "map/confidence")
#: A path point is kept when the robot moved this far from the last one, metres.
PATH_STEP_M: Final = 0.05
PATH_MAX: Final = 20_000
#: A node whose health is older than this many report periods is shown as silent.
SILENT_AFTER_S: Final = 3.0
#: Signs of a restart within this many seconds are one restart.
RESTART_DEBOUNCE_S: Final = 5.0


def _whole(grid: GridMap) -> Window:
    h, w = grid.spec.shape
    return (0, h, 0, w)


def union(a: Window | None, b: Window) -> Window:
    """The bounding rectangle of two windows (``a`` None: ``b``)."""
    if a is None:
        return b
    return (min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3]))


def pose_xy_yaw(t: Transform) -> tuple[float, float, float]:
    """x, y (metres) and heading (radians, from +x towards +y) of a ``T_map_base``."""
    m = t.matrix
    return float(m[0, 3]), float(m[1, 3]), math.atan2(float(m[1, 0]), float(m[0, 0]))


@dataclass
class LayerState:
    """The newest full grid of one map topic and when it changed.

    version: counts this topic's messages (readers compare it with theirs).
    window: what the newest message changed. reset_version: the version of the
    last new grid (a reader that saw an older one must start over).
    pub_ns: when the service published it (the attachment), else when it arrived.
    """

    grid: GridMap
    version: int
    window: Window
    reset_version: int
    pub_ns: int
    recv_ns: int
    #: (version, window) of the recent messages, newest last
    history: deque[tuple[int, Window]] = field(default_factory=lambda: deque(maxlen=64))

    def changed_since(self, seen: int) -> tuple[Window, bool] | None:
        """What a reader that last saw version ``seen`` must redraw: (window, whole grid?).

        None when nothing changed. The whole grid when a new grid came since,
        or the reader is further behind than the history reaches.
        """
        h, w = self.grid.spec.shape
        if seen >= self.version:
            return None
        if seen < self.reset_version or not self.history or self.history[0][0] > seen + 1:
            return (0, h, 0, w), True
        win: Window | None = None
        for v, wnd in self.history:
            if v > seen:
                win = union(win, wnd)
        return (win if win is not None else (0, h, 0, w)), False


def _plane(arr: npt.NDArray[Any], win: Window) -> bytes:
    i0, i1, j0, j1 = win
    return np.ascontiguousarray(arr[i0:i1, j0:j1]).tobytes()


def layer_frame(style: LayerStyle, state: LayerState, win: Window, *, full: bool) -> bytes | None:
    """The page's binary frame for ``win`` of the layer ``style`` (None: the grid lacks it)."""
    grid = state.grid
    raw = grid.layers.get(style.field)
    if raw is None:
        return None
    i0, i1, j0, j1 = win
    part = raw[i0:i1, j0:j1]
    planes = [codes(style, style.values(part)).tobytes()]
    names = ["codes"]
    if style.name == "traversability":
        # Masks marked on the page: interpolated (eqs. 16-18) and assumed friction.
        for mask in ("interpolated", "assumed"):
            m = grid.layers.get(mask)
            if m is not None and grid.kinds.get(mask) == "mask":
                planes.append(_plane(m.astype(np.uint8, copy=False), win))
                names.append(mask)
    header = {
        "type": "layer",
        "layer": style.name,
        "seq": grid.seq,
        "stamp_ns": grid.stamp_ns,
        "pub_ns": state.pub_ns,
        "sent_ns": time.time_ns(),
        "spec": grid.spec.to_dict(),
        "window": [i0, i1, j0, j1],
        "full": full,
        "planes": names,
    }
    head = json.dumps(header).encode()
    return struct.pack("<I", len(head)) + head + b"".join(planes)


@dataclass
class NodeHealth:
    health: Health
    recv_s: float
    prev: Health | None = None


@dataclass
class LiveMap:
    """Everything a live view shows, kept up to date by :meth:`on_grid` and friends.

    node: the service's health node name (restarts are told from its reports).
    clock: monotonic seconds. Readers wait on :meth:`listen`'s event.
    """

    node: str = "travmap"
    clock: Callable[[], float] = time.monotonic
    layers: dict[str, LayerState] = field(default_factory=dict)
    version: int = 0
    pose: Transform | None = None
    pose_version: int = 0
    path: deque[tuple[float, float]] = field(default_factory=lambda: deque(maxlen=PATH_MAX))
    path_version: int = 0
    statics: dict[str, Transform] = field(default_factory=dict)
    health: dict[str, NodeHealth] = field(default_factory=dict)
    health_version: int = 0
    workers: dict[str, bool] = field(default_factory=dict)
    #: role, backend, capacity from a worker's token key, when it carries them
    worker_info: dict[str, dict[str, str]] = field(default_factory=dict)
    materials: MaterialEstimate | None = None
    materials_recv_s: float | None = None
    materials_version: int = 0
    cloud: PointCloud | None = None
    cloud_version: int = 0
    #: the newest map/plan reply (service.pipelines.planning) for an operator's goal, or None
    plan: dict[str, Any] | None = None
    plan_version: int = 0
    material_names: dict[int, str] = field(default_factory=dict)
    #: times the service came back with counters or grid seq reset
    restarts: int = 0
    last_restart_s: float | None = None
    _listeners: set[asyncio.Event] = field(default_factory=set)
    _asm: dict[str, GridAssembler] = field(default_factory=dict)

    def listen(self) -> asyncio.Event:
        """An event set on every update (the reader clears it); :meth:`unlisten` when done."""
        ev = asyncio.Event()
        self._listeners.add(ev)
        return ev

    def unlisten(self, ev: asyncio.Event) -> None:
        self._listeners.discard(ev)

    def touch(self) -> None:
        """Wake the readers (something they show changed, e.g. a material's name)."""
        self._bump()

    def _bump(self) -> int:
        self.version += 1
        for ev in self._listeners:
            ev.set()
        return self.version

    # -- inputs ------------------------------------------------------------------------

    def on_grid(
        self, topic: str, msg: GridMap | GridWindow, *, pub_ns: int | None = None
    ) -> LayerState | None:
        """A full grid or a window of the stream ``topic`` (e.g. ``"map/traversability"``).

        Returns the layer's new state, or None when the message changed nothing
        (a stale window, or one before any full grid: the assembler counts them).
        A full grid counts as all cells changed; a new spec, or a full grid whose
        seq went back (a restarted service), makes readers start over.
        """
        prev = self.layers.get(topic)
        asm = self._asm.setdefault(topic, GridAssembler())
        held_seq = asm.seq
        if not asm.push(msg):
            return None
        grid = asm.grid
        assert grid is not None
        # A restarted service: what is held now is older than before (a full grid at
        # the held seq is the idle refresh; one overtaken by windows has them pasted
        # again, so the seq held is the same as before).
        went_back = isinstance(msg, GridMap) and held_seq is not None and (asm.seq or 0) < held_seq
        if went_back and topic == MAP_TOPICS[0]:
            self._restarted()
        fresh = prev is None or prev.grid.spec != grid.spec or went_back
        win = msg.window if isinstance(msg, GridWindow) else _whole(grid)
        self._bump()
        v = prev.version + 1 if prev is not None else 1  # per layer, so gaps can be told
        now_ns = time.time_ns()
        reset = prev.reset_version if prev is not None and not fresh else v
        state = LayerState(grid=grid, version=v, window=win, reset_version=reset,
                           pub_ns=pub_ns or now_ns, recv_ns=now_ns)  # fmt: skip
        if prev is not None and not fresh:
            state.history = prev.history
        state.history.append((v, win))
        self.layers[topic] = state
        return state

    def on_tf(self, t: Transform, *, static: bool = False) -> None:
        """A transform from ``tf`` (the robot: ``map -> base_link``) or ``tf_static``."""
        if static:
            self.statics[t.child] = t
            self._bump()
            return
        if self.pose is not None and t.child == self.pose.child and t.stamp_ns < self.pose.stamp_ns:
            if self.pose.stamp_ns - t.stamp_ns > 5_000_000_000:
                self.path.clear()  # stamps went back by seconds: a new run, a new path
            else:
                return  # a late one
        self.pose = t
        self.pose_version += 1
        x, y, _ = pose_xy_yaw(t)
        if not self.path or math.dist(self.path[-1], (x, y)) >= PATH_STEP_M:
            self.path.append((x, y))
            self.path_version += 1
        self._bump()

    def on_health(self, h: Health) -> None:
        """A health report of any node (the service, a worker, the simulator)."""
        prev = self.health.get(h.node)
        if prev is not None and h.stamp_ns <= prev.health.stamp_ns:
            return
        if prev is not None and h.node == self.node and _went_down(prev.health, h):
            self._restarted()
            prev = None
        self.health[h.node] = NodeHealth(h, self.clock(), prev.health if prev else None)
        self.health_version += 1
        self._bump()

    def on_worker(self, key: str, alive: bool) -> None:
        """A liveliness change under ``perception/workers/``: ``key`` is the full token key,
        ``.../perception/workers/<name>[/<role>/<backend>/<capacity>]``."""
        marker = "/perception/workers/"
        at = key.find(marker)
        rest = key[at + len(marker) :] if at >= 0 else key
        name, *info = rest.split("/")
        if not name:
            return
        self.workers[name] = alive
        if len(info) == 3:
            self.worker_info[name] = {"role": info[0], "backend": info[1], "capacity": info[2]}
        self._bump()

    def on_materials(self, m: MaterialEstimate) -> None:
        self.materials, self.materials_recv_s = m, self.clock()
        self.materials_version += 1
        self._bump()

    def on_cloud(self, c: PointCloud) -> None:
        self.cloud = c
        self.cloud_version += 1
        self._bump()

    def on_plan(self, reply: dict[str, Any] | None) -> None:
        """A ``map/plan`` reply (found or not) for a goal set on a viewer; None clears it."""
        self.plan = reply
        self.plan_version += 1
        self._bump()

    def _restarted(self) -> None:
        # Counters and grid seq both go back on one restart: count it once.
        now = self.clock()
        if self.last_restart_s is None or now - self.last_restart_s > RESTART_DEBOUNCE_S:
            self.restarts += 1
        self.last_restart_s = now

    # -- outputs -----------------------------------------------------------------------

    def layer(self, name: str) -> tuple[LayerStyle, LayerState | None]:
        style = LAYERS[name]
        return style, self.layers.get(style.topic)

    def service_state(self) -> str:
        """``waiting`` (never heard), ``up``, ``silent`` (no report for SILENT_AFTER_S)."""
        nh = self.health.get(self.node)
        if nh is None:
            return "waiting"
        return "silent" if self.clock() - nh.recv_s > SILENT_AFTER_S else "up"

    def health_json(self) -> dict[str, Any]:
        """The health side panel: the service, the VLM, the workers, restarts (JSON-ready)."""
        now = self.clock()
        out: dict[str, Any] = {
            "type": "health",
            "service": self.service_state(),
            "restarts": self.restarts,
            "restart_age_s": None if self.last_restart_s is None else now - self.last_restart_s,
            "nodes": {},
            "workers": workers_json(self),
            "vlm": vlm_json(self),
            "friction": friction_json(self),
        }
        for node, nh in self.health.items():
            h = nh.health
            out["nodes"][node] = {
                "status": h.status,
                "age_s": round(now - nh.recv_s, 3),
                "counters": dict(h.counters),
                "rates": rates(nh.prev, h),
                "gauges": {k: (v if math.isfinite(v) else None) for k, v in h.gauges.items()},
                "drops": sum(v for k, v in h.counters.items() if k.endswith(":dropped")),
            }
        return out


def _went_down(prev: Health, cur: Health) -> bool:
    """Any counter that went down: the node started again from zero."""
    return any(cur.counters.get(k, v) < v for k, v in prev.counters.items())


def rates(prev: Health | None, cur: Health) -> dict[str, float]:
    """Per-second rates of every counter between two reports (report stamps)."""
    if prev is None or cur.stamp_ns <= prev.stamp_ns:
        return {}
    dt = (cur.stamp_ns - prev.stamp_ns) * 1e-9
    out = {}
    for k, v in cur.counters.items():
        a = prev.counters.get(k)
        if a is not None and v >= a and not k.startswith("bus_"):
            out[k] = round((v - a) / dt, 3)
    return out


def worker_load(gauges: dict[str, float]) -> float | None:
    """How busy a worker is, 0..1 (and above: queued): ``in_flight / capacity`` from its
    load or health report (service.perception.worker), else a ``load`` gauge, else None."""
    n, cap = gauges.get("in_flight"), gauges.get("capacity")
    if n is not None and cap and math.isfinite(n) and math.isfinite(cap) and cap > 0:
        return n / cap
    v = gauges.get("load")
    return v if v is not None and math.isfinite(v) else None


def workers_json(live: LiveMap) -> dict[str, Any]:
    """Live workers (liveliness tokens) and their load, from ``perception/load/<worker>``
    or ``health/<worker>`` when sent."""
    now = live.clock()
    items = {}
    for name, alive in sorted(live.workers.items()):
        nh = live.health.get(name)
        items[name] = {
            "alive": alive,
            "load": None if nh is None else worker_load(nh.health.gauges),
            "health_age_s": None if nh is None else round(now - nh.recv_s, 3),
            **live.worker_info.get(name, {}),
        }
    return {"alive": sum(1 for w in items.values() if w["alive"]), "items": items}


def vlm_json(live: LiveMap) -> dict[str, Any]:
    """The VLM: requests and failures (service counters), the newest answer and its age."""
    nh = live.health.get(live.node)
    c = nh.health.counters if nh else {}
    m = live.materials
    return {
        "requests": c.get("vlm_requests"),
        "failures": c.get("vlm_failures"),
        "last_age_s": None
        if live.materials_recv_s is None
        else round(live.clock() - live.materials_recv_s, 3),
        "last_latency_s": None if m is None else m.latency_s,
        "source": None if m is None else m.source,
        "materials": [] if m is None else [
            {"name": x.name, "mu": x.mu, "confidence": x.confidence} for x in m.materials
        ],
    }  # fmt: skip


#: Friction older than this is shown as stale, seconds (the friction cache's stale_s default).
STALE_FRICTION_S: Final = 30.0


def friction_json(live: LiveMap, stale_s: float = STALE_FRICTION_S) -> dict[str, Any]:
    """How fresh friction is: the age of the newest map/friction and of the newest VLM answer.

    ``stale``: neither was updated for ``stale_s`` while the map exists. The service's
    ``stale_friction_cells`` gauge, when it reports one, is passed through.
    """
    now = live.clock()
    fr = live.layers.get("map/friction")
    trav = live.layers.get("map/traversability")
    map_age = None if fr is None else round((time.time_ns() - fr.recv_ns) / 1e9, 3)
    vlm_age = None if live.materials_recv_s is None else round(now - live.materials_recv_s, 3)
    ages = [a for a in (map_age, vlm_age) if a is not None]
    nh = live.health.get(live.node)
    cells = nh.health.gauges.get("stale_friction_cells") if nh else None
    return {
        "map_age_s": map_age,
        "vlm_age_s": vlm_age,
        "stale": trav is not None and (not ages or min(ages) > stale_s),
        "stale_cells": cells if cells is None or math.isfinite(cells) else None,
    }
