"""Minimum-cost paths on a traversability grid (8-connected, footprint as a radius).

Frames and units (those of ``workers.grid`` and ``travmap grid``): row ``i``
runs along world +y, column ``j`` along world +x; cell (i, j) is centred at
``x = origin_x + (j + 0.5) * res``, ``y = origin_y + (i + 0.5) * res``.
Occupancy ``O`` is Nav2's scale: 0 free .. 100 lethal, ``-1`` (or NaN) unknown.

The cost (docs/DESIGN.md, "Planning"):

* a passable cell costs ``c = 1 + w * O / 100`` per metre (``w`` =
  :attr:`PlanParams.cost_weight`), so a path over free ground costs its
  length in metres and one over ``O = 100 - eps`` up to ``1 + w`` times it;
* a step between the centres of two neighbouring cells ``a -> b`` of length
  ``L`` (``res`` axially, ``res * sqrt(2)`` diagonally) costs
  ``L * (c_a + c_b) / 2``: half of the step lies in each cell. This is
  scikit-image's ``MCP_Geometric`` rule, so the two agree to rounding;
* a path's cost is the sum of its steps (a one-cell path costs 0);
* impassable: cells with ``O >= lethal``; cells whose centre lies within the
  robot's radius of a lethal cell's centre (Nav2's inflation layer,
  ``InflationLayer::computeCost``: ``distance * resolution <=
  inscribed_radius`` gives ``INSCRIBED_INFLATED_OBSTACLE``, which a circular
  robot cannot enter); unknown cells unless :attr:`PlanParams.unknown_cost`
  gives them an occupancy (Nav2's ``allow_unknown``). Diagonal steps between
  two impassable cells are allowed, as in MCP_Geometric and Nav2's NavFn: a
  radius of at least one cell rules them out, since both ends of such a step
  are then inscribed.

Two implementations of the search: :func:`plan` (numba A*, octile heuristic
scaled by the grid's least cost per metre, so it is admissible and
consistent and the path optimal) and :func:`plan_reference` (heapq
Dijkstra, plain Python). tests/test_planning.py holds them, and
``MCP_Geometric``, to the same costs.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numba
import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec
from workers.grid import LETHAL, UNKNOWN

__all__ = [
    "PlanParams",
    "PlanResult",
    "cost_grid",
    "footprint_mask",
    "footprint_offsets",
    "inflate",
    "inflate_reference",
    "params_from_options",
    "path_cost",
    "path_length",
    "plan",
    "plan_on_costs",
    "plan_reference",
    "plan_world",
]

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

SQRT2 = math.sqrt(2.0)
# (di, dj) of the 8 neighbours: axial first.
_DI = np.array([-1, 1, 0, 0, -1, -1, 1, 1], dtype=np.int64)
_DJ = np.array([0, 0, -1, 1, -1, 1, -1, 1], dtype=np.int64)


@dataclass(frozen=True, kw_only=True, slots=True)
class PlanParams:
    """What a path may cross and what it costs.

    cost_weight: ``w`` in ``1 + w * O / 100`` (per metre); 0 plans the
        shortest path over passable cells.
    lethal: cells with ``O >= lethal`` are impassable (default 100,
        ``workers.grid.LETHAL``: T <= 0, the body slides).
    unknown_cost: None (default): unknown cells are impassable; else the
        occupancy an unknown cell is costed as (0..lethal), as Nav2's
        ``allow_unknown`` lets a planner cross them.
    radius_m: the robot's footprint radius (its inscribed radius), m: cells
        whose centre is within it of a lethal cell's centre are impassable.
    inflate_unknown: unknown cells also inflate (Nav2's
        ``inflate_around_unknown``), so the footprint keeps off them.
    """

    cost_weight: float = 2.0
    lethal: float = float(LETHAL)
    unknown_cost: float | None = None
    radius_m: float = 0.0
    inflate_unknown: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.cost_weight) and self.cost_weight >= 0):
            msg = f"PlanParams.cost_weight must be a finite number >= 0, got {self.cost_weight!r}"
            raise ValueError(msg)
        if not (math.isfinite(self.lethal) and 0 < self.lethal <= LETHAL):
            msg = f"PlanParams.lethal must be in (0, {LETHAL}], got {self.lethal!r}"
            raise ValueError(msg)
        u = self.unknown_cost
        if u is not None and not (math.isfinite(u) and 0 <= u < self.lethal):
            msg = (
                f"PlanParams.unknown_cost must be None (impassable) or in [0, lethal="
                f"{self.lethal:g}), got {u!r}"
            )
            raise ValueError(msg)
        if not (math.isfinite(self.radius_m) and self.radius_m >= 0):
            msg = f"PlanParams.radius_m must be a finite number >= 0, got {self.radius_m!r}"
            raise ValueError(msg)


@dataclass(frozen=True, slots=True)
class PlanResult:
    """A planned path, or why there is none.

    path: (N, 2) int64 cells ``(i, j)`` from start to goal (empty when not
        found). cost: the path's cost (metres of free ground it is worth),
        inf when not found. length_m: its length, m. expanded: cells taken
        off the open list. reason: None when found, else one sentence.
    """

    found: bool
    path: IntArray
    cost: float
    length_m: float
    expanded: int = 0
    reason: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


# -- the cost grid -------------------------------------------------------------


def _occupancy(occ: npt.ArrayLike) -> tuple[FloatArray, BoolArray]:
    """(values as float64, unknown mask); raises on values outside -1 / [0, 100] / NaN."""
    o = np.asarray(occ)
    if o.ndim != 2 or o.size == 0:
        msg = f"occupancy must be a non-empty 2-D (H, W) array, got shape {o.shape}"
        raise ValueError(msg)
    f = o.astype(np.float64)
    unknown = np.isnan(f) | (f == UNKNOWN)
    bad = ~unknown & ~((f >= 0) & (f <= LETHAL))
    if bad.any():
        i, j = np.argwhere(bad)[0]
        msg = (
            f"occupancy values must be -1 or NaN (unknown) or in [0, {LETHAL}]; "
            f"cell ({i}, {j}) holds {o[i, j].item()!r}"
        )
        raise ValueError(msg)
    return f, unknown


def footprint_offsets(radius_m: float, resolution: float) -> IntArray:
    """(K, 2) cell offsets ``(di, dj)`` whose centre is within ``radius_m`` of (0, 0).

    Nav2's test, ``distance * resolution <= inscribed_radius``, with a margin
    of 1e-9 m so a radius of exactly k cells includes the cell k away."""
    r = int(math.floor(radius_m / resolution + 1e-9))
    d = np.arange(-r, r + 1)
    di, dj = np.meshgrid(d, d, indexing="ij")
    keep = np.hypot(di, dj) * resolution <= radius_m + 1e-9
    return np.stack([di[keep], dj[keep]], axis=1).astype(np.int64)


def inflate_reference(obstacle: BoolArray, radius_m: float, resolution: float) -> BoolArray:
    """Cells within ``radius_m`` (centre to centre) of an obstacle cell: OR of shifted masks."""
    h, w = obstacle.shape
    out = obstacle.copy()
    for di, dj in footprint_offsets(radius_m, resolution):
        # out[i + di, j + dj] |= obstacle[i, j]
        dst = out[max(di, 0) : h + min(di, 0), max(dj, 0) : w + min(dj, 0)]
        dst |= obstacle[max(-di, 0) : h + min(-di, 0), max(-dj, 0) : w + min(-dj, 0)]
    return out


def inflate(obstacle: BoolArray, radius_m: float, resolution: float) -> BoolArray:
    """:func:`inflate_reference`, stamping the footprint from boundary obstacle cells only.

    Exact: the nearest obstacle cell to a free cell has a free 4-neighbour
    (else its neighbour towards the free cell, along the longer axis, would
    be nearer), so only those cells' footprints can reach a free cell."""
    off = footprint_offsets(radius_m, resolution)
    out = obstacle.copy()
    if off.shape[0] > 1:
        _stamp(np.ascontiguousarray(obstacle), off, out)
    return out


@numba.njit(cache=True, nogil=True)
def _stamp(obstacle, off, out):  # type: ignore[no-untyped-def]
    h, w = obstacle.shape
    for i in range(h):
        for j in range(w):
            if not obstacle[i, j]:
                continue
            boundary = (
                (i > 0 and not obstacle[i - 1, j])
                or (i < h - 1 and not obstacle[i + 1, j])
                or (j > 0 and not obstacle[i, j - 1])
                or (j < w - 1 and not obstacle[i, j + 1])
            )
            if not boundary:
                continue
            for k in range(off.shape[0]):
                a = i + off[k, 0]
                b = j + off[k, 1]
                if 0 <= a < h and 0 <= b < w:
                    out[a, b] = True


def footprint_mask(occ: npt.ArrayLike, resolution: float, params: PlanParams) -> BoolArray:
    """Cells the robot's centre cannot occupy: lethal, inscribed, and (by policy) unknown."""
    f, unknown = _occupancy(occ)
    lethal = ~unknown & (f >= params.lethal)
    seeds = lethal | unknown if params.inflate_unknown else lethal
    blocked = inflate(seeds, params.radius_m, resolution) if params.radius_m > 0 else seeds
    if params.unknown_cost is None:
        blocked = blocked | unknown
    return blocked


def cost_grid(occ: npt.ArrayLike, resolution: float, params: PlanParams) -> FloatArray:
    """(H, W) cost per metre ``1 + w * O / 100``, ``inf`` where impassable (module docstring)."""
    _check_resolution(resolution)
    f, unknown = _occupancy(occ)
    if params.unknown_cost is not None:
        f = np.where(unknown, params.unknown_cost, f)
    c = 1.0 + params.cost_weight * f / 100.0
    c[footprint_mask(occ, resolution, params)] = np.inf
    return c


def _check_resolution(resolution: float) -> None:
    if not (math.isfinite(resolution) and resolution > 0):
        msg = f"resolution must be a finite number of metres > 0, got {resolution!r}"
        raise ValueError(msg)


def path_cost(cost: FloatArray, path: npt.ArrayLike, resolution: float) -> float:
    """The cost of ``path`` ((N, 2) cells, each a neighbour of the last) on ``cost``.

    inf if it enters an impassable cell. Raises if two cells are not neighbours."""
    p = np.asarray(path, dtype=np.int64).reshape(-1, 2)
    if p.shape[0] == 0:
        return math.inf
    d = np.abs(np.diff(p, axis=0))
    if d.size and (d.max() > 1 or (d.sum(axis=1) == 0).any()):
        k = int(np.argmax((d.max(axis=1) > 1) | (d.sum(axis=1) == 0)))
        msg = f"path cells {k} {tuple(p[k])} and {k + 1} {tuple(p[k + 1])} are not neighbours"
        raise ValueError(msg)
    c = cost[p[:, 0], p[:, 1]]
    if not np.isfinite(c).all():
        return math.inf
    step = np.where(d.sum(axis=1) == 2, SQRT2 * resolution, resolution)
    return float(np.sum(step * (c[:-1] + c[1:]) * 0.5))


def path_length(path: npt.ArrayLike, resolution: float) -> float:
    p = np.asarray(path, dtype=np.int64).reshape(-1, 2)
    if p.shape[0] < 2:
        return 0.0
    d = np.abs(np.diff(p, axis=0)).sum(axis=1)
    return float(np.sum(np.where(d == 2, SQRT2 * resolution, resolution)))


# -- the searches ----------------------------------------------------------------


def _check_cell(what: str, cell: tuple[int, int], shape: tuple[int, ...]) -> tuple[int, int]:
    i, j = int(cell[0]), int(cell[1])
    if not (0 <= i < shape[0] and 0 <= j < shape[1]):
        msg = f"{what} cell (i={i}, j={j}) is outside the {shape[0]} x {shape[1]} grid"
        raise ValueError(msg)
    return i, j


def _endpoint_reason(cost: FloatArray, start: tuple[int, int], goal: tuple[int, int]) -> str | None:
    for what, (i, j) in (("start", start), ("goal", goal)):
        if not math.isfinite(cost[i, j]):
            return (
                f"the {what} cell ({i}, {j}) is impassable (lethal, inside the footprint "
                "of a lethal cell, or unknown)"
            )
    return None


def _result(path: IntArray, total: float, resolution: float, expanded: int) -> PlanResult:
    if path.shape[0] == 0:
        return PlanResult(
            False, path, math.inf, math.nan, expanded,
            "no path: the goal is not reachable from the start over passable cells",
        )  # fmt: skip
    return PlanResult(True, path, total, path_length(path, resolution), expanded)


def plan_on_costs(
    cost: FloatArray, resolution: float, start: tuple[int, int], goal: tuple[int, int]
) -> PlanResult:
    """A* (numba) on a :func:`cost_grid`; start and goal are ``(i, j)`` cells."""
    _check_resolution(resolution)
    c = np.ascontiguousarray(cost, dtype=np.float64)
    s = _check_cell("start", start, c.shape)
    g = _check_cell("goal", goal, c.shape)
    if (why := _endpoint_reason(c, s, g)) is not None:
        return PlanResult(False, np.empty((0, 2), np.int64), math.inf, math.nan, 0, why)
    finite = c[np.isfinite(c)]
    # The least cost per metre of any cell a path may use: every step of length L costs
    # at least L * cmin, so cmin * octile distance never overestimates (admissible and,
    # step by step, consistent). The margin keeps rounding from breaking that.
    cmin = float(finite.min()) * (1.0 - 1e-12)
    path, total, expanded = _astar(c, float(resolution), s[0], s[1], g[0], g[1], cmin)
    return _result(path, float(total), resolution, int(expanded))


def plan(
    occ: npt.ArrayLike,
    resolution: float,
    start: tuple[int, int],
    goal: tuple[int, int],
    params: PlanParams | None = None,
) -> PlanResult:
    """The least-cost path from ``start`` to ``goal`` (``(i, j)`` cells) on an occupancy grid."""
    params = params or PlanParams()
    return plan_on_costs(cost_grid(occ, resolution, params), resolution, start, goal)


@numba.njit(cache=True, nogil=True)
def _astar(cost, res, si, sj, gi, gj, cmin):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel
    # Flat indices into a copy of the grid with an impassable border: no bounds checks.
    h, w = cost.shape
    ww = w + 2
    n = (h + 2) * ww
    c = np.full(n, np.inf)
    for i in range(h):
        for j in range(w):
            c[(i + 1) * ww + j + 1] = cost[i, j]
    gcost = np.empty(n)
    parent = np.empty(n, dtype=np.int32)
    # Where each cell is in the heap: -1 never reached, -2 closed. An indexed 4-ary heap
    # with decrease-key (not lazy deletion) pushes each cell once; 2.2x faster here.
    pos = np.full(n, -1, dtype=np.int32)
    off = np.array([-ww, ww, -1, 1, -ww - 1, -ww + 1, ww - 1, ww + 1])
    hkey = np.empty(h * w + 1, dtype=np.float64)
    hval = np.empty(h * w + 1, dtype=np.int32)
    diag = res * math.sqrt(2.0)
    hscale = cmin * res
    sq2m1 = math.sqrt(2.0) - 1.0
    start = (si + 1) * ww + sj + 1
    goal = (gi + 1) * ww + gj + 1
    gcost[start] = 0.0
    hkey[0] = 0.0
    hval[0] = start
    pos[start] = 0
    size = 1
    expanded = 0
    found = False
    while size > 0:
        node = hval[0]
        pos[node] = -2
        size -= 1
        if size > 0:  # sift the last entry down from the root
            k = hkey[size]
            v = hval[size]
            p = 0
            while True:
                ch = 4 * p + 1
                if ch >= size:
                    break
                best = ch
                bk = hkey[ch]
                for q in range(ch + 1, min(ch + 4, size)):
                    if hkey[q] < bk:
                        bk = hkey[q]
                        best = q
                if bk < k:
                    hkey[p] = bk
                    hval[p] = hval[best]
                    pos[hval[p]] = p
                    p = best
                else:
                    break
            hkey[p] = k
            hval[p] = v
            pos[v] = p
        expanded += 1
        if node == goal:
            found = True
            break
        gn = gcost[node]
        cn = c[node]
        for d in range(8):
            a = node + off[d]
            ca = c[a]
            pa = pos[a]
            if pa == -2 or ca == np.inf:
                continue
            ng = gn + (res if d < 4 else diag) * (cn + ca) * 0.5  # the step rule
            if pa == -1:
                p = size
                size += 1
            elif ng < gcost[a]:
                p = pa
            else:
                continue
            gcost[a] = ng
            parent[a] = node
            ai = a // ww
            di = abs(ai - gi - 1)
            dj = abs(a - ai * ww - gj - 1)
            f = ng + hscale * (max(di, dj) + sq2m1 * min(di, dj))  # octile distance
            while p > 0:  # sift up
                up = (p - 1) >> 2
                if hkey[up] > f:
                    hkey[p] = hkey[up]
                    hval[p] = hval[up]
                    pos[hval[p]] = p
                    p = up
                else:
                    break
            hkey[p] = f
            hval[p] = a
            pos[a] = p
    if not found:
        return np.empty((0, 2), dtype=np.int64), np.inf, expanded
    count = 1
    node = goal
    while node != start:
        node = parent[node]
        count += 1
    path = np.empty((count, 2), dtype=np.int64)
    node = goal
    for k in range(count - 1, -1, -1):
        path[k, 0] = node // ww - 1
        path[k, 1] = node % ww - 1
        node = parent[node]
    return path, gcost[goal], expanded


def plan_reference(
    occ: npt.ArrayLike,
    resolution: float,
    start: tuple[int, int],
    goal: tuple[int, int],
    params: PlanParams | None = None,
) -> PlanResult:
    """:func:`plan` by plain Dijkstra (heapq) over the same :func:`cost_grid`: the reference."""
    params = params or PlanParams()
    c = cost_grid(occ, resolution, params)
    s = _check_cell("start", start, c.shape)
    g = _check_cell("goal", goal, c.shape)
    if (why := _endpoint_reason(c, s, g)) is not None:
        return PlanResult(False, np.empty((0, 2), np.int64), math.inf, math.nan, 0, why)
    h, w = c.shape
    best: dict[tuple[int, int], float] = {s: 0.0}
    parent: dict[tuple[int, int], tuple[int, int]] = {}
    done: set[tuple[int, int]] = set()
    heap: list[tuple[float, tuple[int, int]]] = [(0.0, s)]
    expanded = 0
    while heap:
        gn, node = heapq.heappop(heap)
        if node in done:
            continue
        done.add(node)
        expanded += 1
        if node == g:
            break
        ni, nj = node
        for di, dj in zip(_DI.tolist(), _DJ.tolist(), strict=True):
            a = (ni + di, nj + dj)
            if not (0 <= a[0] < h and 0 <= a[1] < w) or a in done:
                continue
            ca = float(c[a])
            if not math.isfinite(ca):
                continue
            step = resolution * (SQRT2 if di and dj else 1.0)
            ng = gn + step * (float(c[ni, nj]) + ca) * 0.5
            if ng < best.get(a, math.inf):
                best[a] = ng
                parent[a] = node
                heapq.heappush(heap, (ng, a))
    if g not in done:
        return _result(np.empty((0, 2), np.int64), math.inf, resolution, expanded)
    cells = [g]
    while cells[-1] != s:
        cells.append(parent[cells[-1]])
    return _result(np.array(cells[::-1], dtype=np.int64), best[g], resolution, expanded)


# -- world-frame requests (the CLI and the map/plan queryable) -----------------------

#: PlanParams fields a request's "options" may set, and their types.
OPTIONS: dict[str, type] = {
    "cost_weight": float,
    "lethal": float,
    "unknown_cost": float,
    "radius_m": float,
    "inflate_unknown": bool,
}


def params_from_options(
    options: Mapping[str, Any] | None, base: PlanParams | None = None
) -> PlanParams:
    """``base`` (default :class:`PlanParams`) with the request's ``options`` applied.

    Raises ValueError naming an unknown option or a bad value."""
    base = base or PlanParams()
    if options is None:
        return base
    if not isinstance(options, Mapping):
        msg = f"options must be an object, got {type(options).__name__}"
        raise ValueError(msg)
    changes: dict[str, Any] = {}
    for name, value in options.items():
        kind = OPTIONS.get(name)
        if kind is None:
            msg = f"unknown option {name!r}; known: {', '.join(OPTIONS)}"
            raise ValueError(msg)
        if name == "unknown_cost" and value is None:
            changes[name] = None
        elif kind is bool:
            if not isinstance(value, bool):
                msg = f"option {name} must be true or false, got {value!r}"
                raise ValueError(msg)
            changes[name] = value
        else:
            if isinstance(value, bool) or not isinstance(value, int | float):
                msg = f"option {name} must be a number, got {value!r}"
                raise ValueError(msg)
            changes[name] = float(value)
    return replace(base, **changes)


def _xy(what: str, v: Any) -> tuple[float, float]:
    if (
        not isinstance(v, list | tuple)
        or len(v) != 2
        or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in v)
        or not all(math.isfinite(float(c)) for c in v)
    ):
        msg = f"{what} must be [x, y], two finite numbers of metres, got {v!r}"
        raise ValueError(msg)
    return float(v[0]), float(v[1])


def plan_world(
    occ: npt.ArrayLike,
    spec: GridSpec,
    start_xy: Any,
    goal_xy: Any,
    params: PlanParams | None = None,
) -> dict[str, Any]:
    """Plan between two world points (metres, ``spec.frame``) on ``occ`` over ``spec``.

    The reply (JSON-ready): ``found``; ``code``: ``ok``, ``no_path``,
    ``start_outside`` / ``goal_outside`` (off the grid), ``start_blocked`` /
    ``goal_blocked`` (impassable cell); ``reason`` (None when found);
    ``waypoints``: ``[[x, y], ...]`` the path's cell centres, metres;
    ``length_m``; ``cost`` (metres of free ground it is worth);
    ``worst_cell``: the path's costliest cell (i, j, x, y, occupancy, -1 for
    unknown); the cells and the parameters used. Raises ValueError for a
    malformed point or an occupancy grid that does not match ``spec``."""
    params = params or PlanParams()
    o = np.asarray(occ)
    if o.shape != spec.shape:
        msg = f"occupancy grid {o.shape} does not match the grid spec {spec.shape}"
        raise ValueError(msg)
    s_xy, g_xy = _xy("start", start_xy), _xy("goal", goal_xy)
    reply: dict[str, Any] = {
        "found": False,
        "code": "ok",
        "reason": None,
        "frame": spec.frame,
        "start": list(s_xy),
        "goal": list(g_xy),
        "waypoints": [],
        "length_m": None,
        "cost": None,
        "worst_cell": None,
        "params": {
            "cost_weight": params.cost_weight,
            "lethal": params.lethal,
            "unknown_cost": params.unknown_cost,
            "radius_m": params.radius_m,
            "inflate_unknown": params.inflate_unknown,
        },
        "resolution": spec.resolution,
    }
    cells = []
    x0, y0 = spec.origin_x, spec.origin_y
    x1, y1 = x0 + spec.width * spec.resolution, y0 + spec.height * spec.resolution
    for what, (x, y) in (("start", s_xy), ("goal", g_xy)):
        i, j = (int(v) for v in spec.world_to_cell((x, y)))
        if not (0 <= i < spec.height and 0 <= j < spec.width):
            reply["code"] = f"{what}_outside"
            reply["reason"] = (
                f"the {what} ({x:g}, {y:g}) is outside the map: x in [{x0:g}, {x1:g}), "
                f"y in [{y0:g}, {y1:g}) m ({spec.frame})"
            )
            return reply
        cells.append((i, j))
    reply["start_cell"], reply["goal_cell"] = list(cells[0]), list(cells[1])
    cost = cost_grid(o, spec.resolution, params)
    for what, (i, j) in zip(("start", "goal"), cells, strict=True):
        if not math.isfinite(cost[i, j]):
            f = float(o[i, j])
            why = (
                "unknown"
                if math.isnan(f) or f == UNKNOWN
                else (
                    "lethal" if f >= params.lethal else "within the robot's radius of a lethal cell"
                )
            )
            reply["code"] = f"{what}_blocked"
            reply["reason"] = f"the {what} cell ({i}, {j}) is impassable: {why} (occupancy {f:g})"
            return reply
    r = plan_on_costs(cost, spec.resolution, cells[0], cells[1])
    reply["expanded"] = r.expanded
    if not r.found:
        reply["code"] = "no_path"
        reply["reason"] = r.reason
        return reply
    xs, ys = spec.cell_center(r.path[:, 0], r.path[:, 1])
    k = int(np.argmax(cost[r.path[:, 0], r.path[:, 1]]))
    wi, wj = int(r.path[k, 0]), int(r.path[k, 1])
    wv = float(o[wi, wj])
    reply.update(
        found=True,
        waypoints=[[round(float(x), 4), round(float(y), 4)] for x, y in zip(xs, ys, strict=True)],
        length_m=round(r.length_m, 6),
        cost=round(r.cost, 6),
        worst_cell={
            "i": wi,
            "j": wj,
            "x": round(float(xs[k]), 4),
            "y": round(float(ys[k]), 4),
            "occupancy": -1 if math.isnan(wv) or wv == UNKNOWN else wv,
            "cost_per_m": round(float(cost[wi, wj]), 6),
        },
    )
    return reply
