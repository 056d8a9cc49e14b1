"""``travmap bench plan``: a corner-to-corner path over a 400 x 400 grid, ours vs MCP_Geometric.

The grid is shaped like a traversability map (``synthetic_map``): smooth
occupancy 0..60 over the ground, lethal ramps in blobs (~8 % of the cells),
unknown holes (~4 %), planned with a 0.3 m footprint at 0.1 m cells. A
second grid, ``uniform``, draws every cell's occupancy at random in 0..60
(with the same lethal and unknown share): A*'s heuristic (the least cost per
metre times the octile distance) is weakest there, so it is our worst case.

Each row times, median over ``--repeat`` runs, on the same cost grid
(``workers.planning.cost_grid``, timed on its own as ``cost grid``):

* ``ours``: ``plan_on_costs`` (numba A*, optimal);
* ``MCP_Geometric``: scikit-image's Dijkstra (``find_costs`` from the start,
  stopping at the goal, then ``traceback``), the same step rule;
* ``reference``: ``plan_reference``'s heapq Dijkstra (``--reference-repeat`` runs).

``agree`` says whether the three costs are equal to 1e-9 (relative). Needs
scikit-image (``pip install scikit-image``, the ``bench`` extra).
"""

from __future__ import annotations

import argparse
import math
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from service.cli.bench.common import add_cpu_time, bench_clock, median_ms, table
from workers.planning import (
    PlanParams,
    PlanResult,
    cost_grid,
    path_cost,
    plan_on_costs,
    plan_reference,
)

__all__ = ["add_arguments", "format_table", "mcp_geometric", "run", "synthetic_map"]

RESOLUTION = 0.1
RADIUS_M = 0.3


def synthetic_map(n: int, *, seed: int = 0, uniform: bool = False) -> npt.NDArray[np.int8]:
    """An (n, n) int8 occupancy grid (-1 unknown, 0..100) shaped like a map."""
    rng = np.random.default_rng(seed)

    def smooth(sigma: float) -> npt.NDArray[np.float32]:
        f = cv2.GaussianBlur(rng.standard_normal((n, n)).astype(np.float32), (0, 0), sigma)
        out: npt.NDArray[np.float32] = (f - f.min()) / max(float(f.max() - f.min()), 1e-9)
        return out

    occ = rng.uniform(0, 60, (n, n)) if uniform else 60.0 * smooth(12.0) ** 2
    lethal = smooth(8.0)
    unknown = smooth(5.0)
    out = np.rint(occ).astype(np.int8)
    out[lethal > np.quantile(lethal, 0.92)] = 100
    out[unknown > np.quantile(unknown, 0.96)] = -1
    return out


def mcp_geometric(
    cost: npt.NDArray[np.float64], resolution: float, start: tuple[int, int], goal: tuple[int, int]
) -> tuple[npt.NDArray[np.int64], float]:
    """scikit-image's ``MCP_Geometric`` on a cost grid (inf impassable): (path, cost)."""
    from skimage.graph import MCP_Geometric

    mcp = MCP_Geometric(cost, fully_connected=True, sampling=(resolution, resolution))
    cum, _ = mcp.find_costs([start], [goal])
    total = float(cum[goal])
    if not math.isfinite(total):
        return np.empty((0, 2), np.int64), math.inf
    return np.asarray(mcp.traceback(goal), dtype=np.int64), total


def _free_near(cost: npt.NDArray[np.float64], i: int, j: int) -> tuple[int, int]:
    """The passable cell nearest (i, j)."""
    ii, jj = np.nonzero(np.isfinite(cost))
    k = int(np.argmin((ii - i) ** 2 + (jj - j) ** 2))
    return int(ii[k]), int(jj[k])


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--size", type=int, default=400, help="grid cells per side (default 400)")
    parser.add_argument("--repeat", type=int, default=20, help="timed runs (default 20)")
    parser.add_argument(
        "--reference-repeat", type=int, default=1, help="timed runs of the heapq reference (1)"
    )
    parser.add_argument("--warmup", type=int, default=2, help="untimed runs first (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic grids (0)")
    add_cpu_time(parser)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Time ours, MCP_Geometric and the reference on each grid; the dict is the JSON result."""
    try:
        import skimage
    except ImportError:
        msg = "scikit-image is not installed: pip install scikit-image (the bench extra)"
        raise ValueError(msg) from None
    n = args.size
    if n < 8 or args.repeat < 1 or args.reference_repeat < 0 or args.warmup < 0:
        msg = "--size must be >= 8, --repeat >= 1, --reference-repeat and --warmup >= 0"
        raise ValueError(msg)
    params = PlanParams(radius_m=RADIUS_M)
    clock, clock_name = bench_clock(args)
    grids: dict[str, Any] = {}
    for name, uniform in (("terrain", False), ("uniform", True)):
        occ = synthetic_map(n, seed=args.seed, uniform=uniform)
        cost = cost_grid(occ, RESOLUTION, params)
        s = _free_near(cost, 2, 2)
        g = _free_near(cost, n - 3, n - 3)
        ours: list[PlanResult] = []
        lib: list[tuple[npt.NDArray[np.int64], float]] = []

        def grid_once(o: npt.NDArray[np.int8] = occ) -> None:
            cost_grid(o, RESOLUTION, params)

        def ours_once(
            c: npt.NDArray[np.float64] = cost,
            s: tuple[int, int] = s,
            g: tuple[int, int] = g,
            out: list[PlanResult] = ours,
        ) -> None:
            out.append(plan_on_costs(c, RESOLUTION, s, g))

        def lib_once(
            c: npt.NDArray[np.float64] = cost,
            s: tuple[int, int] = s,
            g: tuple[int, int] = g,
            out: list[tuple[npt.NDArray[np.int64], float]] = lib,
        ) -> None:
            out.append(mcp_geometric(c, RESOLUTION, s, g))

        cost_ms = median_ms(grid_once, repeat=args.repeat, warmup=1, clock=clock)
        ours_ms = median_ms(ours_once, repeat=args.repeat, warmup=args.warmup, clock=clock)
        lib_ms = median_ms(lib_once, repeat=args.repeat, warmup=args.warmup, clock=clock)
        ref_ms = math.nan
        ref_cost = math.nan
        if args.reference_repeat:
            times = []
            for _ in range(args.reference_repeat):
                t0 = clock()
                ref = plan_reference(occ, RESOLUTION, s, g, params)
                times.append((clock() - t0) / 1e6)
            ref_ms, ref_cost = float(np.median(times)), ref.cost
        a, (lib_path, lib_cost) = ours[-1], lib[-1]
        costs = [a.cost, lib_cost, path_cost(cost, lib_path, RESOLUTION)]
        if args.reference_repeat:
            costs.append(ref_cost)
        agree = all(math.isclose(c, a.cost, rel_tol=1e-9) for c in costs)
        grids[name] = {
            "start": list(s),
            "goal": list(g),
            "path_cost": round(a.cost, 6),
            "path_cells": int(a.path.shape[0]),
            "expanded": a.expanded,
            "cost_grid_ms_median": round(cost_ms, 3),
            "ours_ms_median": round(ours_ms, 3),
            "mcp_geometric_ms_median": round(lib_ms, 3),
            "reference_ms_median": None if math.isnan(ref_ms) else round(ref_ms, 1),
            "speedup_vs_mcp_geometric": round(lib_ms / ours_ms, 2),
            "agree": agree,
        }
    return {
        "cells": n * n,
        "resolution_m": RESOLUTION,
        "radius_m": RADIUS_M,
        "cost_weight": params.cost_weight,
        "scikit_image": str(getattr(skimage, "__version__", "?")),
        "clock": clock_name,
        "target_ms": 20.0,
        "grids": grids,
    }


def format_table(result: dict[str, Any]) -> str:
    rows = []
    for name, g in result["grids"].items():
        ref = g["reference_ms_median"]
        rows.append(
            (
                name,
                f"{g['ours_ms_median']:.2f}",
                f"{g['mcp_geometric_ms_median']:.2f}",
                "-" if ref is None else f"{ref:.0f}",
                f"{g['cost_grid_ms_median']:.2f}",
                f"{g['expanded']}",
                "yes" if g["agree"] else "NO",
            )
        )
    head = (
        f"{result['cells']} cells of {result['resolution_m']} m, radius {result['radius_m']} m, "
        f"w = {result['cost_weight']}, scikit-image {result['scikit_image']}; "
        f"{result['clock']} clock; target {result['target_ms']:.0f} ms (ours)\n"
    )
    return head + table(
        rows,
        header=(
            "grid",
            "ours A* ms",
            "MCP_Geometric ms",
            "heapq ms",
            "cost grid ms",
            "expanded",
            "costs agree",
        ),
    )
