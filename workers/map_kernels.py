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
def _step_candidates(z, zmin, zmax, alpha, i0, j0, h, w, limit, need, cells):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel
    """The cells of the (h, w) block at (i0, j0) where step_lethal's rule can say yes.

    Both of its tests subtract a non-negative rise (the tangent of a slope in
    [0, pi/2) times a length) from a height difference; where the difference is
    at most the limit (or NaN) the test fails whatever the tangent, since
    subtracting a non-negative number never rounds upwards. So only a cell whose
    own range exceeds the limit, or with an edge whose height difference does,
    can be a step; and a cell whose slope is outside [0, 1.5] rad (its tangent
    could be negative) is taken as a candidate too. need (h, w) bool, zeroed:
    set True at those; cells (h w, 2): their (row, column) in the block, in
    row-major order. Returns how many.
    """
    for a in range(h):
        for b in range(w):
            i = i0 + a
            j = j0 + b
            rng = np.float64(zmax[i, j] - zmin[i, j])
            al = alpha[i, j]
            v = rng > limit or (not (al >= 0.0 and al <= 1.5) and not math.isnan(al))
            if b + 1 < w and _dz(z, i, j, i, j + 1) > limit:
                need[a, b + 1] = True
                v = True
            if a + 1 < h and _dz(z, i, j, i + 1, j) > limit:
                need[a + 1, b] = True
                v = True
            if v:
                need[a, b] = True
    k = 0
    for a in range(h):
        for b in range(w):
            if need[a, b]:
                cells[k, 0] = a
                cells[k, 1] = b
                k += 1
    return k


@njit(cache=True, nogil=True)
def _step_at(z, zmin, zmax, tan_a, i0, j0, cells, k, c_in, res, limit, out):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel
    """step_lethal's two tests, term for term, at the k candidate cells only (out is
    False elsewhere, zeroed by the caller); tan_a (h, w) holds their tangents (an
    edge over the limit makes both of its cells candidates, so both are there)."""
    h, w = out.shape
    for q in range(k):
        a = cells[q, 0]
        b = cells[q, 1]
        i = i0 + a
        j = j0 + b
        # zmax - zmin in float32, then widened (numpy's order)
        rng = np.float64(zmax[i, j] - zmin[i, j])
        hit = (rng - c_in * tan_a[a, b]) > limit
        t = tan_a[a, b]
        # each of the four edges, as np.maximum of the two tangents
        if a > 0:
            u = tan_a[a - 1, b]
            hit = hit or (_dz(z, i - 1, j, i, j) - res * (u if u >= t else t)) > limit
        if a + 1 < h:
            u = tan_a[a + 1, b]
            hit = hit or (_dz(z, i, j, i + 1, j) - res * (t if t >= u else u)) > limit
        if b > 0:
            u = tan_a[a, b - 1]
            hit = hit or (_dz(z, i, j - 1, i, j) - res * (u if u >= t else t)) > limit
        if b + 1 < w:
            u = tan_a[a, b + 1]
            hit = hit or (_dz(z, i, j, i, j + 1) - res * (t if t >= u else u)) > limit
        out[a, b] = hit


def step_lethal_fast(
    L: dict[str, npt.NDArray[Any]], w: Window, res: float, limit_m: float
) -> npt.NDArray[np.bool_]:
    """:func:`workers.terrain_map.step_lethal` in one compiled pass (same cells, same
    arithmetic): the (h, w) cells of window ``w`` whose surface steps by more than
    ``limit_m`` (m) inside the cell or across an edge, beyond their slope's rise.

    The tangents are numpy's (``np.tan``), as in the reference, so a cell on the
    threshold falls the same side of it. Both tests run only at the cells where
    they can pass (``_step_candidates``: a height difference over the limit), a
    few in a thousand on a drive, so the rule costs one pass over the heights.
    """
    zmean, zmin, zmax, alpha = L["zmean"], L["zmin"], L["zmax"], L["alpha"]
    h, wd = zmean.shape
    i0, i1, j0, j1 = max(w.i0 - 1, 0), min(w.i1 + 1, h), max(w.j0 - 1, 0), min(w.j1 + 1, wd)
    bh, bw = i1 - i0, j1 - j0
    need = np.zeros((bh, bw), dtype=np.bool_)
    cells = np.empty((bh * bw, 2), dtype=np.int64)  # pages touched only for candidates
    k = _step_candidates(zmean, zmin, zmax, alpha, i0, j0, bh, bw, float(limit_m), need, cells)
    out = np.zeros((bh, bw), dtype=np.bool_)
    if k:
        # numpy's tangent (~20 ns a cell: the rule's main cost when taken everywhere)
        # at the candidates; elsewhere 0 stands in and is never read for a decision.
        ca, cb = cells[:k, 0], cells[:k, 1]
        tan_a = np.zeros((bh, bw))
        a = alpha[i0:i1, j0:j1][ca, cb].astype(np.float64)
        tan_a[ca, cb] = np.tan(np.nan_to_num(a, nan=0.0))
        # The rule's tolerance for the cell's own slope: res * sqrt(2), a Python
        # float first, as step_lethal multiplies it.
        c_in = res * math.sqrt(2.0)
        _step_at(zmean, zmin, zmax, tan_a, i0, j0, cells, k, float(c_in), float(res),
                 float(limit_m), out)  # fmt: skip
    inside: npt.NDArray[np.bool_] = out[w.i0 - i0 : w.i1 - i0, w.j0 - j0 : w.j1 - j0]
    return inside
