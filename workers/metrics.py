"""Map quality against ground truth (METHOD.md §7, the paper's eq. 19).

All layers are float occupancy grids with NaN for unknown.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["coverage_pct", "mae", "rmse"]


def _overlap(
    est: npt.ArrayLike, gt: npt.ArrayLike, mask: npt.ArrayLike | None
) -> npt.NDArray[np.float64]:
    """``est - gt`` over the cells known (non-NaN) in both and inside ``mask``."""
    e = np.asarray(est, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    if e.shape != g.shape:
        msg = f"est has shape {e.shape}, gt has {g.shape}"
        raise ValueError(msg)
    both = ~np.isnan(e) & ~np.isnan(g)
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != e.shape or m.dtype != np.bool_:
            msg = f"mask must be a bool array of shape {e.shape}, got {m.dtype} {m.shape}"
            raise ValueError(msg)
        both &= m
    if not both.any():
        msg = "no cell known in both est and gt (within mask)"
        raise ValueError(msg)
    diff: npt.NDArray[np.float64] = e[both] - g[both]
    if not np.all(np.isfinite(diff)):
        msg = "est or gt has infinite values"
        raise ValueError(msg)
    return diff


def rmse(est: npt.ArrayLike, gt: npt.ArrayLike, mask: npt.ArrayLike | None = None) -> float:
    """Eq. 19: ``sqrt(mean((est - gt)^2))`` over cells known in both (and in ``mask``).

    Raises ``ValueError`` when shapes differ or no cell is known in both: an
    empty comparison has no error, and NaN would be silently averaged away
    across runs.
    """
    d = _overlap(est, gt, mask)
    return math.sqrt(float(np.mean(d * d)))


def mae(est: npt.ArrayLike, gt: npt.ArrayLike, mask: npt.ArrayLike | None = None) -> float:
    """Mean absolute error over cells known in both (and in ``mask``); errors as :func:`rmse`."""
    return float(np.mean(np.abs(_overlap(est, gt, mask))))


def coverage_pct(est: npt.ArrayLike, aoi: npt.ArrayLike) -> float:
    """Percent of the area of interest's cells that ``est`` knows: ``100 known / |aoi|``.

    aoi: bool mask of the area (the paper: ramp cells of the ground truth).
    Raises ``ValueError`` on a shape mismatch or an empty area.
    """
    e = np.asarray(est)
    a: npt.NDArray[Any] = np.asarray(aoi)
    if e.shape != a.shape:
        msg = f"est has shape {e.shape}, aoi has {a.shape}"
        raise ValueError(msg)
    if a.dtype != np.bool_:
        msg = f"aoi must be a bool mask, got dtype {a.dtype}"
        raise ValueError(msg)
    n = int(a.sum())
    if n == 0:
        msg = "the area of interest has no cells"
        raise ValueError(msg)
    known = ~np.isnan(e.astype(np.float64, copy=False)) & a
    return 100.0 * int(known.sum()) / n
