"""``travmap explain X Y``: ask the running service why a cell has its cost.

Sends a :class:`~schemas.messages.CellQuery` for the world point (X, Y),
metres, map frame, to the ``map/explain`` queryable and prints the answer
(``workers.traversability.CellExplanation``'s fields): the slope in degrees,
mu and the material, the confidence, the age of the cell's inputs, whether
the value was measured, interpolated or is unknown, and the three
occupancies O_trav, O_slope, O_friction (0 free .. 100 lethal).

Exit status: 0 with an answer; 1 when no service answered on the key, or it
answered with an error (a point outside the map); 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import time
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, Final, TextIO

from schemas.codec import decode, encode
from schemas.errors import SchemaError
from schemas.messages import CellExplanationMsg, CellQuery
from service.runtime.keys import Keys

if TYPE_CHECKING:
    from service.runtime.bus import Bus, BusConfig

__all__ = ["ExplainError", "add_parser", "format_explanation", "main", "query_cell", "run_explain"]

EXIT_OK: Final = 0
EXIT_FAILURE: Final = 1
EXIT_USAGE: Final = 2

#: A fresh session may not have heard of the queryable yet (declarations take
#: ~0.02-0.3 s to arrive): an empty answer is retried for this long, seconds.
DISCOVERY_S: Final = 1.0

Fields = Mapping[str, float | str | None]


class ExplainError(Exception):
    """The service could not be asked, or could not answer; the message says which, for people."""


async def query_cell(bus: Bus, keys: Keys, x: float, y: float, *, timeout_s: float = 3.0) -> Fields:
    """The explanation of the cell under world point (x, y), metres, map frame.

    Raises :class:`ExplainError`: nobody answered on ``keys.map_explain``
    (within ``timeout_s``), the service replied with an error (e.g. the point
    is outside the map) or with something that is not a CellExplanation.
    """
    key = keys.map_explain
    payload = encode(CellQuery(x=x, y=y))
    start = time.monotonic()
    while True:
        replies = await bus.get(key, payload, timeout_s=timeout_s)
        if replies or time.monotonic() - start >= min(DISCOVERY_S, timeout_s):
            break
        await asyncio.sleep(0.05)
    ok = [r for r in replies if r.ok]
    if not ok:
        errors = [r.error or "" for r in replies]
        if not errors:
            msg = f"no travmap service answered on {key}"
            raise ExplainError(msg)
        if all(e == "Timeout" for e in errors):
            msg = f"no travmap service answered on {key} (timed out after {timeout_s:g} s)"
            raise ExplainError(msg)
        why = "; ".join(e for e in errors if e != "Timeout")
        msg = f"the service could not explain ({x:g}, {y:g}): {why}"
        raise ExplainError(msg)
    try:
        answer = decode(ok[0].payload, CellExplanationMsg)
    except SchemaError as exc:
        msg = f"the service on {key} sent something that is not a cell explanation: {exc}"
        raise ExplainError(msg) from None
    return answer.fields


def _fmt(v: float | str | None, spec: str = ".1f", unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "unknown"
    if isinstance(v, str):
        return v
    return format(v, spec) + unit


#: (field, label, format, unit), in the order printed.
_ROWS: Final = (
    ("source", "source", "", ""),
    ("o_trav", "O_trav", ".1f", "  (0 free .. 100 lethal)"),
    ("alpha_deg", "alpha", ".1f", " deg"),
    ("o_slope", "O_slope", ".1f", ""),
    ("mu", "mu", ".3f", ""),
    ("mu_assumed", "mu assumed", ".3f", "  (friction unknown here: a conservative mu)"),
    ("material", "material", "", ""),
    ("o_friction", "O_friction", ".1f", ""),
    ("confidence", "confidence", ".3f", ""),
    ("age_s", "age", ".1f", " s"),
)
_CELL: Final = ("i", "j", "x", "y")


def format_explanation(fields: Fields, *, x: float, y: float) -> str:
    """A readable block: the cell, then one labelled row per quantity ("unknown" for None).

    Fields this build does not know (a newer service) are printed at the end as they are.
    """
    f = dict(fields)
    lines = []
    if all(k in f for k in _CELL):
        lines.append(
            f"cell        i={f['i']} j={f['j']}, centre x={_fmt(f['x'], '.3f')} "
            f"y={_fmt(f['y'], '.3f')} m (query {x:g}, {y:g})"
        )
    else:
        lines.append(f"cell        at x={x:g} y={y:g} m")
    for name, lbl, spec, unit in _ROWS:
        if name in f:
            lines.append(f"{lbl:<11} {_fmt(f[name], spec, unit)}")
    known = {n for n, *_ in _ROWS} | set(_CELL)
    lines += [f"{name:<11} {_fmt(v, 'g')}" for name, v in f.items() if name not in known]
    return "\n".join(lines)


async def run_explain(
    config: BusConfig,
    keys: Keys,
    x: float,
    y: float,
    *,
    as_json: bool = False,
    timeout_s: float = 3.0,
    out: TextIO | None = None,
    err: TextIO | None = None,
) -> int:
    """Open a session on ``config``, ask, print (text or one JSON object); the exit status."""
    from service.runtime.bus import Bus, BusError

    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    try:
        async with Bus.open(config) as bus:
            fields = await query_cell(bus, keys, x, y, timeout_s=timeout_s)
    except (ExplainError, BusError) as exc:
        print(f"travmap explain: {exc}", file=err)
        return EXIT_FAILURE
    if as_json:
        clean = {
            k: None if isinstance(v, float) and not math.isfinite(v) else v
            for k, v in fields.items()
        }
        out.write(json.dumps(clean) + "\n")
    else:
        out.write(format_explanation(fields, x=x, y=y) + "\n")
    out.flush()
    return EXIT_OK


def add_parser(sub: Any) -> argparse.ArgumentParser:
    from service.cli.serve import add_common_bus_arguments

    p: argparse.ArgumentParser = sub.add_parser(
        "explain",
        help="ask the service why a cell has its cost",
        description=(
            "Query travmap/<robot>/map/explain for the cell under world point X Y (metres, "
            "map frame; negative values are fine) and print slope, friction, material, "
            "confidence, age and the occupancies. Without --zenoh-* options it dials the local "
            "router (tcp/127.0.0.1:7447)."
        ),
    )
    p.add_argument("x", type=float, metavar="X", help="world x, metres")
    p.add_argument("y", type=float, metavar="Y", help="world y, metres")
    p.add_argument("--json", action="store_true", help="print the answer as one JSON object")
    p.add_argument(
        "--timeout",
        type=float,
        default=3.0,
        metavar="S",
        help="wait for an answer this long (default 3)",
    )
    add_common_bus_arguments(p)
    p.set_defaults(func=main)
    return p


def main(args: argparse.Namespace) -> int:
    from service.cli.router import operator_bus_config

    try:
        if not (math.isfinite(args.x) and math.isfinite(args.y)):
            msg = f"X and Y must be finite metres, got {args.x} {args.y}"
            raise ValueError(msg)
        if not (math.isfinite(args.timeout) and args.timeout > 0):
            msg = f"--timeout must be > 0 seconds, got {args.timeout}"
            raise ValueError(msg)
        keys = Keys(robot=args.robot or "robot")
        config = operator_bus_config(args)
    except (TypeError, ValueError) as exc:
        print(f"travmap explain: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return asyncio.run(
        run_explain(config, keys, args.x, args.y, as_json=args.json, timeout_s=args.timeout)
    )
