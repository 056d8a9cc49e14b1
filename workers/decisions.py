"""Decision metrics: judge a traversability map by the paths it makes a robot take.

RMSE over cells weighs a one-point error on flat ground like a slide shown as
drivable; these metrics weigh what a planner does with the map. Given a map
and the ground truth on the same grid (both Nav2 occupancy, 0..100, -1 or
NaN unknown; row i = y, column j = x as in ``workers.grid``), and the
planner's parameters (``workers.planning.PlanParams``, the same footprint
for both):

* **pairs**: K start/goal cells drawn with a seeded generator among the cells
  the robot's centre may occupy in truth (known, below lethal, outside the
  footprint of a truth-lethal cell) that the map also knows ("inside the
  mapped area"), at least ``min_separation_m`` apart;
* **found**: of the pairs with a path in truth, the share with a path on the
  map (a map start or goal shown lethal is a "not found");
* **safe**: of the paths planned on the map, the share that enter no cell
  lethal in truth (``O_true >= lethal``: T <= 0, the robot slides);
* **excess cost**: for safe paths, (true cost of the planned path) / (true
  cost of the optimal path on the truth) - 1. True costs are
  ``1 + w * O_true / 100`` per metre with the planner's step rule; the
  planned path is costed without the footprint (it may pass closer to a
  truth-lethal cell than the footprint allows, which ``clear`` reports), so
  a path that cuts a corner of the truth footprint may score slightly below 0;
* **cell confusion**: false-safe cells (lethal in truth, known and below
  lethal on the map) over the truth-lethal cells; false-lethal cells (free
  in truth, lethal on the map) over the truth-free cells. Map-unknown cells
  count as ``unknown_cost`` when the planner costs them, else as neither;
* **exposed false-safe cells** (``false_safe_exposed``, and its rate over the
  truth-lethal cells): the truth-lethal cells the planner may still put the
  robot's centre on, i.e. not covered by the inflated footprint of a
  map-lethal cell (nor unknown and impassable). A face the map places one
  cell off is false-safe cell by cell yet not exposed: the footprint keeps
  paths off it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from workers.planning import PlanParams, cost_grid, footprint_mask, path_cost, plan_on_costs

__all__ = [
    "ROBOT_RADIUS_M",
    "CellConfusion",
    "DecisionMetrics",
    "PairOutcome",
    "cell_confusion",
    "decision_metrics",
    "draw_pairs",
    "evaluate_pairs",
]


ROBOT_RADIUS_M = 0.3
"""The footprint radius ``travmap demo`` scores with (and ``travmap plan``'s default), m."""


@dataclass(frozen=True, slots=True)
class PairOutcome:
    """One start/goal pair. Costs in metres of free ground; None where not defined."""

    start: tuple[int, int]
    goal: tuple[int, int]
    truth_cost: float | None  # optimal cost in truth; None: no path in truth
    map_found: bool
    map_cost: float | None  # the planned path's cost on the map
    true_cost: float | None  # the planned path's cost in truth (None if it enters truth-lethal)
    lethal_cells: int  # truth-lethal cells the planned path enters
    clear: bool  # the planned path enters no cell inside the truth footprint
    excess: float | None  # true_cost / truth_cost - 1, for safe paths where both exist
    reason: str | None  # why the map found no path

    @property
    def safe(self) -> bool:
        return self.map_found and self.lethal_cells == 0

    def to_dict(self) -> dict[str, Any]:
        def r(v: float | None) -> float | None:
            return None if v is None else round(v, 6)

        return {
            "start": list(self.start),
            "goal": list(self.goal),
            "truth_cost": r(self.truth_cost),
            "map_found": self.map_found,
            "map_cost": r(self.map_cost),
            "true_cost": r(self.true_cost),
            "safe": self.safe,
            "lethal_cells": self.lethal_cells,
            "clear": self.clear,
            "excess": r(self.excess),
            "reason": self.reason,
        }


@dataclass(frozen=True, slots=True)
class CellConfusion:
    """Counts of cells; rates are None when their denominator is 0."""

    truth_lethal: int
    truth_free: int
    false_safe: int
    false_lethal: int

    @property
    def false_safe_rate(self) -> float | None:
        return self.false_safe / self.truth_lethal if self.truth_lethal else None

    @property
    def false_lethal_rate(self) -> float | None:
        return self.false_lethal / self.truth_free if self.truth_free else None

    def to_dict(self) -> dict[str, Any]:
        return {
            "truth_lethal": self.truth_lethal,
            "truth_free": self.truth_free,
            "false_safe": self.false_safe,
            "false_lethal": self.false_lethal,
            "false_safe_rate": self.false_safe_rate,
            "false_lethal_rate": self.false_lethal_rate,
        }


@dataclass(frozen=True, slots=True)
class DecisionMetrics:
    """The metrics over all pairs (module docstring); rates None when nothing to count."""

    pairs: list[PairOutcome]
    cells: CellConfusion
    candidates: int | None  # cells a pair end could be drawn from (None: pairs given)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def truth_reachable(self) -> int:
        return sum(p.truth_cost is not None for p in self.pairs)

    @property
    def found_rate(self) -> float | None:
        n = self.truth_reachable
        hit = sum(p.truth_cost is not None and p.map_found for p in self.pairs)
        return hit / n if n else None

    @property
    def safe_rate(self) -> float | None:
        planned = [p for p in self.pairs if p.map_found]
        return sum(p.safe for p in planned) / len(planned) if planned else None

    def _worst(self, key: Callable[[PairOutcome], float]) -> dict[str, Any] | None:
        """The pair with the largest ``key`` (None if none scores above 0, rounding aside)."""
        if not self.pairs:
            return None
        worst = max(self.pairs, key=key)
        return worst.to_dict() if key(worst) > 1e-9 else None

    def excess(self) -> npt.NDArray[np.float64]:
        return np.array([p.excess for p in self.pairs if p.excess is not None], dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        ex = self.excess()
        planned = sum(p.map_found for p in self.pairs)

        def q(v: float) -> float | None:
            return round(float(v), 6) if ex.size else None

        return {
            "pairs": len(self.pairs),
            "candidates": self.candidates,
            "truth_reachable": self.truth_reachable,
            "planned": planned,
            "found_rate": self.found_rate,
            "safe_rate": self.safe_rate,
            "unsafe": sum(p.map_found and not p.safe for p in self.pairs),
            "clear_rate": (
                sum(p.clear for p in self.pairs if p.map_found) / planned if planned else None
            ),
            "excess_median": q(np.median(ex)) if ex.size else None,
            "excess_p95": q(np.percentile(ex, 95)) if ex.size else None,
            "excess_max": q(ex.max()) if ex.size else None,
            "cells": self.cells.to_dict(),
            "worst_unsafe": self._worst(lambda p: p.lethal_cells if p.map_found else 0),
            "worst_excess": self._worst(lambda p: -math.inf if p.excess is None else p.excess),
            **self.extra,
        }


def _check_pair(occ_map: npt.ArrayLike, truth: npt.ArrayLike) -> tuple[Any, Any]:
    m, t = np.asarray(occ_map), np.asarray(truth)
    if m.ndim != 2 or m.shape != t.shape:
        msg = f"map and truth must be 2-D grids of one shape, got {m.shape} and {t.shape}"
        raise ValueError(msg)
    return m, t


def _known(a: npt.NDArray[Any]) -> npt.NDArray[np.bool_]:
    f = a.astype(np.float64)
    out: npt.NDArray[np.bool_] = ~(np.isnan(f) | (f == -1))
    return out


def cell_confusion(
    occ_map: npt.ArrayLike, truth: npt.ArrayLike, params: PlanParams | None = None
) -> CellConfusion:
    """False-safe and false-lethal cells of ``occ_map`` against ``truth`` (module docstring)."""
    params = params or PlanParams()
    m, t = _check_pair(occ_map, truth)
    tk, mk = _known(t), _known(m)
    tf = np.where(tk, t.astype(np.float64), np.nan)
    mf = m.astype(np.float64)
    if params.unknown_cost is not None:
        mf = np.where(mk, mf, params.unknown_cost)
        mk = np.ones_like(mk)
    t_lethal = tk & (tf >= params.lethal)
    t_free = tk & (tf < params.lethal)
    m_lethal = mk & (mf >= params.lethal)
    m_below = mk & (mf < params.lethal)
    return CellConfusion(
        truth_lethal=int(t_lethal.sum()),
        truth_free=int(t_free.sum()),
        false_safe=int((t_lethal & m_below).sum()),
        false_lethal=int((t_free & m_lethal).sum()),
    )


def draw_pairs(
    occ_map: npt.ArrayLike,
    truth: npt.ArrayLike,
    resolution: float,
    *,
    pairs: int = 200,
    seed: int = 0,
    params: PlanParams | None = None,
    min_separation_m: float = 1.0,
) -> tuple[list[tuple[tuple[int, int], tuple[int, int]]], int]:
    """``pairs`` seeded (start, goal) cells, and how many cells they were drawn from.

    Both ends free in truth (the robot's centre may stand there, footprint
    included) and known on the map; ends at least ``min_separation_m``
    apart. Fewer pairs come back when too few cells qualify."""
    params = params or PlanParams()
    m, t = _check_pair(occ_map, truth)
    if pairs < 0 or not (math.isfinite(min_separation_m) and min_separation_m >= 0):
        msg = f"pairs must be >= 0 and min_separation_m >= 0, got {pairs}, {min_separation_m}"
        raise ValueError(msg)
    cand = np.argwhere(~footprint_mask(t, resolution, params) & _known(t) & _known(m))
    out: list[tuple[tuple[int, int], tuple[int, int]]] = []
    rng = np.random.default_rng(seed)
    sep2 = (min_separation_m / resolution) ** 2
    tries = 0
    while len(cand) >= 2 and len(out) < pairs and tries < 50 * pairs:
        tries += 1
        a, b = rng.choice(len(cand), 2, replace=False)
        s = (int(cand[a, 0]), int(cand[a, 1]))
        g = (int(cand[b, 0]), int(cand[b, 1]))
        if (s[0] - g[0]) ** 2 + (s[1] - g[1]) ** 2 >= sep2:
            out.append((s, g))
    return out, int(len(cand))


def evaluate_pairs(
    occ_map: npt.ArrayLike,
    truth: npt.ArrayLike,
    resolution: float,
    pairs: list[tuple[tuple[int, int], tuple[int, int]]],
    params: PlanParams | None = None,
) -> DecisionMetrics:
    """Plan each (start, goal) pair on the map and on the truth and compare (module docstring)."""
    params = params or PlanParams()
    m, t = _check_pair(occ_map, truth)
    truth_cost = cost_grid(t, resolution, params)
    map_cost = cost_grid(m, resolution, params)
    bare = replace(params, radius_m=0.0, inflate_unknown=False)
    truth_bare = cost_grid(t, resolution, bare)  # the true cost of any path, no footprint
    truth_blocked = footprint_mask(t, resolution, params)
    t_known = _known(t)
    t_lethal = t_known & (np.where(t_known, t.astype(np.float64), 0.0) >= params.lethal)
    outcomes = [
        _one_pair(s, g, resolution, truth_cost, map_cost, truth_bare, truth_blocked, t_lethal)
        for s, g in pairs
    ]
    cells = cell_confusion(m, t, params)
    # Of the false-safe cells, those the planner may put the robot's centre on: not
    # covered by the footprint of a map-lethal cell (nor unknown and impassable).
    exposed = int((t_lethal & np.isfinite(map_cost)).sum())
    extra = {
        "false_safe_exposed": exposed,
        "false_safe_exposed_rate": exposed / cells.truth_lethal if cells.truth_lethal else None,
    }
    return DecisionMetrics(outcomes, cells, None, extra)


def decision_metrics(
    occ_map: npt.ArrayLike,
    truth: npt.ArrayLike,
    resolution: float,
    *,
    pairs: int = 200,
    seed: int = 0,
    params: PlanParams | None = None,
    min_separation_m: float = 1.0,
) -> DecisionMetrics:
    """:func:`draw_pairs` then :func:`evaluate_pairs`: the metrics of a map against its truth.

    resolution: cell edge, m. Raises ValueError on grids of different shapes
    or values outside -1 / NaN / [0, 100]."""
    drawn, candidates = draw_pairs(
        occ_map, truth, resolution, pairs=pairs, seed=seed, params=params,
        min_separation_m=min_separation_m,
    )  # fmt: skip
    out = evaluate_pairs(occ_map, truth, resolution, drawn, params)
    return replace(out, candidates=candidates)


def _one_pair(  # noqa: PLR0917 - private, called once
    s: tuple[int, int],
    g: tuple[int, int],
    resolution: float,
    truth_cost: npt.NDArray[np.float64],
    map_cost: npt.NDArray[np.float64],
    truth_bare: npt.NDArray[np.float64],
    truth_blocked: npt.NDArray[np.bool_],
    t_lethal: npt.NDArray[np.bool_],
) -> PairOutcome:
    best = plan_on_costs(truth_cost, resolution, s, g)
    got = plan_on_costs(map_cost, resolution, s, g)
    t_opt = best.cost if best.found else None
    if not got.found:
        return PairOutcome(s, g, t_opt, False, None, None, 0, False, None, got.reason)
    i, j = got.path[:, 0], got.path[:, 1]
    lethal = int(t_lethal[i, j].sum())
    true = path_cost(truth_bare, got.path, resolution)
    true_cost = true if math.isfinite(true) else None
    excess = None
    if lethal == 0 and true_cost is not None and t_opt is not None and t_opt > 0:
        excess = true_cost / t_opt - 1.0
    clear = not bool(truth_blocked[i, j].any())
    return PairOutcome(s, g, t_opt, True, got.cost, true_cost, lethal, clear, excess, None)
