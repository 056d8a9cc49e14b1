"""``travmap bench fusion``: traversability and interpolation over a 400x400 grid.

Eqs. 11-18 over the whole grid (:func:`compute_traversability` then
:func:`interpolate`) against the per-cell references, and the redraw of one
40x40 changed window as the service does it (the window grown by the
interpolation radius, since a changed measured cell moves the filled cells
around it). The layers are synthetic but shaped like a map: slope known
almost everywhere the LiDAR reached, friction in blobs where the camera
looked, so about half the cells are measured and interpolation fills the
blob edges.
"""

from __future__ import annotations

import argparse
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from service.cli.bench.common import median_ms
from workers.grid import Window
from workers.interpolation import InterpResult, interpolate, interpolate_reference
from workers.traversability import (
    TravParams,
    compute_traversability,
    compute_traversability_reference,
)

__all__ = ["add_arguments", "run", "synthetic_layers"]

RADIUS = 2


def synthetic_layers(
    n: int, *, seed: int = 0
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """``(alpha, fric_o, fric_c)`` of an n x n map: NaN in smooth blobs, not salt and pepper."""
    rng = np.random.default_rng(seed)

    def blobs(frac: float) -> npt.NDArray[np.bool_]:
        field = cv2.GaussianBlur(rng.standard_normal((n, n)).astype(np.float32), (0, 0), 6.0)
        out: npt.NDArray[np.bool_] = field < np.quantile(field, frac)
        return out

    alpha = rng.uniform(0.0, 0.4, (n, n)).astype(np.float32)
    alpha[~blobs(0.85)] = np.nan
    fric_o = rng.uniform(1.0, 100.0, (n, n)).astype(np.float32)
    fric_o[~blobs(0.55)] = np.nan
    fric_c = rng.uniform(0.02, 0.98, (n, n)).astype(np.float32)
    fric_c[np.isnan(fric_o)] = np.nan
    return alpha, fric_o, fric_c


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--size", type=int, default=400, help="grid cells per side (default 400)")
    parser.add_argument("--window", type=int, default=40, help="changed window side (default 40)")
    parser.add_argument("--repeat", type=int, default=30, help="timed runs of ours (default 30)")
    parser.add_argument(
        "--reference-repeat", type=int, default=3, help="timed runs of the reference (default 3)"
    )
    parser.add_argument("--warmup", type=int, default=2, help="untimed runs first (default 2)")


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Time the fast kernels, the references and a window redraw; the dict is the JSON result."""
    n, wn = args.size, args.window
    if not (1 <= wn <= n):
        msg = f"--window must be in [1, --size={n}], got {wn}"
        raise ValueError(msg)
    alpha, fric_o, fric_c = synthetic_layers(n)
    params = TravParams()
    full = Window.full((n, n))

    def ours() -> InterpResult:
        trav, conf = compute_traversability(alpha, fric_o, fric_c, full, params)
        return interpolate(trav, conf, ~np.isnan(trav), full, radius=RADIUS)

    def reference() -> InterpResult:
        trav, conf = compute_traversability_reference(alpha, fric_o, fric_c, full, params)
        return interpolate_reference(trav, conf, ~np.isnan(trav), full, radius=RADIUS)

    # The service's redraw: the map's layers exist; a changed window (grown
    # by the radius) is recomputed and written back, touching only it.
    layer_t, layer_c = compute_traversability(alpha, fric_o, fric_c, full, params)
    measured = ~np.isnan(layer_t)
    c0 = (n - wn) // 2
    changed = Window(c0, c0 + wn, c0, c0 + wn).grow(RADIUS, (n, n))

    def redraw() -> InterpResult:
        trav, conf = compute_traversability(alpha, fric_o, fric_c, changed, params)
        layer_t[changed.slices] = trav
        layer_c[changed.slices] = conf
        measured[changed.slices] = ~np.isnan(trav)
        return interpolate(layer_t, layer_c, measured, changed, radius=RADIUS)

    ours_ms = median_ms(ours, repeat=args.repeat, warmup=args.warmup)
    ref_ms = median_ms(reference, repeat=args.reference_repeat, warmup=0)
    window_ms = median_ms(redraw, repeat=args.repeat, warmup=args.warmup)

    a, b = ours(), reference()
    agree = bool(
        np.array_equal(a.interp_mask, b.interp_mask)
        and np.allclose(a.values, b.values, atol=1e-3, equal_nan=True)
        and np.allclose(a.confidence, b.confidence, atol=1e-5, equal_nan=True)
    )
    return {
        "cells": n * n,
        "ours_ms_median": round(ours_ms, 3),
        "reference_ms_median": round(ref_ms, 3),
        "window_ms_median": round(window_ms, 3),
        "window_cells": wn * wn,
        "window_cells_recomputed": changed.shape[0] * changed.shape[1],
        "speedup_vs_reference": round(ref_ms / ours_ms, 1),
        "measured_pct": round(100.0 * float(np.mean(~np.isnan(a.values) & ~a.interp_mask)), 1),
        "interpolated_pct": round(100.0 * float(np.mean(a.interp_mask)), 1),
        "agrees_with_reference": agree,
    }
