"""Scoring a run's final published maps against the scene's ground truth.

The same metrics as ``travmap demo`` (METHOD.md §7): RMSE (eq. 19) over
every cell known in both the estimate and the ground truth, coverage of the
ramp cells (the paper's area of interest), slope MAE and mu MAE over the
cells each layer knows.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec
from schemas.messages import GridMap
from workers.metrics import coverage_pct, rmse
from workers.sim.ground_truth import GroundTruth

__all__ = ["align", "score_maps"]

F64 = npt.NDArray[np.float64]


def align(grid: GridMap | None, layer: str, spec: GridSpec) -> F64:
    """``layer`` of ``grid`` resampled onto ``spec`` (same lattice), NaN where unknown.

    Occupancy's ``-1`` (unknown) becomes NaN.
    """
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
    gt: GroundTruth,
    trav: GridMap | None,
    slope: GridMap | None,
    friction: GridMap | None,
) -> tuple[dict[str, Any], dict[str, F64]]:
    """Metrics of the final maps, and the aligned layers (for figures).

    Returns ``(metrics, layers)``: metrics ``rmse``, ``rmse_ramps``,
    ``coverage_pct`` (ramp cells known, %), ``coverage_measured_pct`` (ramp
    cells known and not interpolated, %), ``slope_mae_deg``, ``mu_mae``,
    ``cells_known``; a metric without cells to compute it on is None.
    """
    spec = gt.spec
    est = align(trav, "occupancy", spec)
    interp = align(trav, "interpolated", spec)
    alpha = align(slope, "alpha", spec)
    mu = align(friction, "mu", spec)
    ramps = gt.ramp_mask
    both = np.isfinite(est) & np.isfinite(gt.trav)
    m: dict[str, Any] = {
        "rmse": rmse(est, gt.trav) if both.any() else None,
        "rmse_ramps": rmse(est, gt.trav, ramps) if (both & ramps).any() else None,
        "coverage_pct": coverage_pct(est, ramps),
        "coverage_measured_pct": coverage_pct(np.where(interp > 0, np.nan, est), ramps),
        "slope_mae_deg": None,
        "mu_mae": None,
        "cells_known": int(np.isfinite(est).sum()),
    }
    a_ok = np.isfinite(alpha)
    if a_ok.any():
        m["slope_mae_deg"] = float(np.degrees(np.abs(alpha - gt.alpha)[a_ok]).mean())
    m_ok = np.isfinite(mu)
    if m_ok.any():
        m["mu_mae"] = float(np.abs(mu - gt.mu)[m_ok].mean())
    for k, v in list(m.items()):
        if isinstance(v, float) and not math.isfinite(v):
            m[k] = None
    layers = {"est": est, "gt": gt.trav, "alpha": alpha, "mu": mu}
    return m, layers
