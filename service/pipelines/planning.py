"""Planning on the live map: the ``map/plan`` queryable.

A request is a JSON object (UTF-8)::

    {"start": [x, y], "goal": [x, y], "options": {"radius_m": 0.3, ...}}

start and goal in metres in the map frame; ``options`` (all optional) are
``workers.planning.PlanParams`` fields: ``cost_weight``, ``lethal``,
``unknown_cost`` (null: unknown is impassable), ``radius_m``,
``inflate_unknown``. The reply is the JSON object of
``workers.planning.plan_world`` (``found``, ``code``, ``reason``,
``waypoints``, ``length_m``, ``cost``, ``worst_cell``, ...) plus
``planning_ms`` and ``map_cells``. An unreadable request gets an error
reply naming what was wrong; a goal off the map, in a lethal cell or out of
reach is an answer (``found: false`` with its ``code`` and ``reason``).

The map is the resident window's traversability as it is published (the
int8 occupancy of ``map/traversability``), copied under the map lock and
planned on in a worker thread, so the event loop and the map's writers go on.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec
from service.pipelines.context import Runtime
from workers.planning import PlanParams, params_from_options, plan, plan_world
from workers.traversability import to_occupancy_int8

__all__ = ["MAX_REQUEST_BYTES", "Planner", "parse_request", "runtime_snapshot"]

log = logging.getLogger(__name__)

MAX_REQUEST_BYTES = 64 * 1024
"""A plan request is a few hundred bytes; anything larger is refused unread."""

Snapshot = Callable[[], Awaitable[tuple[GridSpec, npt.NDArray[np.int8]] | None]]


def parse_request(payload: bytes | None, defaults: PlanParams) -> tuple[Any, Any, PlanParams]:
    """(start, goal, params) of a request; ValueError naming what is wrong."""
    if not payload:
        msg = 'empty plan request: send {"start": [x, y], "goal": [x, y]}'
        raise ValueError(msg)
    if len(payload) > MAX_REQUEST_BYTES:
        msg = f"plan request of {len(payload)} bytes is over {MAX_REQUEST_BYTES}"
        raise ValueError(msg)
    try:
        req = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        msg = f"plan request is not JSON: {exc}"
        raise ValueError(msg) from None
    if not isinstance(req, dict):
        msg = f"plan request must be a JSON object, got {type(req).__name__}"
        raise ValueError(msg)
    unknown = set(req) - {"start", "goal", "options"}
    if unknown:
        msg = f"plan request has unknown fields {sorted(unknown)}; known: start, goal, options"
        raise ValueError(msg)
    for name in ("start", "goal"):
        if name not in req:
            msg = f"plan request has no {name!r}: send [x, y] in metres"
            raise ValueError(msg)
    return req["start"], req["goal"], params_from_options(req.get("options"), defaults)


def runtime_snapshot(rt: Runtime) -> Snapshot:
    """The service's map as published: (spec, int8 occupancy copy), or None before any data."""

    def copy() -> tuple[GridSpec, npt.NDArray[np.int8]] | None:
        spec = rt.map.spec
        if spec is None:
            return None
        return spec, to_occupancy_int8(rt.map.layers["trav"])

    async def snapshot() -> tuple[GridSpec, npt.NDArray[np.int8]] | None:
        out: tuple[GridSpec, npt.NDArray[np.int8]] | None = await rt.in_map(copy)
        return out

    return snapshot


class Planner:
    """Answers ``map/plan`` queries (module docstring) from the map ``snapshot`` gives."""

    def __init__(self, snapshot: Snapshot, *, defaults: PlanParams | None = None) -> None:
        self.snapshot = snapshot
        self.defaults = defaults or PlanParams()
        self.queries = 0
        self.found = 0

    @classmethod
    def for_runtime(cls, rt: Runtime, *, defaults: PlanParams | None = None) -> Planner:
        return cls(runtime_snapshot(rt), defaults=defaults)

    @staticmethod
    def warm_up() -> None:
        """Load (or compile) the planner's numba kernels now, not on the first query
        (about 3 s from numba's cache on a loaded 2-core machine)."""
        plan(np.zeros((3, 3), np.int8), 1.0, (0, 0), (2, 2), PlanParams(radius_m=1.0))
        plan(np.zeros((3, 3), np.int8), 1.0, (0, 0), (2, 2))

    async def __call__(self, query: Any) -> bytes:
        self.queries += 1
        start, goal, params = parse_request(query.payload, self.defaults)
        snap = await self.snapshot()
        if snap is None:
            msg = "the map is empty: nothing mapped yet"
            raise LookupError(msg)
        spec, occ = snap
        t0 = time.perf_counter()
        reply = await asyncio.to_thread(plan_world, occ, spec, start, goal, params)
        reply["planning_ms"] = round((time.perf_counter() - t0) * 1e3, 3)
        reply["map_cells"] = [spec.height, spec.width]
        self.found += bool(reply["found"])
        return json.dumps(reply).encode()
