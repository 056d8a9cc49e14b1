"""One-pass kernels for the per-scan bookkeeping of :class:`workers.terrain_map.TerrainMap`.

After the geometry kernels, a scan still paid for whole-window numpy
expressions, each a few temporaries over the ~20k cells the scan refits:
the mean height ``zmean = m_z / n`` (a ``where`` over a strided view of the
moments), the slope stamp of the fitted cells, and the step rule of
:func:`workers.terrain_map.step_lethal` (eight temporaries and two
``np.delete``). Together ~1.5 ms of the ~9 ms a 128 x 1024 scan took to map
(``travmap bench bag``). These do the same arithmetic, in the same order and
precision, in one compiled pass each, so the layers come out bit for bit the
same (tests/test_map_kernels.py checks that against the numpy expressions).

Units as in the map: metres, radians, seconds; cells of the map's grid.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt
from numba import njit

from workers.grid import Window

__all__ = ["finish_refit", "finish_refits", "rows_without", "step_lethal_fast"]


@njit(cache=True, nogil=True)
def _finish_refit(moments, alpha, zmean, slope_t, i0, j0, stamp):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel
    h, w = alpha.shape
    for a in range(h):
        for b in range(w):
            n = moments[i0 + a, j0 + b, 0]
            # float64 quotient rounded once to float32, as numpy's assignment does
            zmean[i0 + a, j0 + b] = np.float32(moments[i0 + a, j0 + b, 3] / n) if n > 0 else np.nan
            # A cell the refit left without a slope has no slope stamp either.
            slope_t[i0 + a, j0 + b] = stamp if math.isfinite(alpha[a, b]) else np.nan


def finish_refit(
    moments: npt.NDArray[np.float64],
    alpha: npt.NDArray[np.float32],
    zmean: npt.NDArray[np.float32],
    slope_t: npt.NDArray[np.float64],
    window: Window,
    *,
    stamp_s: float,
) -> None:
    """Over ``window``: ``zmean = m_z / n`` (m; NaN where a cell has no points) and
    ``slope_t = stamp_s`` (s) where the fit gave a slope (``alpha``, the window's own
    (h, w) array, finite), NaN where it gave none: the stamp says when the cell's
    slope was fitted, and a cell whose refit lost its slope has none to date (before
    the deferred fits it kept the stamp of its last slope; only ``explain``'s age
    reads it). In place, on the map's layers (moments (H, W, 10))."""
    if alpha.shape != window.shape:
        msg = f"alpha must have the window's shape {window.shape}, got {alpha.shape}"
        raise ValueError(msg)
    if window.empty:
        return
    _finish_refit(moments, alpha, zmean, slope_t, window.i0, window.j0, float(stamp_s))


@njit(cache=True, nogil=True)
def _finish_refits(moments, alpha, zmean, slope_t, i0, j0, wins, stamps):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel
    h, w = alpha.shape
    for a in range(h):
        for b in range(w):
            n = moments[i0 + a, j0 + b, 0]
            zmean[i0 + a, j0 + b] = np.float32(moments[i0 + a, j0 + b, 3] / n) if n > 0 else np.nan
    # In scan order, so a cell keeps the stamp of the last scan whose window held it.
    for q in range(wins.shape[0]):
        for i in range(wins[q, 0], wins[q, 1]):
            for j in range(wins[q, 2], wins[q, 3]):
                slope_t[i, j] = stamps[q] if math.isfinite(alpha[i - i0, j - j0]) else np.nan


def finish_refits(  # noqa: PLR0917 - finish_refit's layers, then the scans
    moments: npt.NDArray[np.float64],
    alpha: npt.NDArray[np.float32],
    zmean: npt.NDArray[np.float32],
    slope_t: npt.NDArray[np.float64],
    window: Window,
    scans: list[tuple[Window, float]],
) -> None:
    """:func:`finish_refit` of several scans' refits done as one fit over ``window``
    (their union): ``zmean = m_z / n`` (m) over ``window``, and ``slope_t`` (s) of
    each cell in a scan's window set to the stamp of the last of ``scans`` (window,
    stamp_s; in scan order, each inside ``window``) whose window holds it, NaN if
    the fit left it no slope: as one :func:`finish_refit` per scan would have left
    it, since a cell's last fit is the one of the last window that holds it. Cells
    of ``window`` outside every scan's window keep their stamp: their
    neighbourhoods did not change, so neither did their fit
    (:class:`workers.terrain_map.TerrainMap`'s deferred fits).
    """
    if alpha.shape != window.shape:
        msg = f"alpha must have the window's shape {window.shape}, got {alpha.shape}"
        raise ValueError(msg)
    if window.empty:
        return
    wins = np.array([(w.i0, w.i1, w.j0, w.j1) for w, _ in scans], dtype=np.int64).reshape(-1, 4)
    if len(wins) and (
        (wins[:, 0] < window.i0).any() or (wins[:, 1] > window.i1).any()
        or (wins[:, 2] < window.j0).any() or (wins[:, 3] > window.j1).any()
    ):  # fmt: skip
        msg = f"every scan's window must lie inside {window}"
        raise ValueError(msg)
    stamps = np.array([s for _, s in scans], dtype=np.float64)
    _finish_refits(moments, alpha, zmean, slope_t, window.i0, window.j0, wins, stamps)


@njit(cache=True, nogil=True)
def _rows_without(points, mask, out):  # type: ignore[no-untyped-def]  # numba kernel
    k = 0
    for p in range(points.shape[0]):
        if not mask[p]:
            out[k, 0] = points[p, 0]
            out[k, 1] = points[p, 1]
            out[k, 2] = points[p, 2]
            k += 1
    return k


def rows_without(
    points: npt.NDArray[np.float64], mask: npt.NDArray[np.bool_]
) -> npt.NDArray[np.float64]:
    """``points[~mask]`` of an (N, 3) float64 cloud, in order: one compiled pass
    (numpy's boolean index of a 2-D array took ~3 ms for 131k points, this ~0.3)."""
    if points.ndim != 2 or points.shape[1] != 3 or points.dtype != np.float64:
        msg = f"points must be an (N, 3) float64 array, got {points.shape} {points.dtype}"
        raise ValueError(msg)
    if mask.shape != (points.shape[0],) or mask.dtype != np.bool_:
        msg = f"mask must be a bool array of shape ({len(points)},), got {mask.shape} {mask.dtype}"
        raise ValueError(msg)
    out = np.empty((points.shape[0] - int(np.count_nonzero(mask)), 3))
    _rows_without(points, mask, out)
    return out


@njit(cache=True, nogil=True, inline="always")
def _dz(z, i, j, k, m):  # type: ignore[no-untyped-def]  # numba helper
    """|z[k, m] - z[i, j]| in float64 (step_lethal's np.diff of the widened heights)."""
    return abs(np.float64(z[k, m]) - np.float64(z[i, j]))


@njit(cache=True, nogil=True)
def _step_box(z, zmin, zmax, alpha, i0, j0, h, w, limit):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel
    """The bounding box, in the (h, w) block at (i0, j0), of the cells where
    step_lethal's rule can say yes: (r0, r1, c0, c1), half-open; r0 >= r1 if none.

    Both of its tests subtract a non-negative rise (the tangent of a slope in
    [0, pi/2) times a length) from a height difference; where the difference is
    at most the limit (or NaN) the test fails whatever the tangent, since
    subtracting a non-negative number never rounds upwards. So only a cell whose
    own range exceeds the limit, or an edge's two cells where their height
    difference does, can be a step; a cell whose slope is outside [0, 1.5] rad
    (its tangent could be negative; the rule takes the least slope of a 3 x 3
    neighbourhood) brings its 3 x 3 neighbourhood in too. One pass, no stores:
    a few in a thousand cells are candidates on a drive.
    """
    r0, r1, c0, c1 = h, 0, w, 0
    for a in range(h):
        i = i0 + a
        for b in range(w):
            j = j0 + b
            # the tests without short circuits (a branch per cell only where one
            # passes, rarely: 0.33 ms a 200 x 150 block with them, 0.17 without)
            inside = np.float64(zmax[i, j] - zmin[i, j]) > limit
            right = b + 1 < w and _dz(z, i, j, i, j + 1) > limit
            down = a + 1 < h and _dz(z, i, j, i + 1, j) > limit
            al = alpha[i, j]
            odd = (al < 0.0) | (al > 1.5)  # NaN: neither
            if inside | right | down | odd:
                lo_a, hi_a, lo_b, hi_b = a, a + 1 + down, b, b + 1 + right
                if odd:
                    lo_a, hi_a = max(a - 1, 0), min(a + 2, h)
                    lo_b, hi_b = max(b - 1, 0), min(b + 2, w)
                r0 = min(r0, lo_a)
                r1 = max(r1, hi_a)
                c0 = min(c0, lo_b)
                c1 = max(c1, hi_b)
    return r0, r1, c0, c1


def step_lethal_fast(
    L: dict[str, npt.NDArray[Any]], w: Window, res: float, limit_m: float
) -> npt.NDArray[np.bool_]:
    """:func:`workers.terrain_map.step_lethal` where it can say yes, and False elsewhere
    without asking it: the (h, w) cells of window ``w`` whose surface steps by more
    than ``limit_m`` (m) beyond what the slope nearby explains.

    One compiled pass finds the cells where the rule can pass (``_step_box``:
    a height difference over the limit, or a slope whose tangent could be negative
    nearby), a few in a thousand on a drive; the rule itself (numpy, the reference)
    then runs on their bounding window only. The rule reads two rings of cells
    around any window it is given, so its answer there is the one it gives for all
    of ``w``: the same cells, bit for bit, whatever the rule (tests/test_map_kernels.py).
    """
    from workers.terrain_map import step_lethal  # the rule lives with the map

    zmean, zmin, zmax, alpha = L["zmean"], L["zmin"], L["zmax"], L["alpha"]
    h, wd = zmean.shape
    i0, i1, j0, j1 = max(w.i0 - 1, 0), min(w.i1 + 1, h), max(w.j0 - 1, 0), min(w.j1 + 1, wd)
    r0, r1, c0, c1 = _step_box(zmean, zmin, zmax, alpha, i0, j0, i1 - i0, j1 - j0, float(limit_m))
    out = np.zeros(w.shape, dtype=np.bool_)
    # the box in map cells, cut to w (the ring around w only brings its edges in)
    a0, a1 = max(i0 + r0, w.i0), min(i0 + r1, w.i1)
    b0, b1 = max(j0 + c0, w.j0), min(j0 + c1, w.j1)
    if a1 > a0 and b1 > b0:  # none: r0 = h > r1 = 0
        out[a0 - w.i0 : a1 - w.i0, b0 - w.j0 : b1 - w.j0] = step_lethal(
            L, Window(a0, a1, b0, b1), res, limit_m
        )
    return out
