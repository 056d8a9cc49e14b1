"""Scoring a map against the simulated arena's ground truth (eq. 19 and coverage).

One definition of the metrics, used by ``travmap demo`` and ``travmap
experiment``: RMSE over cells whose friction is known (as the paper scores
it), with the assumed-mu cells' error beside it, coverage of the ramp cells
with and without assumed cells, slope and friction errors.

Every RMSE is against one of two truths (:mod:`workers.sim.ground_truth`,
docs/DESIGN.md "Two ground truths"): the paper's (keys without a suffix, as
the paper's Tables III-V) and the physical one (keys ending ``_physical``:
vertical faces above the step limit are lethal). :data:`RMSE_DEFS` says,
for each RMSE key, its truth and the cells it covers; the metrics carry it
as ``rmse_defs`` so every number names its truth.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["RING_CELLS", "RMSE_DEFS", "align", "ring_mask", "score_maps", "write_truths"]

RING_CELLS = 2
"""Width of the ring around the ramps, cells: the ground next to the faces."""


def align(grid: Any, layer: str, spec: Any) -> npt.NDArray[np.float64]:
    """Resample an estimated layer onto the ground-truth grid (same lattice)."""
    out = np.full(spec.shape, np.nan)
    if grid is None:
        return out
    src = np.asarray(grid.layers[layer], dtype=np.float64)
    if layer == "occupancy":
        src = np.where(src < 0, np.nan, src)
    di, dj = spec.offset_of(grid.spec)
    h, w = src.shape
    i0, j0 = max(0, di), max(0, dj)
    i1, j1 = min(spec.height, di + h), min(spec.width, dj + w)
    if i1 > i0 and j1 > j0:
        out[i0:i1, j0:j1] = src[i0 - di : i1 - di, j0 - dj : j1 - dj]
    return out


_MEASURED = (
    "every cell the map knows whose friction was measured or interpolated "
    "(cells costed from an assumed mu left out)"
)
_ALL = "every cell the map knows, the assumed-mu cells included"
_RAMPS = "those of the cells of `rmse` whose centre lies on a ramp"

RMSE_DEFS: dict[str, dict[str, str]] = {
    "rmse": {"truth": "paper", "cells": _MEASURED},
    "rmse_ramps": {"truth": "paper", "cells": _RAMPS},
    "rmse_with_assumed": {"truth": "paper", "cells": _ALL},
    "rmse_physical": {"truth": "physical", "cells": _MEASURED},
    "rmse_ramps_physical": {"truth": "physical", "cells": _RAMPS},
    "rmse_with_assumed_physical": {"truth": "physical", "cells": _ALL},
}
"""Each RMSE key: the truth it is against and the cells it covers (eq. 19 over them)."""


def ring_mask(ramp_mask: npt.NDArray[np.bool_], cells: int = RING_CELLS) -> npt.NDArray[np.bool_]:
    """Cells off the ramps within ``cells`` cells (8-connected, Chebyshev) of a ramp cell."""
    grown = ramp_mask.copy()
    h, w = ramp_mask.shape
    for di in range(-cells, cells + 1):
        for dj in range(-cells, cells + 1):
            src = ramp_mask[max(0, -di) : h - max(0, di), max(0, -dj) : w - max(0, dj)]
            grown[max(0, di) : h - max(0, -di), max(0, dj) : w - max(0, -dj)] |= src
    out: npt.NDArray[np.bool_] = grown & ~ramp_mask
    return out


def _ring_share(
    est: npt.NDArray[np.float64], gt: npt.NDArray[np.float64], ring: npt.NDArray[np.bool_]
) -> float | None:
    """Share (0..1) of the squared error over the cells known in both that lies in ``ring``."""
    ok = np.isfinite(est) & np.isfinite(gt)
    sq = np.where(ok, (est - gt) ** 2, 0.0)
    total = float(sq.sum())
    return float(sq[ring].sum()) / total if total > 0 else None


def score_maps(
    scene: Any, trav: Any, slope: Any, friction: Any, *, step_limit_m: float | None = None
) -> tuple[dict[str, Any], dict[str, npt.NDArray[np.float64]]]:
    """Metrics of the newest grids (GridMap or None each) and the aligned layers.

    step_limit_m: the robot's step limit for the physical truth, m (None: 0.15).
    Layers: ``est``, ``gt`` (the paper's truth), ``gt_physical`` (NaN outside
    the scene), ``alpha``, ``gt_alpha``, ``mu``, ``gt_mu``.
    """
    from workers.metrics import coverage_pct, rmse
    from workers.sim.ground_truth import DEFAULT_STEP_LIMIT_M, ground_truth

    limit = DEFAULT_STEP_LIMIT_M if step_limit_m is None else step_limit_m
    gt = ground_truth(scene, step_limit_m=limit)
    phys = np.where(gt.inside, gt.physical, np.nan)
    est = align(trav, "occupancy", gt.spec)
    alpha = align(slope, "alpha", gt.spec)
    mu = align(friction, "mu", gt.spec)
    interp = align(trav, "interpolated", gt.spec)
    # Cells costed from slope with the assumed mu (improved mode; absent: none).
    assumed = align(trav, "assumed", gt.spec) > 0
    est_friction = np.where(assumed, np.nan, est)  # only cells whose friction is known
    arena = np.isfinite(gt.trav)
    ring = ring_mask(gt.ramp_mask)
    metrics: dict[str, Any] = {}
    # RMSE (eq. 19) over cells whose friction is known, as the paper scores it; the
    # assumed cells' error is reported beside it. The same three against each truth.
    for suffix, truth in (("", gt.trav), ("_physical", phys)):
        both = np.isfinite(est_friction) & np.isfinite(truth)
        known_all = np.isfinite(est) & np.isfinite(truth)
        ramps = both & gt.ramp_mask
        metrics |= {
            f"rmse{suffix}": rmse(est_friction, truth) if both.any() else None,
            f"rmse_ramps{suffix}": (
                rmse(est_friction, truth, gt.ramp_mask) if ramps.any() else None
            ),
            f"rmse_with_assumed{suffix}": rmse(est, truth) if known_all.any() else None,
            # Of the squared error over every cell known (assumed included): the ring's share.
            f"ring_sq_error_share{suffix}": _ring_share(est, truth, ring),
        }
    metrics |= {
        "step_limit_m": limit,
        "ring_cells": RING_CELLS,
        "coverage_pct": coverage_pct(est, gt.ramp_mask),
        "coverage_without_assumed_pct": coverage_pct(est_friction, gt.ramp_mask),
        # Slope and friction both measured: neither interpolated nor assumed.
        "coverage_measured_pct": coverage_pct(
            np.where(interp > 0, np.nan, est_friction), gt.ramp_mask
        ),
        # Of the whole arena (the LiDAR sees 360 degrees, the camera 89).
        "known_pct": coverage_pct(est, arena) if arena.any() else None,
        "known_without_assumed_pct": coverage_pct(est_friction, arena) if arena.any() else None,
        "slope_mae_deg": None,
        "mu_mae": None,
        "cells_known": int(np.isfinite(est).sum()),
        "cells_assumed": int((assumed & np.isfinite(est)).sum()),
        "rmse_defs": RMSE_DEFS,
    }
    a_ok = np.isfinite(alpha)
    if a_ok.any():
        metrics["slope_mae_deg"] = float(np.degrees(np.abs(alpha - gt.alpha)[a_ok]).mean())
    m_ok = np.isfinite(mu)
    if m_ok.any():
        metrics["mu_mae"] = float(np.abs(mu - gt.mu)[m_ok].mean())
    layers = {
        "est": est,
        "gt": gt.trav,
        "gt_physical": phys,
        "alpha": alpha,
        "gt_alpha": gt.alpha,
        "mu": mu,
        "gt_mu": gt.mu,
    }
    return metrics, layers


def write_truths(out: Path, layers: dict[str, npt.NDArray[np.float64]]) -> list[str]:
    """Both truths of :func:`score_maps`'s layers as ``.npy`` in ``out``; the names written.

    ``ground_truth.npy``: the physical truth (-1 where unknown);
    ``ground_truth_paper.npy``: the paper's. O_trav 0..100, rows along world +y.
    """
    phys = np.where(np.isfinite(layers["gt_physical"]), layers["gt_physical"], -1.0)
    np.save(out / "ground_truth.npy", phys)
    np.save(out / "ground_truth_paper.npy", layers["gt"])
    return ["ground_truth.npy", "ground_truth_paper.npy"]
