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

__all__ = ["finish_refit", "step_lethal_fast"]


@njit(cache=True, nogil=True)
def _finish_refit(moments, alpha, zmean, slope_t, i0, j0, stamp):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel
    h, w = alpha.shape
    for a in range(h):
        for b in range(w):
            n = moments[i0 + a, j0 + b, 0]
            # float64 quotient rounded once to float32, as numpy's assignment does
            zmean[i0 + a, j0 + b] = np.float32(moments[i0 + a, j0 + b, 3] / n) if n > 0 else np.nan
            if math.isfinite(alpha[a, b]):
                slope_t[i0 + a, j0 + b] = stamp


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
    (h, w) array, finite). In place, on the map's layers (moments (H, W, 10))."""
    if alpha.shape != window.shape:
        msg = f"alpha must have the window's shape {window.shape}, got {alpha.shape}"
        raise ValueError(msg)
    if window.empty:
        return
    _finish_refit(moments, alpha, zmean, slope_t, window.i0, window.j0, float(stamp_s))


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
