"""``travmap monitor``: watch a running service -- its map, counters and rates, live.

The monitor is an ordinary subscriber: it listens to the four ``map/*``
streams (rebuilding each full grid, :mod:`service.web.live`), every node's
health report ``health/*`` (the service's counters and their rates between
two reports; the segmentation workers' load), the workers' liveliness
tokens under ``perception/workers/`` and the VLM's ``perception/materials``.
Every ``--interval`` seconds it prints one status line -- redrawn in place on
a terminal, one line per interval otherwise, a JSON object per line with
``--json`` -- with the map, the counters, the workers alive, whether
friction is stale, and whether the service went silent or restarted.

``--web HOST:PORT`` also serves the live page (service.web.server) and
``--foxglove HOST:PORT`` Foxglove's WebSocket (service.web.foxglove_bridge);
both also follow ``tf`` (pose and path), the latter the LiDAR scan. A goal
set on the page (shift-click, or a click in its "set goal" mode) or published
from Foxglove's 3D panel (a pose or point, service.web.foxglove_bridge) is planned
from the robot's newest pose by the service's ``map/plan`` queryable
(``--plan-radius`` the footprint); the path and its cost are drawn on every
page and published to Foxglove (``/travmap/plan``, ``/travmap/plan_info``),
and planned again as the robot drives (service.web.goal, ``REPLAN_MOVE_M``).

``--once`` waits (up to ``--timeout``) for one traversability grid and one
health report, prints them and exits: 0, or 1 with a message naming what
never came. ``--png FILE`` also writes the current traversability map as a
picture (service.render's traversability style: north-up, unknown grey).

Maps arrive as the service streams them (``map/<layer>/**``): the full grid
about once a second (and at once on joining: the service caches it) and the
changed window of every update in between, rebuilt here with
:class:`schemas.windows.GridAssembler`; the page is sent the same windows.
A link carries changes, not whole maps.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import shutil
import signal
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, TextIO

import numpy as np
import numpy.typing as npt

from schemas.codec import decode, read_publish_time
from schemas.errors import SchemaError
from schemas.messages import (
    GridMap,
    GridWindow,
    Health,
    MaterialEstimate,
    PointCloud,
    Transform,
)
from service.runtime.keys import Keys, validate_chunk
from service.web.live import LiveMap, friction_json, workers_json
from workers.grid import LETHAL, UNKNOWN

if TYPE_CHECKING:
    from service.runtime.bus import Bus, BusConfig, LivelinessWatch, Sample, Subscription
    from service.web.goal import PlanFn
    from service.web.server import ExplainFn

__all__ = [
    "MapSummary",
    "MonitorOptions",
    "MonitorState",
    "add_parser",
    "counter_rates",
    "format_status",
    "main",
    "render_traversability",
    "run_monitor",
    "summarize_traversability",
]

#: Health counters shown with their rates (the orchestrator's names).
RATE_COUNTERS: Final = ("scans", "frames_camera", "frames_segmented", "vlm_requests")
#: Short names for the status line.
_SHORT: Final = {
    "scans": "scans",
    "frames_camera": "cam",
    "frames_segmented": "seg",
    "vlm_requests": "vlm",
}
#: The map topics under the robot's root, in the order shown.
MAP_TOPICS: Final = ("map/traversability", "map/slope", "map/friction", "map/confidence")

EXIT_OK: Final = 0
EXIT_FAILURE: Final = 1
EXIT_USAGE: Final = 2


# --- what the monitor computes (pure) -------------------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True)
class MapSummary:
    """What one traversability grid holds.

    known: cells with a value 0..100 (measured or interpolated).
    interpolated: known cells filled by interpolation (eqs. 16-18).
    lethal: cells at ``LETHAL`` (100).
    mean_cost: mean occupancy (0 free .. 100 lethal) over the known cells;
    None when none is known. resolution: metres per cell. Percentages
    (``known_pct``, ``interpolated_pct``) are of all cells of the grid, so
    measured cells are ``known_pct - interpolated_pct``.
    """

    width: int
    height: int
    resolution: float
    frame: str
    seq: int
    stamp_ns: int
    known: int
    interpolated: int
    lethal: int
    mean_cost: float | None

    @property
    def cells(self) -> int:
        return self.width * self.height

    @property
    def known_pct(self) -> float:
        return 100.0 * self.known / self.cells if self.cells else 0.0

    @property
    def interpolated_pct(self) -> float:
        return 100.0 * self.interpolated / self.cells if self.cells else 0.0

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.update(
            cells=self.cells,
            known_pct=round(self.known_pct, 3),
            interpolated_pct=round(self.interpolated_pct, 3),
        )
        return d


def _occupancy(grid: GridMap) -> npt.NDArray[np.int8]:
    occ = grid.layers.get("occupancy")
    if occ is None or grid.kinds.get("occupancy") != "occupancy":
        msg = f"traversability grid has no 'occupancy' layer (layers: {sorted(grid.layers)})"
        raise ValueError(msg)
    return occ.astype(np.int8, copy=False)


def summarize_traversability(grid: GridMap) -> MapSummary:
    """Count what a ``map/traversability`` grid holds (see :class:`MapSummary`).

    Needs the ``occupancy`` layer (kind ``occupancy``); the ``interpolated``
    mask is optional (absent: nothing was interpolated). Raises ValueError
    without an occupancy layer.
    """
    occ = _occupancy(grid)
    known = occ != UNKNOWN
    n_known = int(np.count_nonzero(known))
    interp = grid.layers.get("interpolated")
    n_interp = 0
    if interp is not None and grid.kinds.get("interpolated") == "mask":
        n_interp = int(np.count_nonzero(interp & known))
    spec = grid.spec
    return MapSummary(
        width=spec.width,
        height=spec.height,
        resolution=spec.resolution,
        frame=spec.frame,
        seq=grid.seq,
        stamp_ns=grid.stamp_ns,
        known=n_known,
        interpolated=n_interp,
        lethal=int(np.count_nonzero(occ >= LETHAL)),
        # int64 sum: an int8 sum of a 1600 x 1600 grid would overflow.
        mean_cost=float(occ[known].sum(dtype=np.int64)) / n_known if n_known else None,
    )


def counter_rates(
    prev: Health | None, cur: Health, names: tuple[str, ...] = RATE_COUNTERS
) -> dict[str, float | None]:
    """Per-second rates of ``names`` between two health reports of one node.

    Time is the reports' own ``stamp_ns``. None where a rate cannot be told:
    no previous report, no time between them, a counter missing, or a counter
    that went down (the service restarted).
    """
    out: dict[str, float | None] = dict.fromkeys(names)
    if prev is None or prev.node != cur.node:
        return out
    dt = (cur.stamp_ns - prev.stamp_ns) * 1e-9
    if dt <= 0:
        return out
    for name in names:
        a, b = prev.counters.get(name), cur.counters.get(name)
        if a is not None and b is not None and b >= a:
            out[name] = (b - a) / dt
    return out


def _finite(v: float | None) -> float | None:
    """JSON has no NaN: unknown gauges become null."""
    return v if v is None or math.isfinite(v) else None


@dataclass
class _Topic:
    received: int = 0
    bytes: int = 0
    # at the previous tick, for rates
    mark_received: int = 0
    mark_bytes: int = 0


@dataclass
class MonitorState:
    """What the monitor has seen so far; fed by the subscriptions, read once per tick.

    ``clock``: seconds, monotonic (ages and rates of what arrives here).
    """

    keys: Keys
    node: str = "travmap"
    clock: Callable[[], float] = time.monotonic
    grid: GridMap | None = None
    summary: MapSummary | None = None
    grid_recv_s: float | None = None
    health: Health | None = None
    prev_health: Health | None = None
    health_recv_s: float | None = None
    #: traversability grids this monitor's queue dropped unread (the bus's counter);
    #: not seq gaps: the service numbers all its map topics with one seq
    dropped_grids: Callable[[], int] = lambda: 0
    bad: int = 0  # messages the monitor could not read
    topics: dict[str, _Topic] = field(default_factory=dict)
    changed: asyncio.Event = field(default_factory=asyncio.Event)
    #: the reconstructed map, pose, workers, ... (what --web and --foxglove show)
    live: LiveMap | None = None
    stale_friction_s: float = 30.0
    _mark_s: float | None = None

    def __post_init__(self) -> None:
        validate_chunk("node name", self.node)
        for t in MAP_TOPICS:
            self.topics.setdefault(t, _Topic())
        self._mark_s = self.clock()
        if self.live is None:
            self.live = LiveMap(node=self.node, clock=self.clock)

    def on_sample(self, topic: str, sample: Sample) -> None:
        """A sample on ``topic``: one of :data:`MAP_TOPICS`, ``"health"`` (any node's),
        ``"load"`` (a worker's load report),
        ``"tf"``, ``"tf_static"``, ``"materials"`` or ``"lidar"``."""
        if topic in MAP_TOPICS:
            stats = self.topics.setdefault(topic, _Topic())
            stats.received += 1
            stats.bytes += len(sample.payload)
        live = self.live
        assert live is not None
        try:
            if topic in ("health", "load"):
                h = decode(sample.payload, Health)
                live.on_health(h)
                if h.node == self.node:
                    self._on_health(h)
            elif topic in MAP_TOPICS:
                # The stream map/<layer>/**: full grids and, in between, changed windows.
                part = decode(sample.payload)
                if not isinstance(part, GridMap | GridWindow):
                    why = (
                        f"{sample.key}: expected a GridMap or GridWindow, not {type(part).__name__}"
                    )
                    raise ValueError(why)
                st = live.on_grid(topic, part, pub_ns=read_publish_time(sample.attachment))
                if st is not None and topic == "map/traversability":
                    self._on_grid(st.grid)
            elif topic in ("tf", "tf_static"):
                live.on_tf(decode(sample.payload, Transform), static=topic == "tf_static")
            elif topic == "materials":
                live.on_materials(decode(sample.payload, MaterialEstimate))
            elif topic == "lidar":
                live.on_cloud(decode(sample.payload, PointCloud))
        except (SchemaError, ValueError):
            self.bad += 1  # counted and shown; the last good state stays
            return
        self.changed.set()

    def on_worker(self, key: str, alive: bool) -> None:
        """A segmentation worker's liveliness token appeared (alive) or went away."""
        assert self.live is not None
        self.live.on_worker(key, alive)
        self.changed.set()

    def _on_grid(self, grid: GridMap) -> None:
        summary = summarize_traversability(grid)  # ValueError: not a traversability grid
        self.grid, self.summary, self.grid_recv_s = grid, summary, self.clock()

    def _on_health(self, health: Health) -> None:
        if self.health is not None and health.stamp_ns <= self.health.stamp_ns:
            return  # a duplicate or a late one: rates need increasing stamps
        if self.health is not None and any(
            health.counters.get(k, v) < v for k, v in self.health.counters.items()
        ):
            self.prev_health = None  # the service restarted: no rates across the restart
        self.prev_health, self.health, self.health_recv_s = self.health, health, self.clock()

    @property
    def complete(self) -> bool:
        """Both a traversability grid and a health report have arrived."""
        return self.summary is not None and self.health is not None

    def tick(self) -> dict[str, Any]:
        """The status now, as JSON-ready data; starts the next window for topic rates."""
        now = self.clock()
        dt = now - self._mark_s if self._mark_s is not None else 0.0
        topics: dict[str, Any] = {}
        for name, t in self.topics.items():
            topics[name] = {
                "received": t.received,
                "hz": (t.received - t.mark_received) / dt if dt > 0 else None,
                "bytes_per_s": (t.bytes - t.mark_bytes) / dt if dt > 0 else None,
            }
            t.mark_received, t.mark_bytes = t.received, t.bytes
        self._mark_s = now
        snap: dict[str, Any] = {
            "key": self.keys.root,
            "map": None,
            "health": None,
            "drops": {"service_bus": None, "missed_grids": self.dropped_grids()},
            "bad_messages": {"service": None, "monitor": self.bad},
            "topics": topics,
            "service": None,
            "workers": None,
            "friction": None,
        }
        live = self.live
        if live is not None:
            snap["service"] = {"state": live.service_state(), "restarts": live.restarts}
            snap["workers"] = workers_json(live)
            snap["friction"] = friction_json(live, self.stale_friction_s)
        if self.summary is not None and self.grid_recv_s is not None:
            snap["map"] = self.summary.to_dict() | {"age_s": round(now - self.grid_recv_s, 3)}
        h = self.health
        if h is not None and self.health_recv_s is not None:
            c = h.counters
            snap["health"] = {
                "node": h.node,
                "status": h.status,
                "age_s": round(now - self.health_recv_s, 3),
                "counters": dict(c),
                "rates": counter_rates(self.prev_health, h),
                "gauges": {k: _finite(v) for k, v in h.gauges.items()},
            }
            # The service's bus subscriptions count what they dropped as "<key>:dropped".
            snap["drops"]["service_bus"] = sum(v for k, v in c.items() if k.endswith(":dropped"))
            snap["bad_messages"]["service"] = c.get("bad_messages")
        return snap


def _num(v: float | None, fmt: str = ".1f") -> str:
    return "-" if v is None else format(v, fmt)


def _bytes(n: float | None) -> str:
    if n is None:
        return "-"
    for unit, scale in (("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n:.0f} B"


def format_status(snap: Mapping[str, Any]) -> str:
    """One line for a :meth:`MonitorState.tick` snapshot."""
    parts: list[str] = [str(snap["key"])]
    m = snap.get("map")
    if m is None:
        parts.append("map: waiting")
    else:
        parts.append(
            f"map {m['width']}x{m['height']}@{m['resolution']:g}m"
            f" known {m['known_pct']:.1f}% interp {m['interpolated_pct']:.1f}%"
            f" cost {_num(m['mean_cost'])} lethal {m['lethal']}"
            f" seq {m['seq']} ({m['age_s']:.1f}s ago)"
        )
    h = snap.get("health")
    if h is None:
        parts.append("health: waiting")
    else:
        counters, rates = h["counters"], h["rates"]
        shown = []
        for name in RATE_COUNTERS:
            if name in counters:
                rate = rates.get(name)
                shown.append(
                    f"{_SHORT[name]} {counters[name]}"
                    + (f" {rate:.1f}/s" if rate is not None else "")
                )
        status = "" if h["status"] == "ok" else f"[{h['status'].upper()}] "
        parts.append(status + "  ".join(shown))
        drops, bad = snap["drops"], snap["bad_messages"]
        parts.append(
            f"drops {drops['service_bus']} bad {bad['service']}"
            f" no_pose {counters.get('no_pose', '-')} err {counters.get('errors', '-')}"
        )
    svc = snap.get("service")
    if svc and (svc["state"] == "silent" or svc["restarts"]):
        parts.append(f"service {svc['state'].upper()} restarts {svc['restarts']}")
    w = snap.get("workers")
    if w is not None:
        loads = [x["load"] for x in w["items"].values() if x["alive"] and x["load"] is not None]
        load = f" load {sum(loads) / len(loads):.2f}" if loads else ""
        parts.append(f"workers {w['alive']}/{len(w['items'])}{load}")
    fr = snap.get("friction")
    if fr is not None and m is not None:
        age = fr["map_age_s"] if fr["map_age_s"] is not None else fr["vlm_age_s"]
        state = "STALE" if fr["stale"] else "ok"
        parts.append(f"friction {state}" + (f" {age:.0f}s" if age is not None else ""))
    topics = snap.get("topics", {})
    hz = topics.get("map/traversability", {}).get("hz")
    rx = [t.get("bytes_per_s") for t in topics.values()]
    total = sum(r for r in rx if r is not None) if any(r is not None for r in rx) else None
    monitor = f"grids {_num(hz)} Hz, rx {_bytes(total)}/s"
    if snap["drops"]["missed_grids"] or snap["bad_messages"]["monitor"]:
        missed, unreadable = snap["drops"]["missed_grids"], snap["bad_messages"]["monitor"]
        monitor += f", missed {missed}, unreadable {unreadable}"
    parts.append(monitor)
    return " | ".join(parts)


def render_traversability(grid: GridMap, *, max_side_px: int = 800) -> npt.NDArray[np.uint8]:
    """The grid's O_trav as an RGB picture (the shared ``traversability`` style of
    service.render): title, north-up map with unknown grey, scale bar, colour bar."""
    from service.render import LAYERS, layer_picture

    style = LAYERS["traversability"]
    occ = _occupancy(grid)
    h, w = occ.shape
    title = f"O_trav {w}x{h} @ {grid.spec.resolution:g} m  seq {grid.seq}"
    return layer_picture(
        style, style.values(occ), resolution=grid.spec.resolution, title=title,
        max_side_px=max_side_px, max_scale=4,
    )  # fmt: skip


def _write_png(path: Path, grid: GridMap) -> None:
    from service.render import write_png

    # Write beside and rename, so a viewer never reads half a file.
    tmp = path.with_name(f".{path.stem}.tmp.png")
    write_png(tmp, render_traversability(grid))
    os.replace(tmp, path)


# --- the command --------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True)
class MonitorOptions:
    """node: whose health to read. timeout_s: ``once`` gives up after it, s.
    interval_s: seconds between status lines. png: also write the map there."""

    node: str = "travmap"
    once: bool = False
    timeout_s: float = 10.0
    as_json: bool = False
    png: Path | None = None
    interval_s: float = 1.0
    #: serve the live page here, (host, port); port 0 picks a free one
    web: tuple[str, int] | None = None
    #: serve Foxglove's WebSocket here, (host, port)
    foxglove: tuple[str, int] | None = None
    #: friction older than this is flagged stale, s
    stale_friction_s: float = 30.0
    robot: str = "robot"
    #: the footprint radius a goal set on the page is planned with, m (travmap plan's default)
    plan_radius_m: float = 0.3

    def __post_init__(self) -> None:
        validate_chunk("node name", self.node)
        r = self.plan_radius_m
        if not (isinstance(r, int | float) and math.isfinite(r) and r >= 0):
            msg = f"MonitorOptions.plan_radius_m must be a finite number >= 0 metres, got {r!r}"
            raise ValueError(msg)
        if self.once and (self.web or self.foxglove):
            msg = "--once prints one report and exits; it cannot serve --web or --foxglove"
            raise ValueError(msg)
        for name in ("timeout_s", "interval_s", "stale_friction_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                msg = f"MonitorOptions.{name} must be > 0 seconds, got {v!r}"
                raise ValueError(msg)


async def _feed(state: MonitorState, topic: str, sub: Subscription) -> None:
    async for sample in sub:
        state.on_sample(topic, sample)


async def _feed_workers(state: MonitorState, watch: LivelinessWatch) -> None:
    async for key, alive in watch:
        state.on_worker(key, alive)


#: Queue depth per topic: only the newest scan matters; map windows, tf and health are
#: all wanted (the map, the path, every node's report).
_DEPTH: Final = {"health": 16, "tf": 64, "tf_static": 16, "materials": 4, "lidar": 1, "map": 64}


def _subscriptions(bus: Bus, keys: Keys, options: MonitorOptions) -> dict[str, Subscription]:
    if options.once:
        # Nothing but what one report needs.
        return {
            "health": bus.subscribe(keys.health(options.node), maxsize=4),
            # history: the service's cached full grid, at once (windows alone build nothing).
            "map/traversability": bus.subscribe(
                Keys.stream(keys.map_traversability), maxsize=_DEPTH["map"], history=1
            ),
        }
    subs = {"health": bus.subscribe(keys.health_all, maxsize=_DEPTH["health"])}
    # The workers' load reports are Health messages too (service.perception.worker).
    subs["load"] = bus.subscribe(keys.worker_loads, maxsize=_DEPTH["health"])
    for topic in MAP_TOPICS:
        # Full grids and windows: every window counts (a dropped one leaves its cells
        # stale until the next full grid, ~1 s), so the queue holds many.
        subs[topic] = bus.subscribe(
            Keys.stream(f"{keys.root}/{topic}"), maxsize=_DEPTH["map"], history=1
        )
    subs["materials"] = bus.subscribe(keys.perception_materials, maxsize=_DEPTH["materials"])
    if options.web or options.foxglove:
        subs["tf"] = bus.subscribe(keys.tf, maxsize=_DEPTH["tf"])
        subs["tf_static"] = bus.subscribe(keys.tf_static, maxsize=_DEPTH["tf_static"])
    if options.foxglove:
        subs["lidar"] = bus.subscribe(keys.lidar, maxsize=_DEPTH["lidar"])
    return subs


def _explainer(bus: Bus, keys: Keys) -> ExplainFn:
    from service.cli.explain import ExplainError, query_cell
    from service.web.server import ExplainLookupError

    async def explain(x: float, y: float) -> dict[str, Any]:
        try:
            return dict(await query_cell(bus, keys, x, y, timeout_s=2.0))
        except ExplainError as exc:
            # The service answered with an error (outside the map): 404; nobody answered: 502.
            status = 404 if "could not explain" in str(exc) else 502
            raise ExplainLookupError(str(exc), status) from None

    return explain


#: How long a plan for the page may take to come back, s (a 400 x 400 grid plans in ~20 ms).
PLAN_TIMEOUT_S: Final = 5.0


def _planner(bus: Bus, keys: Keys, live: LiveMap, radius_m: float) -> PlanFn:
    """Plans from the robot's newest pose (``tf``: ``map -> base_link``) to a goal."""
    from service.cli.plan import PlanError, query_plan
    from service.web.goal import PlanLookupError
    from service.web.live import pose_xy_yaw

    async def plan(x: float, y: float) -> dict[str, Any]:
        if live.pose is None:
            msg = "no robot pose yet (tf map -> base_link): nothing to plan from"
            raise PlanLookupError(msg, 409)
        sx, sy, _ = pose_xy_yaw(live.pose)
        request = {"start": [sx, sy], "goal": [x, y], "options": {"radius_m": radius_m}}
        try:
            reply = await query_plan(bus, keys, request, timeout_s=PLAN_TIMEOUT_S)
        except PlanError as exc:
            raise PlanLookupError(str(exc), 502) from None
        reply["pose_stamp_ns"] = live.pose.stamp_ns  # which pose it was planned from
        return reply

    return plan


async def run_monitor(
    config: BusConfig,
    keys: Keys,
    options: MonitorOptions,
    *,
    out: TextIO | None = None,
    err: TextIO | None = None,
    stop: asyncio.Event | None = None,
    ready: Callable[[dict[str, str]], None] | None = None,
    state: MonitorState | None = None,
) -> int:
    """Watch ``keys``' service on the network ``config``: until ``stop`` (live), or one report.

    With ``options.web`` / ``options.foxglove`` it also serves the live page
    and Foxglove; ``ready`` is then called with their URLs once they listen.
    ``state``: what to fill (a caller that wants to look at it), else a new one.
    Returns the exit status: 0, or 1 when ``once`` timed out, the bus could
    not open or a server could not bind (the message goes to ``err``).
    """
    from service.runtime.bus import Bus, BusError

    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    stop = asyncio.Event() if stop is None else stop
    if state is None:
        state = MonitorState(
            keys=keys, node=options.node, stale_friction_s=options.stale_friction_s
        )
    tasks: list[asyncio.Task[None]] = []
    try:
        async with Bus.open(config) as bus, contextlib.AsyncExitStack() as servers:
            subs = _subscriptions(bus, keys, options)
            trav_sub = subs["map/traversability"]
            state.dropped_grids = lambda: trav_sub.dropped
            tasks = [asyncio.create_task(_feed(state, t, s)) for t, s in subs.items()]
            tasks.append(
                asyncio.create_task(_feed_workers(state, bus.watch_liveliness(keys.workers)))
            )
            urls = await _start_servers(servers, state, bus, keys, options)
            for name, url in urls.items():
                print(f"travmap monitor: {name} at {url}", file=err, flush=True)
            if ready is not None:
                ready(urls)
            try:
                if options.once:
                    return await _once(state, options, out, err)
                await _live(state, options, out, stop)
                return EXIT_OK
            finally:
                for t in tasks:
                    t.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
    except (BusError, OSError) as exc:
        print(f"travmap monitor: {exc}", file=err)
        return EXIT_FAILURE


async def _start_servers(
    stack: contextlib.AsyncExitStack,
    state: MonitorState,
    bus: Bus,
    keys: Keys,
    options: MonitorOptions,
) -> dict[str, str]:
    """Start --web and --foxglove (closed with ``stack``); their URLs by name."""
    from service.web.goal import GoalPlanner

    urls: dict[str, str] = {}
    assert state.live is not None
    # One goal for both views: set on the page or in Foxglove, drawn on both.
    goal = GoalPlanner(state.live, _planner(bus, keys, state.live, options.plan_radius_m))
    if options.web is not None or options.foxglove is not None:
        await stack.enter_async_context(goal)
    if options.web is not None:
        from service.web.server import WebServer

        host, port = options.web
        web = WebServer(state.live, host=host, port=port, explain=_explainer(bus, keys),
                        goal=goal, robot=options.robot)  # fmt: skip
        await stack.enter_async_context(web)
        urls["web page"] = web.url
    if options.foxglove is not None:
        from service.web.foxglove_bridge import FoxgloveBridge

        host, port = options.foxglove
        fox = FoxgloveBridge(state.live, host=host, port=port, goal=goal)
        await stack.enter_async_context(fox)
        urls["foxglove"] = f"ws://{host}:{fox.port}"
    return urls


async def _once(state: MonitorState, options: MonitorOptions, out: TextIO, err: TextIO) -> int:
    keys = state.keys
    deadline = time.monotonic() + options.timeout_s
    while not state.complete:
        state.changed.clear()
        left = deadline - time.monotonic()
        if left <= 0:
            break
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(state.changed.wait(), left)
    if not state.complete:
        missing = []
        if state.summary is None:
            missing.append(f"no traversability grid on {keys.map_traversability}")
        if state.health is None:
            missing.append(f"no health report on {keys.health(state.node)}")
        print(
            f"travmap monitor: {' and '.join(missing)} within {options.timeout_s:g} s "
            "(is travmap serve running and reachable? see --zenoh-connect)",
            file=err,
        )
        return EXIT_FAILURE
    snap = state.tick()
    out.write((json.dumps(snap) if options.as_json else format_status(snap)) + "\n")
    out.flush()
    if options.png is not None and state.grid is not None:
        _write_png(options.png, state.grid)
    return EXIT_OK


async def _live(
    state: MonitorState, options: MonitorOptions, out: TextIO, stop: asyncio.Event
) -> None:
    redraw = not options.as_json and out.isatty()
    written_seq: int | None = None
    try:
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), options.interval_s)
            snap = state.tick()
            if options.as_json:
                out.write(json.dumps(snap) + "\n")
            elif redraw:
                width = shutil.get_terminal_size().columns
                # Clear the line and rewrite it; cut to the width so it never wraps.
                out.write("\r\x1b[2K" + format_status(snap)[: max(width - 1, 20)])
            else:
                out.write(format_status(snap) + "\n")
            out.flush()
            grid = state.grid
            if options.png is not None and grid is not None and grid.seq != written_seq:
                _write_png(options.png, grid)
                written_seq = grid.seq
    finally:
        if redraw:
            out.write("\n")
            out.flush()


def add_parser(sub: Any) -> argparse.ArgumentParser:
    from service.cli.serve import add_common_bus_arguments

    p: argparse.ArgumentParser = sub.add_parser(
        "monitor",
        help="watch a running service: maps, health, counters (live)",
        description=(
            "Subscribe to travmap/<robot>/map/*, health/*, the workers' liveliness and the "
            "VLM's materials and print a status line every second: map size, known and "
            "interpolated cells, mean cost, lethal cells, scan/frame/VLM counters with rates, "
            "drops and bad messages, workers alive and their load, stale friction, service "
            "restarts. --web serves a live page of the map (hover a cell for its explanation, "
            "shift-click to plan a path from the robot there), --foxglove a Foxglove "
            "WebSocket (layout: deploy/foxglove/travmap.json). Without "
            "--zenoh-* options it dials the local router (tcp/127.0.0.1:7447)."
        ),
    )
    p.add_argument(
        "--once", action="store_true", help="wait for one grid and one health report, print, exit"
    )
    p.add_argument(
        "--json", action="store_true", help="print JSON objects (one per line) instead of text"
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="--once gives up after S seconds (default 10)",
    )
    p.add_argument(
        "--interval", type=float, default=1.0, metavar="S", help="seconds between lines (default 1)"
    )
    p.add_argument(
        "--png", type=Path, metavar="FILE", help="also write the traversability map as a PNG"
    )
    p.add_argument(
        "--node", default="travmap", help="whose health to read: health/<node> (default travmap)"
    )
    p.add_argument(
        "--web",
        metavar="HOST:PORT",
        help="also serve the live page here (e.g. 127.0.0.1:8080; 0.0.0.0:8080 for other "
        "machines): the map with a layer switch, pose and path, cell explanations, health, "
        "and click-to-plan (shift-click a goal: the service's map/plan from the robot's pose)",
    )
    p.add_argument(
        "--plan-radius",
        type=float,
        default=0.3,
        metavar="M",
        help="robot footprint radius for the page's plans, m (default 0.3, as travmap plan)",
    )
    p.add_argument(
        "--foxglove",
        metavar="HOST:PORT",
        help="also serve Foxglove's WebSocket here (e.g. 127.0.0.1:8765): grids, tf, path, "
        "the page's plan, scan, health, materials; open deploy/foxglove/travmap.json as the layout",
    )
    p.add_argument(
        "--stale-friction",
        type=float,
        default=30.0,
        metavar="S",
        help="flag friction as stale when neither map/friction nor the VLM changed for S "
        "seconds (default 30, the friction cache's stale_s)",
    )
    add_common_bus_arguments(p)
    p.set_defaults(func=main)
    return p


def main(args: argparse.Namespace) -> int:
    from service.cli.router import operator_bus_config
    from service.web.server import parse_host_port

    try:
        keys = Keys(robot=args.robot or "robot")
        options = MonitorOptions(
            node=args.node,
            once=args.once,
            timeout_s=args.timeout,
            as_json=args.json,
            png=args.png,
            interval_s=args.interval,
            web=None if args.web is None else parse_host_port(args.web),
            foxglove=None if args.foxglove is None else parse_host_port(args.foxglove),
            stale_friction_s=args.stale_friction,
            robot=keys.robot,
            plan_radius_m=args.plan_radius,
        )
        config = operator_bus_config(args)
    except (TypeError, ValueError) as exc:
        print(f"travmap monitor: {exc}", file=sys.stderr)
        return EXIT_USAGE

    async def _run() -> int:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, stop.set)
        return await run_monitor(config, keys, options, stop=stop)

    return asyncio.run(_run())
