"""Scoring a map against the simulated arena's ground truth (eq. 19 and coverage).

One definition of the metrics, used by ``travmap demo`` and ``travmap
experiment``: RMSE over cells whose friction is known (as the paper scores
it), with the assumed-mu cells' error beside it, coverage of the ramp cells
with and without assumed cells, slope and friction errors.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["align", "score_maps"]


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


def score_maps(
    scene: Any, trav: Any, slope: Any, friction: Any
) -> tuple[dict[str, Any], dict[str, npt.NDArray[np.float64]]]:
    """Metrics of the newest grids (GridMap or None each) and the aligned layers."""
    from workers.metrics import coverage_pct, rmse
    from workers.sim.ground_truth import ground_truth

    gt = ground_truth(scene)
    est = align(trav, "occupancy", gt.spec)
    alpha = align(slope, "alpha", gt.spec)
    mu = align(friction, "mu", gt.spec)
    interp = align(trav, "interpolated", gt.spec)
    # Cells costed from slope with the assumed mu (improved mode; absent: none).
    assumed = align(trav, "assumed", gt.spec) > 0
    est_friction = np.where(assumed, np.nan, est)  # only cells whose friction is known
    # RMSE (eq. 19) over cells whose friction is known, as the paper scores it; the
    # assumed cells' error is reported beside it.
    both = np.isfinite(est_friction) & np.isfinite(gt.trav)
    arena = np.isfinite(gt.trav)
    known_all = np.isfinite(est) & arena
    ramps = both & gt.ramp_mask
    metrics: dict[str, Any] = {
        "rmse": rmse(est_friction, gt.trav) if both.any() else None,
        "rmse_ramps": rmse(est_friction, gt.trav, gt.ramp_mask) if ramps.any() else None,
        "rmse_with_assumed": rmse(est, gt.trav) if known_all.any() else None,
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
        "alpha": alpha,
        "gt_alpha": gt.alpha,
        "mu": mu,
        "gt_mu": gt.mu,
    }
    return metrics, layers
