"""Pictures of the decisions experiment's worst cases (PNG, OpenCV through :mod:`service.render`).

For each pipeline of ``travmap experiment decisions`` (paper, improved,
perfect perception), over all its trials, two cases:

* **unsafe**: the pair whose path, planned on the map, enters the most
  cells lethal in the physical truth (the map led the robot onto them);
* **detour**: the safe pair whose planned path costs the most in truth
  over the truth's optimum (the map forced the longest detour).

Each case is drawn twice side by side, on the map and on the physical
truth (both north-up, the traversability colours, unknown grey), with the
path planned on the map (magenta), the truth's optimal path (cyan), the
start (green) and goal (black) cells, and the offending cells outlined:
for an unsafe case the truth-lethal cells the planned path enters; for a
detour the cells of the true optimum that the map makes impassable
(lethal, inflated or unknown: why the planner went round), and what the
map charges for the optimum when nothing blocks it (its costs did).

The cases are recomputed from the saved final maps (``maps/*.npz``: ``est``
and ``gt_physical``) with the runner's own metric call (200 pairs seeded by
the trial, 0.3 m footprint, :func:`service.experiment.runner.decision_params`),
so the picture shows exactly the pairs the table counted.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from service import render

__all__ = ["WorstCase", "draw_case", "worst_cases", "write_decision_figures"]

_MAP_PATH = (230, 0, 230)  # magenta
_TRUE_PATH = (0, 200, 255)  # cyan
_MARK = (255, 255, 255)  # white squares on a black rim: visible on red and green alike
_START = (0, 170, 0)
_GOAL = (0, 0, 0)
_INK = (0, 0, 0)

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


@dataclass(frozen=True, slots=True)
class WorstCase:
    """One pair of one run, with both paths (``(N, 2)`` cells ``(i, j)``) and what to mark.

    kind: ``"unsafe"`` or ``"detour"``. key: the run (``variant@seed``).
    marked: the offending cells: for unsafe, the truth-lethal cells the planned
    path enters; for a detour, the cells of the true optimum the map blocks.
    map_cost_of_optimum: what the map charges for the true optimum (inf: blocked).
    """

    kind: str
    key: str
    start: tuple[int, int]
    goal: tuple[int, int]
    map_path: I64
    truth_path: I64
    marked: I64
    lethal_cells: int
    excess: float | None
    truth_cost: float | None
    true_cost: float | None
    map_cost_of_optimum: float


def worst_cases(
    runs: Sequence[tuple[str, F64, F64]], resolution: float
) -> dict[str, WorstCase | None]:
    """The worst unsafe and the worst detour over ``runs`` = ``[(key, est, truth), ...]``.

    est: the map's O_trav on the truth's grid (NaN unknown); truth: the physical
    truth (NaN outside the scene). The seed of each run is the number after ``@``
    in its key (the runner's pairs). Ties go to the first run.
    """
    from service.experiment.runner import decision_params
    from workers.decisions import decision_metrics
    from workers.planning import cost_grid, path_cost, plan_on_costs

    params = decision_params()
    best: dict[str, tuple[float, str, Any, F64, F64] | None] = {"unsafe": None, "detour": None}
    for key, est, truth in runs:
        seed = int(key.rsplit("@", 1)[1])
        m = decision_metrics(est, truth, resolution, pairs=200, seed=seed, params=params)
        for p in m.pairs:
            score = {"unsafe": float(p.lethal_cells) if p.map_found else 0.0,
                     "detour": -math.inf if p.excess is None else p.excess}  # fmt: skip
            for kind, s in score.items():
                cur = best[kind]
                if s > 1e-9 and (cur is None or s > cur[0]):
                    best[kind] = (s, key, p, est, truth)
    out: dict[str, WorstCase | None] = {}
    for kind, b in best.items():
        if b is None:
            out[kind] = None
            continue
        _, key, p, est, truth = b
        map_cost = cost_grid(est, resolution, params)
        truth_cost = cost_grid(truth, resolution, params)
        got = plan_on_costs(map_cost, resolution, p.start, p.goal)
        opt = plan_on_costs(truth_cost, resolution, p.start, p.goal)
        if kind == "unsafe":
            tk = np.isfinite(truth)
            lethal = tk & (np.where(tk, truth, 0.0) >= params.lethal)
            marked = got.path[lethal[got.path[:, 0], got.path[:, 1]]]
        else:
            marked = opt.path[~np.isfinite(map_cost[opt.path[:, 0], opt.path[:, 1]])]
        out[kind] = WorstCase(
            kind=kind, key=key, start=p.start, goal=p.goal, map_path=got.path,
            truth_path=opt.path, marked=marked, lethal_cells=p.lethal_cells, excess=p.excess,
            truth_cost=p.truth_cost, true_cost=p.true_cost,
            map_cost_of_optimum=path_cost(map_cost, opt.path, resolution),
        )  # fmt: skip
    return out


def _scale(shape: tuple[int, int], max_side_px: int = 640) -> int:
    return max(2, min(10, max_side_px // max(shape)))


def _px(cells: I64, h: int, s: int) -> npt.NDArray[np.int32]:
    """Cell centres -> image pixels of a north-up picture (row 0 at the bottom), s px a cell."""
    x = (cells[:, 1] + 0.5) * s
    y = (h - 1 - cells[:, 0] + 0.5) * s
    return np.stack([x, y], axis=1).round().astype(np.int32)


def _tile(values: F64, case: WorstCase, title: str, s: int) -> npt.NDArray[np.uint8]:
    """One grid with both paths, the ends and the marked cells; a title bar above."""
    h = values.shape[0]
    img = np.ascontiguousarray(render.label(render.colorize(values, 0, 100), title, scale=s))
    bar = img.shape[0] - h * s  # the title bar's height
    body = np.ascontiguousarray(img[bar:])
    for c in _px(case.marked, h, s) if case.marked.size else []:
        r = max(2, s // 2)
        a, b = (int(c[0]) - r, int(c[1]) - r), (int(c[0]) + r, int(c[1]) + r)
        cv2.rectangle(body, a, b, _INK, 3)
        cv2.rectangle(body, a, b, _MARK, 1)
    for path, col in ((case.truth_path, _TRUE_PATH), (case.map_path, _MAP_PATH)):
        if path.shape[0] >= 2:
            pts = _px(path, h, s).reshape(-1, 1, 2)
            cv2.polylines(body, [pts], False, (255, 255, 255), 4, cv2.LINE_AA)
            cv2.polylines(body, [pts], False, col, 2, cv2.LINE_AA)
    for cell, col in ((case.start, _START), (case.goal, _GOAL)):
        c = _px(np.array([cell], dtype=np.int64), h, s)[0]
        cv2.circle(body, (int(c[0]), int(c[1])), max(3, s // 2 + 1), col, -1, cv2.LINE_AA)
    img[bar:] = body
    return img


def _text_bar(lines: Sequence[str], width: int) -> npt.NDArray[np.uint8]:
    bar = np.full((10 + 20 * len(lines), width, 3), 255, dtype=np.uint8)
    for k, line in enumerate(lines):
        cv2.putText(bar, line, (6, 22 + 20 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.48, _INK, 1,
                    cv2.LINE_AA)  # fmt: skip
    return bar


def draw_case(case: WorstCase, est: F64, truth: F64, resolution: float) -> npt.NDArray[np.uint8]:
    """The case on the map and on the truth, side by side, with a caption; RGB image."""
    s = _scale(est.shape)
    row = render.panel([
        _tile(est, case, f"map ({case.key})", s),
        _tile(truth, case, "physical truth", s),
    ])  # fmt: skip
    (i0, j0), (i1, j1) = case.start, case.goal
    ends = f"start cell ({i0}, {j0}), goal ({i1}, {j1}); {resolution:g} m cells"
    if case.kind == "unsafe":
        lines = [f"unsafe: the path planned on the map enters {case.lethal_cells} truth-lethal "
                 "cell(s) (white squares)", ends]  # fmt: skip
    else:
        ex = 100.0 * (case.excess or 0.0)
        why = (
            f"the map blocks {len(case.marked)} of its cells (white squares)"
            if not math.isfinite(case.map_cost_of_optimum)
            else f"the map charges it {case.map_cost_of_optimum:.2f}: costs, not a block"
        )
        lines = [f"longest detour: the planned path costs {ex:.1f} % more in truth than the "
                 f"optimum ({case.true_cost:.2f} vs {case.truth_cost:.2f})",
                 f"{why}; {ends}"]  # fmt: skip
    key = "magenta: planned on the map; cyan: optimal in truth; green: start; black: goal"
    return render.stack([_text_bar([*lines, key], row.shape[1]), row])


def _load(path: Path) -> dict[str, F64] | None:
    try:
        with np.load(path) as z:
            return {k: np.asarray(z[k], dtype=np.float64) for k in z.files}
    except OSError:
        return None


def write_decision_figures(
    out: Path, variants: Sequence[str], trials: int, maps: dict[str, Path], resolution: float
) -> tuple[list[str], dict[str, dict[str, Any]]]:
    """``decisions_worst_<variant>.png`` for each variant whose maps are saved.

    Returns the file names written and, per variant, a summary of its cases
    (run, ends, truth-lethal cells entered, excess), also written to
    ``decisions_worst.json``.
    """
    written: list[str] = []
    summary: dict[str, dict[str, Any]] = {}
    for v in variants:
        runs: list[tuple[str, F64, F64]] = []
        for k in range(1, trials + 1):
            p = maps.get(f"{v}@{k}")
            d = _load(p) if p is not None else None
            if d is not None and "est" in d and "gt_physical" in d:
                runs.append((f"{v}@{k}", d["est"], d["gt_physical"]))
        if not runs:
            continue
        cases = worst_cases(runs, resolution)
        layers = {key: (est, truth) for key, est, truth in runs}
        parts: list[npt.NDArray[np.uint8]] = []
        summary[v] = {}
        for kind in ("unsafe", "detour"):
            c = cases[kind]
            if c is None:
                what = "unsafe path" if kind == "unsafe" else "detour"
                parts.append(_text_bar([f"{v}: no {what} in {len(runs)} trial(s)"], 640))
                summary[v][kind] = None
                continue
            est, truth = layers[c.key]
            parts.append(draw_case(c, est, truth, resolution))
            summary[v][kind] = {
                "run": c.key, "start": list(c.start), "goal": list(c.goal),
                "lethal_cells": c.lethal_cells,
                "excess": None if c.excess is None else round(c.excess, 6),
            }  # fmt: skip
        parts.append(render.legend(0, 100, "cost"))
        f = f"decisions_worst_{v}.png"
        render.write_png(out / f, render.stack(parts))
        written.append(f)
    if summary:
        (out / "decisions_worst.json").write_text(json.dumps(summary, indent=1) + "\n")
    return written, summary
