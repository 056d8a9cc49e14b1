"""Filling unknown traversability cells from measured neighbours (METHOD.md §5, eqs. 16-18).

For an unknown cell with at least one measured cell in the
``(2 radius + 1)^2`` window around it (paper: 5x5):

* eq. 16: ``O = sum(C_i d_i O_i) / sum(C_i d_i)``;
* eq. 17: ``d_i = 2`` at Chebyshev distance 1, ``1`` farther out;
* eq. 18: the confidence folds Bayes' rule over the contributors,
  ``c <- c c_i / (c c_i + (1 - c)(1 - c_i))``, from the first ``c_i``.

Eq. 18 multiplies odds, ``c/(1-c) = prod c_i/(1-c_i)``, so the fold's order
does not matter (the reference folds in row-major order over the window; the
fast path sums log-odds; tests check they agree). Contributor confidences are
clamped to ``[eps, 1 - eps]`` first and the result last; clamping only at the
ends keeps the fold order-free.

Only measured cells contribute: an interpolated value never feeds another
(no chaining), and a measured cell is never overwritten.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numba
import numpy as np
import numpy.typing as npt

from workers.grid import Window

__all__ = ["InterpResult", "fold_confidence", "interpolate", "interpolate_reference"]


@dataclass(frozen=True, slots=True)
class InterpResult:
    """The traversability of ``window`` after interpolation; arrays have ``window.shape``.

    values: O_trav (float32): measured cells keep their value, filled cells
        get eq. 16, the rest are NaN. confidence: float32 likewise (eq. 18
        for filled cells). interp_mask: True where a cell was filled.

    A measured cell changes the cells up to ``radius`` away: callers that
    redraw only a changed window should grow it by ``radius`` first.
    """

    window: Window
    values: npt.NDArray[np.float32]
    confidence: npt.NDArray[np.float32]
    interp_mask: npt.NDArray[np.bool_]


def _check(  # noqa: PLR0917 - private, called twice
    trav: npt.NDArray[np.floating[Any]],
    conf: npt.NDArray[np.floating[Any]],
    measured: npt.NDArray[np.bool_],
    window: Window,
    radius: int,
    conf_eps: float,
) -> Window:
    if trav.ndim != 2 or conf.shape != trav.shape or measured.shape != trav.shape:
        msg = (
            f"trav {trav.shape}, conf {conf.shape} and measured {measured.shape} "
            "must be the same 2-D shape"
        )
        raise ValueError(msg)
    if measured.dtype != np.bool_:
        msg = f"measured must be a bool mask, got dtype {measured.dtype}"
        raise ValueError(msg)
    if isinstance(radius, bool) or not isinstance(radius, int) or radius < 1:
        msg = f"radius must be an integer >= 1, got {radius!r}"
        raise ValueError(msg)
    if not (0 < conf_eps < 0.5):
        msg = f"conf_eps must be in (0, 0.5), got {conf_eps!r}"
        raise ValueError(msg)
    if window.i1 > trav.shape[0] or window.j1 > trav.shape[1]:
        msg = f"window {window} lies outside the layers of shape {trav.shape}"
        raise ValueError(msg)
    grown = window.grow(radius, trav.shape)
    sl = grown.slices
    m = measured[sl]
    # Elementwise, not a gather: this runs on every redraw.
    t, c = trav[sl], conf[sl]
    bad = ~((t >= 0) & (t <= 100))  # NaN fails too
    bad |= ~((c >= 0) & (c <= 1))
    bad &= m
    if bad.any():
        msg = "a measured cell has trav outside [0, 100] or conf outside [0, 1] (or NaN)"
        raise ValueError(msg)
    return grown


def _correlate(
    a: npt.NDArray[np.float32], kernel: npt.NDArray[np.float32]
) -> npt.NDArray[np.float32]:
    """``out[i, j] = sum_k a[i + k] kernel[k]`` over a centred kernel, zeros outside ``a``."""
    out = cv2.filter2D(
        np.ascontiguousarray(a, dtype=np.float32), -1, kernel, borderType=cv2.BORDER_CONSTANT
    )
    return np.asarray(out, dtype=np.float32)


def _box_sum(a: npt.NDArray[np.float32], n: int) -> npt.NDArray[np.float32]:
    """Unnormalised n x n box sum, zeros outside ``a`` (``_correlate`` with ones, faster)."""
    out = cv2.boxFilter(
        np.ascontiguousarray(a, dtype=np.float32),
        -1,
        (n, n),
        normalize=False,
        borderType=cv2.BORDER_CONSTANT,
    )
    return np.asarray(out, dtype=np.float32)


def interpolate(
    trav: npt.NDArray[np.floating[Any]],
    conf: npt.NDArray[np.floating[Any]],
    measured: npt.NDArray[np.bool_],
    window: Window,
    *,
    radius: int = 2,
    conf_eps: float = 0.02,
) -> InterpResult:
    """Eqs. 16-18 over ``window`` of (H, W) layers.

    trav: O_trav in [0, 100] (values of unmeasured cells are ignored).
    conf: its confidence in [0, 1]. measured: True where trav is measured.

    Vectorised: every sum of eqs. 16-18 is one 2-D correlation of a
    per-cell quantity with the eq. 17 kernel over the window grown by
    ``radius``, so the cost is proportional to the window.
    """
    grown = _check(trav, conf, measured, window, radius, conf_eps)
    if window.empty:
        z = np.zeros(window.shape, np.float32)
        return InterpResult(window, z, z.copy(), np.zeros(window.shape, bool))
    r = radius
    sl = grown.slices
    m = measured[sl]
    # Per-cell terms of eqs. 16-18 in one compiled pass (the numpy version
    # took ~10 whole-window temporaries, and masked writes are slow on
    # scattered masks): C_i O_i, C_i and logit(C_i), zero where unmeasured.
    gh, gw = grown.shape
    cwo = np.empty((gh, gw), np.float32)
    cw = np.empty((gh, gw), np.float32)
    logit = np.empty((gh, gw), np.float32)
    _terms(trav[sl], conf[sl], m, float(conf_eps), cwo, cw, logit)
    # Eq. 17 as a kernel: 1 out to Chebyshev distance r, 2 on the inner ring
    # (the centre's weight is moot: a filled cell is never measured). Zero
    # padding stands for "no measured cell" beyond the map's edge; cells of
    # the grown margin see a truncated neighbourhood, but only the window is
    # kept. filter2D (correlation; the kernel is symmetric) is ~5x faster
    # here than the same sums as shifted-slice additions.
    n = 2 * r + 1
    k17 = np.ones((n, n), dtype=np.float32)
    k17[r - 1 : r + 2, r - 1 : r + 2] = 2.0
    num = _correlate(cwo, k17)
    den = _correlate(cw, k17)
    logodds = _box_sum(logit, n)
    inner = (
        slice(window.i0 - grown.i0, window.i1 - grown.i0),
        slice(window.j0 - grown.j0, window.j1 - grown.j0),
    )
    num, den, logodds = num[inner], den[inner], logodds[inner]

    own = measured[window.slices]
    h, w = window.shape
    values = np.empty((h, w), np.float32)
    confidence = np.empty((h, w), np.float32)
    fill = np.empty((h, w), np.bool_)
    lim = math.log((1.0 - conf_eps) / conf_eps)
    _finish(
        np.ascontiguousarray(num), np.ascontiguousarray(den), np.ascontiguousarray(logodds),
        own, trav[window.slices], conf[window.slices], float(conf_eps), lim,
        values, confidence, fill,
    )  # fmt: skip
    return InterpResult(window, values, confidence, fill)


@numba.njit(cache=True, nogil=True)
def _terms(trav, conf, measured, eps, cwo, cw, logit):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel
    # Confidences repeat (geometry only, every measured cell has the assumed mu's):
    # the last one's log-odds are reused, the same value without another log.
    last_c = np.nan
    last_logit = 0.0
    for i in range(trav.shape[0]):
        for j in range(trav.shape[1]):
            if not measured[i, j]:
                cwo[i, j] = 0.0
                cw[i, j] = 0.0
                logit[i, j] = 0.0
                continue
            c = float(conf[i, j])
            c = eps if math.isnan(c) else min(max(c, eps), 1.0 - eps)
            o = float(trav[i, j])
            o = 0.0 if math.isnan(o) else min(max(o, 0.0), 100.0)
            cw[i, j] = c
            cwo[i, j] = c * o
            if c != last_c:
                last_c = c
                last_logit = math.log(c / (1.0 - c))
            logit[i, j] = last_logit


@numba.njit(cache=True, nogil=True)
def _finish(num, den, logodds, own, trav, conf, eps, lim, values, confidence, fill):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel
    for i in range(num.shape[0]):
        for j in range(num.shape[1]):
            if own[i, j]:
                values[i, j] = trav[i, j]
                confidence[i, j] = conf[i, j]
                fill[i, j] = False
                continue
            # One contributor adds at least eps (C_i >= eps, d_i >= 1); half of
            # it separates "some" from "none" whatever the filter's rounding.
            if not den[i, j] > 0.5 * eps:
                values[i, j] = np.nan
                confidence[i, j] = np.nan
                fill[i, j] = False
                continue
            fill[i, j] = True
            # A weighted mean of values in [0, 100] lies in [0, 100]; float32
            # filter sums can overshoot by an ulp, which int8 publishing rejects.
            values[i, j] = min(max(num[i, j] / den[i, j], 0.0), 100.0)
            # Eq. 18 as summed log-odds, clipped where the final clamp acts anyway.
            x = min(max(float(logodds[i, j]), -lim), lim)
            confidence[i, j] = 1.0 / (1.0 + math.exp(-x))


def fold_confidence(confidences: Sequence[float], eps: float = 0.02) -> float:
    """Eq. 18 folded over ``confidences`` in the given order, from the first one.

    Each ``c_i`` is clamped to ``[eps, 1 - eps]`` and so is the result. The
    fold carries ``c`` and ``1 - c`` separately (the same update, normalised
    each step): with ``c`` alone, float64 rounds ``c`` to exactly 1 after a
    dozen confident neighbours and later low ones could no longer pull it
    back, making the result depend on the order.
    """
    if not confidences:
        msg = "fold_confidence needs at least one confidence"
        raise ValueError(msg)
    lo, hi = eps, 1.0 - eps
    first = min(max(confidences[0], lo), hi)
    p, q = first, 1.0 - first  # c and 1 - c
    for c in confidences[1:]:
        c_i = min(max(c, lo), hi)
        yes, no = p * c_i, q * (1.0 - c_i)
        p, q = yes / (yes + no), no / (yes + no)
    return min(max(p, lo), hi)


def interpolate_reference(
    trav: npt.NDArray[np.floating[Any]],
    conf: npt.NDArray[np.floating[Any]],
    measured: npt.NDArray[np.bool_],
    window: Window,
    *,
    radius: int = 2,
    conf_eps: float = 0.02,
) -> InterpResult:
    """Slow, obvious :func:`interpolate`: per-cell loops, float64, eq. 18 folded row-major."""
    _check(trav, conf, measured, window, radius, conf_eps)
    H, W = trav.shape
    values = np.full(window.shape, np.nan, dtype=np.float32)
    confidence = np.full(window.shape, np.nan, dtype=np.float32)
    mask = np.zeros(window.shape, dtype=bool)
    lo, hi = conf_eps, 1.0 - conf_eps
    for i in range(window.i0, window.i1):
        for j in range(window.j0, window.j1):
            wi, wj = i - window.i0, j - window.j0
            if measured[i, j]:
                values[wi, wj] = trav[i, j]
                confidence[wi, wj] = conf[i, j]
                continue
            num = den = 0.0
            contributors: list[float] = []
            for di in range(-radius, radius + 1):
                for dj in range(-radius, radius + 1):
                    ni, nj = i + di, j + dj
                    if (di, dj) == (0, 0) or not (0 <= ni < H and 0 <= nj < W):
                        continue
                    if not measured[ni, nj]:
                        continue
                    c_i = min(max(float(conf[ni, nj]), lo), hi)
                    d_i = 2.0 if max(abs(di), abs(dj)) == 1 else 1.0
                    num += c_i * d_i * float(trav[ni, nj])
                    den += c_i * d_i
                    contributors.append(c_i)
            if contributors:
                values[wi, wj] = num / den
                confidence[wi, wj] = fold_confidence(contributors, conf_eps)
                mask[wi, wj] = True
    return InterpResult(window, values, confidence, mask)
