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


@njit(cache=True, nogil=True)
def _step_needs_tan(z, zmin, zmax, alpha, i0, j0, limit, need):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel
    """need (h, w): the cells whose tangent can decide a test of the step rule.

    Both tests subtract a non-negative rise (a tangent of a slope in [0, pi/2)
    times a length) from a height difference: where the difference is at most
    the limit (or NaN) the test fails whatever the tangent, since subtracting a
    non-negative number never rounds upwards. So a tangent is needed only for a
    cell whose range, or an edge of which, exceeds the limit, and for a cell
    whose slope is outside [0, 1.5] rad (where it could be negative). Returns
    the count.
    """
    h, w = need.shape
    k = 0
    for a in range(h):
        for b in range(w):
            rng = np.float64(zmax[i0 + a, j0 + b] - zmin[i0 + a, j0 + b])
            al = alpha[i0 + a, j0 + b]
            odd = not (al >= 0.0 and al <= 1.5) and not math.isnan(al)
            need[a, b] = rng > limit or odd
    for a in range(h - 1):
        for b in range(w):
            dz = abs(np.float64(z[i0 + a + 1, j0 + b]) - np.float64(z[i0 + a, j0 + b]))
            if dz > limit:
                need[a, b] = True
                need[a + 1, b] = True
    for a in range(h):
        for b in range(w - 1):
            dz = abs(np.float64(z[i0 + a, j0 + b + 1]) - np.float64(z[i0 + a, j0 + b]))
            if dz > limit:
                need[a, b] = True
                need[a, b + 1] = True
    for a in range(h):
        for b in range(w):
            k += 1 if need[a, b] else 0
    return k


@njit(cache=True, nogil=True)
def _step(z, zmin, zmax, tan_a, i0, j0, c_in, res, limit, out):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel
    """out (h, w) over rows i0.., cols j0.. of the layers (the window grown by one,
    clipped); tan_a: its (h, w) tangents. The expressions of step_lethal, term for term."""
    h, w = out.shape
    for a in range(h):
        for b in range(w):
            # zmax - zmin in float32, then widened (numpy's order)
            rng = np.float64(zmax[i0 + a, j0 + b] - zmin[i0 + a, j0 + b])
            out[a, b] = (rng - c_in * tan_a[a, b]) > limit
    for a in range(h - 1):  # edges between rows a and a + 1
        for b in range(w):
            dz = abs(np.float64(z[i0 + a + 1, j0 + b]) - np.float64(z[i0 + a, j0 + b]))
            t0 = tan_a[a, b]
            t1 = tan_a[a + 1, b]
            rise = res * (t0 if t0 >= t1 else t1)
            if (dz - rise) > limit:
                out[a, b] = True
                out[a + 1, b] = True
    for a in range(h):  # edges between columns b and b + 1
        for b in range(w - 1):
            dz = abs(np.float64(z[i0 + a, j0 + b + 1]) - np.float64(z[i0 + a, j0 + b]))
            t0 = tan_a[a, b]
            t1 = tan_a[a, b + 1]
            rise = res * (t0 if t0 >= t1 else t1)
            if (dz - rise) > limit:
                out[a, b] = True
                out[a, b + 1] = True


def step_lethal_fast(
    L: dict[str, npt.NDArray[Any]], w: Window, res: float, limit_m: float
) -> npt.NDArray[np.bool_]:
    """:func:`workers.terrain_map.step_lethal` in one compiled pass (same cells, same
    arithmetic): the (h, w) cells of window ``w`` whose surface steps by more than
    ``limit_m`` (m) inside the cell or across an edge, beyond their slope's rise.

    The tangents are numpy's (``np.tan``), as in the reference, so a cell on the
    threshold falls the same side of it; they are computed only for the cells
    whose tangent can decide a test (``_step_needs_tan``: a step somewhere near).
    """
    zmean, zmin, zmax, alpha = L["zmean"], L["zmin"], L["zmax"], L["alpha"]
    h, wd = zmean.shape
    i0, i1, j0, j1 = max(w.i0 - 1, 0), min(w.i1 + 1, h), max(w.j0 - 1, 0), min(w.j1 + 1, wd)
    need = np.empty((i1 - i0, j1 - j0), dtype=np.bool_)
    k = _step_needs_tan(zmean, zmin, zmax, alpha, i0, j0, float(limit_m), need)
    if 4 * k > need.size:  # steps everywhere: a gather would cost more than it saves
        tan_a = np.tan(np.nan_to_num(alpha[i0:i1, j0:j1].astype(np.float64), nan=0.0))
    else:
        # numpy's tangent (~20 ns a cell, most of the rule's cost) where it can
        # decide a test; elsewhere 0 stands in and decides nothing.
        tan_a = np.zeros((i1 - i0, j1 - j0))
        if k:
            a = alpha[i0:i1, j0:j1][need].astype(np.float64)
            tan_a[need] = np.tan(np.nan_to_num(a, nan=0.0))
    out = np.empty((i1 - i0, j1 - j0), dtype=np.bool_)
    # The tangent's tolerance of eqs. in step_lethal: res * sqrt(2), a Python float first.
    c_in = res * math.sqrt(2.0)
    _step(zmean, zmin, zmax, tan_a, i0, j0, float(c_in), float(res), float(limit_m), out)
    inside: npt.NDArray[np.bool_] = out[w.i0 - i0 : w.i1 - i0, w.j0 - j0 : w.j1 - j0]
    return inside
