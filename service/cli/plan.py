"""``travmap plan X0,Y0 X1,Y1``: the least-cost path between two world points.

On a saved map (``--map DIR``, written by ``travmap map --out`` or
``travmap grid``-style folders: ``traversability.npy``, int8 or float
occupancy -1/NaN unknown, 0..100, row i = y and column j = x, and
``grid.json``, ``{origin_x, origin_y, resolution, width, height, frame}``),
or, without ``--map``, live: the running service's ``map/plan`` queryable
answers on its current map.

Cost per metre ``1 + w * O / 100``; cells at or above ``--lethal`` are
impassable, and so is every cell within ``--radius`` of one (Nav2's
inflation, inscribed radius); unknown cells are impassable unless
``--unknown-cost`` gives them an occupancy (docs/DESIGN.md, "Planning").

Prints one JSON object on stdout: ``found``, ``code`` (ok, no_path,
start_outside, goal_outside, start_blocked, goal_blocked), ``reason``,
``waypoints`` ([x, y] cell centres, metres, map frame), ``length_m``,
``cost``, ``worst_cell`` and the parameters; a one-line summary on stderr.

Exit status: 0 a path; 1 no path (or no service answered); 2 bad arguments,
an unreadable map, or a start / goal off the map or on an impassable cell.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from service.runtime.keys import Keys

if TYPE_CHECKING:
    from service.runtime.bus import Bus, BusConfig

__all__ = ["PlanError", "add_parser", "load_map", "main", "query_plan"]

EXIT_OK: Final = 0
EXIT_FAILURE: Final = 1
EXIT_USAGE: Final = 2

DEFAULT_RADIUS_M: Final = 0.3
"""The footprint radius when --radius is not given: a small ground robot's inscribed radius."""

#: A fresh session may not have heard of the queryable yet: an empty answer is retried this long.
DISCOVERY_S: Final = 1.0

_BAD_INPUT: Final = frozenset({"start_outside", "goal_outside", "start_blocked", "goal_blocked"})


class PlanError(Exception):
    """The map could not be read or the service could not be asked; the message says which."""


def _point(text: str) -> tuple[float, float]:
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        x, y = float(parts[0]), float(parts[1])
    except ValueError:
        msg = f"a point is X,Y in metres (e.g. 1.5,-2), got {text!r}"
        raise argparse.ArgumentTypeError(msg) from None
    if not (math.isfinite(x) and math.isfinite(y)):
        msg = f"a point must be finite metres, got {text!r}"
        raise argparse.ArgumentTypeError(msg)
    return x, y


def add_parser(sub: Any) -> argparse.ArgumentParser:
    from service.cli.serve import add_common_bus_arguments

    p: argparse.ArgumentParser = sub.add_parser(
        "plan",
        help="plan a least-cost path between two points, on a saved map or the live one",
        description=(
            "Plan the least-cost 8-connected path from START to GOAL (world metres, map "
            "frame) on a saved map (--map DIR: traversability.npy + grid.json) or, without "
            "--map, on the running service's map (the map/plan queryable). Cost per metre "
            "1 + w*O/100; lethal cells and cells within --radius of them are impassable. "
            "Prints one JSON object. A negative first coordinate needs '--' before the "
            "points: travmap plan -- -1,2 3,4."
        ),
    )
    p.add_argument("start", type=_point, metavar="X0,Y0", help="start, metres, map frame")
    p.add_argument("goal", type=_point, metavar="X1,Y1", help="goal, metres, map frame")
    p.add_argument(
        "--map",
        type=Path,
        metavar="DIR",
        help="a saved map (travmap map --out DIR); default: ask the running service",
    )
    p.add_argument(
        "--radius",
        type=float,
        default=DEFAULT_RADIUS_M,
        metavar="M",
        help=f"robot footprint radius, m (default {DEFAULT_RADIUS_M})",
    )
    p.add_argument(
        "--weight", type=float, default=2.0, metavar="W", help="w in 1 + w*O/100 (default 2)"
    )
    p.add_argument(
        "--lethal",
        type=float,
        default=100.0,
        metavar="O",
        help="occupancy at or above which a cell is impassable (default 100)",
    )
    p.add_argument(
        "--unknown-cost",
        type=float,
        default=None,
        metavar="O",
        help="cost unknown cells as occupancy O (Nav2 allow_unknown); default: impassable",
    )
    p.add_argument(
        "--inflate-unknown",
        action="store_true",
        help="keep the footprint off unknown cells too (Nav2 inflate_around_unknown)",
    )
    p.add_argument(
        "--timeout", type=float, default=5.0, metavar="S", help="live: wait this long (default 5)"
    )
    add_common_bus_arguments(p)
    p.set_defaults(func=main)
    return p


def load_map(folder: Path) -> tuple[Any, Any]:
    """(GridSpec, occupancy array) of a saved map folder; PlanError naming what is wrong."""
    import numpy as np

    from schemas.grid import GridSpec

    if not folder.is_dir():
        msg = f"--map {folder}: not a folder"
        raise PlanError(msg)
    trav, grid = folder / "traversability.npy", folder / "grid.json"
    missing = [f.name for f in (trav, grid) if not f.is_file()]
    if missing:
        have = sorted(f.name for f in folder.iterdir() if f.suffix in {".npy", ".json"})
        msg = (
            f"--map {folder}: no {' or '.join(missing)} (a map needs traversability.npy and "
            f"grid.json, as travmap map --out writes); the folder has {have or 'none of those'}"
        )
        raise PlanError(msg)
    try:
        spec = GridSpec.from_dict(json.loads(grid.read_text()))
    except (OSError, ValueError, TypeError, KeyError) as exc:
        msg = f"{grid}: not a grid description ({exc})"
        raise PlanError(msg) from None
    try:
        occ = np.load(trav, allow_pickle=False)
    except (OSError, ValueError) as exc:
        msg = f"{trav}: not a .npy array ({exc})"
        raise PlanError(msg) from None
    if occ.shape != spec.shape:
        msg = f"{trav} is {occ.shape} but {grid} says {spec.shape} (height, width)"
        raise PlanError(msg)
    if occ.dtype.kind not in "iuf":
        msg = f"{trav}: occupancy must be integer or float, got {occ.dtype}"
        raise PlanError(msg)
    return spec, occ


async def query_plan(
    bus: Bus, keys: Keys, request: dict[str, Any], *, timeout_s: float = 5.0
) -> dict[str, Any]:
    """Ask ``keys.map_plan``; the service's reply. PlanError when nobody answers or it refuses."""
    key = keys.map_plan
    payload = json.dumps(request).encode()
    t0 = time.monotonic()
    while True:
        replies = await bus.get(key, payload, timeout_s=timeout_s)
        if replies or time.monotonic() - t0 >= min(DISCOVERY_S, timeout_s):
            break
        await asyncio.sleep(0.05)
    ok = [r for r in replies if r.ok]
    if not ok:
        errors = [r.error or "" for r in replies]
        if not errors or all(e == "Timeout" for e in errors):
            msg = f"no travmap service answered on {key}"
            raise PlanError(msg + (f" (timed out after {timeout_s:g} s)" if errors else ""))
        msg = f"the service refused the plan: {'; '.join(e for e in errors if e != 'Timeout')}"
        raise PlanError(msg)
    try:
        reply = json.loads(ok[0].payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        msg = f"the service on {key} sent something that is not JSON: {exc}"
        raise PlanError(msg) from None
    if not isinstance(reply, dict) or "found" not in reply:
        msg = f"the service on {key} sent something that is not a plan"
        raise PlanError(msg)
    return reply


async def _live(config: BusConfig, keys: Keys, request: dict[str, Any], timeout_s: float) -> Any:
    from service.runtime.bus import Bus, BusError

    try:
        async with Bus.open(config) as bus:
            return await query_plan(bus, keys, request, timeout_s=timeout_s)
    except BusError as exc:
        raise PlanError(str(exc)) from None


def _summary(reply: dict[str, Any]) -> str:
    if reply["found"]:
        w = reply["worst_cell"]
        return (
            f"path of {len(reply['waypoints'])} cells, {reply['length_m']:.2f} m, cost "
            f"{reply['cost']:.2f}; worst cell ({w['x']:.2f}, {w['y']:.2f}) occupancy "
            f"{w['occupancy']:g}"
        )
    return f"no path ({reply['code']}): {reply['reason']}"


def main(args: argparse.Namespace) -> int:
    from workers.planning import params_from_options, plan_world

    options = {
        "cost_weight": args.weight,
        "lethal": args.lethal,
        "unknown_cost": args.unknown_cost,
        "radius_m": args.radius,
        "inflate_unknown": args.inflate_unknown,
    }
    try:
        params = params_from_options(options)
        if not (math.isfinite(args.timeout) and args.timeout > 0):
            msg = f"--timeout must be > 0 seconds, got {args.timeout}"
            raise ValueError(msg)
    except ValueError as exc:
        print(f"travmap plan: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        if args.map is not None:
            spec, occ = load_map(args.map)
            try:
                reply = plan_world(occ, spec, list(args.start), list(args.goal), params)
            except ValueError as exc:  # values outside -1 / [0, 100]
                raise PlanError(f"{args.map / 'traversability.npy'}: {exc}") from None
            reply["map"] = str(args.map)
        else:
            from service.cli.router import operator_bus_config

            try:
                keys = Keys(robot=args.robot or "robot")
                config = operator_bus_config(args)
            except (TypeError, ValueError) as exc:
                print(f"travmap plan: error: {exc}", file=sys.stderr)
                return EXIT_USAGE
            request = {"start": list(args.start), "goal": list(args.goal), "options": options}
            try:
                reply = asyncio.run(_live(config, keys, request, args.timeout))
            except PlanError as exc:
                print(f"travmap plan: {exc}", file=sys.stderr)
                return EXIT_FAILURE
    except PlanError as exc:
        print(f"travmap plan: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(json.dumps(reply))
    sys.stdout.flush()
    if reply.get("code") in _BAD_INPUT:
        print(f"travmap plan: error: {reply['reason']}", file=sys.stderr)
        return EXIT_USAGE
    print(f"travmap plan: {_summary(reply)}", file=sys.stderr)
    return EXIT_OK if reply["found"] else EXIT_FAILURE
