"""Traversability from slope and friction (METHOD.md §4, the paper's eqs. 11-15).

A body on an incline of angle ``alpha`` with friction coefficient ``mu``
stays put while the friction force can hold the downhill pull:
``mu m g cos(alpha) >= m g sin(alpha)`` (eqs. 12-14), hence the margin
``T = mu cos(alpha) - sin(alpha)`` (eq. 11) and ``O_trav = 100 (1 - T)``
(eq. 15). The paper leaves the range open; here it is clamped to [0, 100],
so ``T <= 0`` (the body slides) is ``LETHAL`` and ``T >= 1`` is ``FREE``.

Angles in radians, ``alpha`` in ``[0, pi/2]`` (a slope angle, eq. 2).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numba
import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec
from workers.friction import friction_mu
from workers.grid import LETHAL, UNKNOWN, Window

__all__ = [
    "CellExplanation",
    "TravParams",
    "compute_traversability",
    "compute_traversability_reference",
    "explain_cell",
    "to_occupancy_int8",
    "trav_occupancy",
    "traversability_t",
]

FloatArray = npt.NDArray[np.floating[Any]]


@dataclass(frozen=True, kw_only=True, slots=True)
class TravParams:
    """Parameters of the traversability cost.

    mu_max: highest anticipated friction coefficient, as in eq. 7.
    alpha_max_rad: the robot's maximum traversable slope, rad (eq. 3; used
        for the slope occupancy that :func:`explain_cell` reports).
    mu_default: friction assumed for slope cells with no friction data; None
        (the paper) skips such cells. Set it to a conservative value (e.g.
        0.4) to trade accuracy for coverage, never by default.
    mu_default_confidence: the confidence such a cell gets, deliberately low
        so fused and interpolated values lean on measured neighbours.
    step_lethal_m: beyond the paper: a cell whose step (m: the neighbourhood's
        height range beyond the fitted plane's rise, the geometry's ``step``)
        exceeds this is LETHAL whatever its slope and friction, as the robot
        cannot drive up or down it (the physical truth's rule, docs/DESIGN.md
        "Two ground truths"). None (the paper) leaves steps to eq. 11.
    """

    mu_max: float = 1.5
    alpha_max_rad: float = 1.22
    mu_default: float | None = None
    mu_default_confidence: float = 0.1
    step_lethal_m: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.mu_max) and self.mu_max > 0):
            msg = f"TravParams.mu_max must be finite and > 0, got {self.mu_max!r}"
            raise ValueError(msg)
        if not (0 < self.alpha_max_rad <= math.pi / 2):
            msg = f"TravParams.alpha_max_rad must be in (0, pi/2], got {self.alpha_max_rad!r}"
            raise ValueError(msg)
        if self.mu_default is not None and not (0 <= self.mu_default <= self.mu_max):
            msg = (
                f"TravParams.mu_default must be in [0, mu_max={self.mu_max}] or None, "
                f"got {self.mu_default!r}"
            )
            raise ValueError(msg)
        if self.step_lethal_m is not None and not (
            math.isfinite(self.step_lethal_m) and self.step_lethal_m > 0
        ):
            msg = f"TravParams.step_lethal_m must be > 0 m or None, got {self.step_lethal_m!r}"
            raise ValueError(msg)
        if not (0 < self.mu_default_confidence < 1):
            msg = (
                "TravParams.mu_default_confidence must be in (0, 1), "
                f"got {self.mu_default_confidence!r}"
            )
            raise ValueError(msg)


def _as_float(a: npt.ArrayLike) -> FloatArray:
    arr = np.asarray(a)
    if np.issubdtype(arr.dtype, np.floating):
        return arr
    return arr.astype(np.float64)


def traversability_t(mu: npt.ArrayLike, alpha: npt.ArrayLike) -> FloatArray:
    """Eq. 11: ``T = mu cos(alpha) - sin(alpha)``; alpha in rad. NaN in, NaN out."""
    a = _as_float(alpha)
    out: FloatArray = _as_float(mu) * np.cos(a) - np.sin(a)
    return out


def trav_occupancy(mu: npt.ArrayLike, alpha: npt.ArrayLike) -> FloatArray:
    """Eq. 15 clamped: ``clip(100 (1 - T), 0, 100)``; ``T <= 0`` gives 100 (LETHAL).

    NaN in either input gives NaN (unknown).
    """
    out: FloatArray = np.clip(100.0 * (1.0 - traversability_t(mu, alpha)), 0.0, float(LETHAL))
    return out


def to_occupancy_int8(trav: npt.ArrayLike) -> npt.NDArray[np.int8]:
    """A float occupancy layer (NaN unknown) to the published int8 form: -1 or 0..100 rounded.

    Values outside [0, 100] or infinite are a bug upstream (eq. 15 is clamped)
    and raise ``ValueError`` rather than being silently clipped.
    """
    t = _as_float(trav)
    known = ~np.isnan(t)
    if np.any(known & ~((t >= 0) & (t <= LETHAL))):
        bad = t[known & ~((t >= 0) & (t <= LETHAL))]
        msg = f"occupancy values must be in [0, {LETHAL}] or NaN, got e.g. {float(bad[0])!r}"
        raise ValueError(msg)
    out = np.full(t.shape, UNKNOWN, dtype=np.int8)
    out[known] = np.rint(t[known]).astype(np.int8)
    return out


def _check_window(window: Window, shape: tuple[int, ...], name: str) -> None:
    if window.i1 > shape[0] or window.j1 > shape[1]:
        msg = f"window {window} lies outside {name} of shape {shape}"
        raise ValueError(msg)


def compute_traversability(
    alpha: npt.NDArray[np.floating[Any]],
    fric_o: npt.NDArray[np.floating[Any]],
    fric_c: npt.NDArray[np.floating[Any]],
    window: Window,
    params: TravParams = TravParams(),
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """Measured traversability (eqs. 11, 15) and its confidence over ``window``.

    alpha: (H, W) slope, rad, NaN unknown. fric_o: (H, W) O_ftot in [1, 100],
    NaN unknown (eq. 7 inverted for mu). fric_c: (H, W) friction confidence.

    Returns window-shaped float32 ``(trav, trav_c)``. A cell is measured when
    both alpha and friction are known; its confidence is the friction
    confidence (the slope carries none in the paper). With
    ``params.mu_default`` set, slope cells without friction use it, with
    confidence ``params.mu_default_confidence``. Other cells are NaN.
    """
    for name, arr in (("fric_o", fric_o), ("fric_c", fric_c)):
        if arr.shape != alpha.shape:
            msg = f"{name} has shape {arr.shape}, alpha has {alpha.shape}"
            raise ValueError(msg)
    _check_window(window, alpha.shape, "alpha")
    sl = window.slices
    h, w = window.shape
    trav = np.empty((h, w), np.float32)
    conf = np.empty((h, w), np.float32)
    # One compiled pass instead of ~10 whole-window numpy temporaries (2.5 ms
    # -> ~0.3 ms on 400 x 400); compute_traversability_reference is the spec.
    _trav_kernel(
        alpha[sl], fric_o[sl], fric_c[sl], float(params.mu_max),
        params.mu_default is not None,
        0.0 if params.mu_default is None else float(params.mu_default),
        float(params.mu_default_confidence), trav, conf,
    )  # fmt: skip
    return trav, conf


@numba.njit(cache=True, nogil=True)
def _trav_kernel(a, fo, fc, mu_max, has_default, mu_default, default_conf, trav, conf):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            al = float(a[i, j])
            o = float(fo[i, j])
            c = float(fc[i, j])
            if math.isnan(o):
                if not has_default:
                    trav[i, j] = np.nan
                    conf[i, j] = np.nan
                    continue
                mu = mu_default
                c = default_conf
            else:
                mu = (min(max(o, 1.0), 100.0) - 1.0) / 99.0 * mu_max  # eq. 7 inverted
            if math.isnan(al):
                trav[i, j] = np.nan
                conf[i, j] = np.nan
                continue
            t = mu * math.cos(al) - math.sin(al)  # eq. 11
            trav[i, j] = min(max(100.0 * (1.0 - t), 0.0), 100.0)  # eq. 15, clamped
            conf[i, j] = c


def compute_traversability_reference(
    alpha: npt.NDArray[np.floating[Any]],
    fric_o: npt.NDArray[np.floating[Any]],
    fric_c: npt.NDArray[np.floating[Any]],
    window: Window,
    params: TravParams = TravParams(),
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """Slow, obvious :func:`compute_traversability`: a Python loop over cells, float64 math."""
    _check_window(window, alpha.shape, "alpha")
    trav = np.full(window.shape, np.nan, dtype=np.float32)
    conf = np.full(window.shape, np.nan, dtype=np.float32)
    for wi in range(window.shape[0]):
        for wj in range(window.shape[1]):
            i, j = window.i0 + wi, window.j0 + wj
            a = float(alpha[i, j])
            o = float(fric_o[i, j])
            if math.isnan(a):
                continue
            if not math.isnan(o):
                mu = (min(max(o, 1.0), 100.0) - 1.0) / 99.0 * params.mu_max
                c = float(fric_c[i, j])
            elif params.mu_default is not None:
                mu, c = params.mu_default, params.mu_default_confidence
            else:
                continue
            t = mu * math.cos(a) - math.sin(a)
            trav[wi, wj] = min(max(100.0 * (1.0 - t), 0.0), 100.0)
            conf[wi, wj] = c
    return trav, conf


# ---------------------------------------------------------------- explanations

Source = Literal["measured", "assumed", "interpolated", "unknown"]


@dataclass(frozen=True, kw_only=True, slots=True)
class CellExplanation:
    """Why a cell has the cost it has. None marks a quantity the cell does not know.

    i, j: cell. x, y: its centre, metres, world frame. alpha_deg: slope,
    degrees. mu: friction coefficient (eq. 7 inverted). material: canonical
    name. confidence: of the traversability value. age_s: seconds since the
    cell's inputs were last updated (the newer of slope and friction).
    source: measured, assumed (slope measured, friction not: the cost uses
    ``mu_assumed``), interpolated (eqs. 16-18) or unknown. o_trav, o_slope
    (eq. 3), o_friction (eq. 7): occupancies in [0, 100]. mu_assumed: the
    friction assumed for an ``assumed`` cell, else None.
    """

    i: int
    j: int
    x: float
    y: float
    alpha_deg: float | None
    mu: float | None
    material: str | None
    confidence: float | None
    age_s: float | None
    source: Source
    o_trav: float | None
    o_slope: float | None
    o_friction: float | None
    mu_assumed: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: plain floats, ints, strings and None."""
        return asdict(self)


def _cell(layers: Mapping[str, npt.NDArray[Any]], name: str, i: int, j: int) -> float | None:
    arr = layers.get(name)
    if arr is None:
        return None
    v = float(arr[i, j])
    return None if math.isnan(v) else v


def explain_cell(  # noqa: PLR0917 - the positional contract of docs/DESIGN.md
    layers: Mapping[str, npt.NDArray[Any]],
    spec: GridSpec,
    x: float,
    y: float,
    now_s: float,
    material_names: Mapping[int, str],
    *,
    params: TravParams = TravParams(),
) -> CellExplanation:
    """Explain the cell containing world point (x, y), metres, at time ``now_s``, s.

    layers: the map's layers by name (docs/DESIGN.md); any of ``alpha``,
    ``fric_o``, ``material``, ``trav``, ``trav_c``, ``interp``, ``assumed``,
    ``slope_t``, ``fric_t`` may be missing, and then reads as unknown. Every present layer
    must have ``spec.shape``. material_names: canonical id -> name.
    Raises ``ValueError`` for a point outside the grid.
    """
    if not (math.isfinite(x) and math.isfinite(y)):
        msg = f"cell query must be finite, got x={x!r}, y={y!r}"
        raise ValueError(msg)
    for name, arr in layers.items():
        if arr.shape[:2] != spec.shape:
            msg = f"layer {name!r} has shape {arr.shape}, the grid is {spec.shape}"
            raise ValueError(msg)
    ii, jj = spec.world_to_cell(np.array([x, y]))
    i, j = int(ii), int(jj)
    if not bool(spec.contains(i, j)):
        msg = f"point ({x}, {y}) lies outside the grid ({spec.size_m[0]} x {spec.size_m[1]} m)"
        raise ValueError(msg)
    cx, cy = spec.cell_center(i, j)

    alpha = _cell(layers, "alpha", i, j)
    o_fric = _cell(layers, "fric_o", i, j)
    o_trav = _cell(layers, "trav", i, j)
    interp = layers.get("interp")
    assumed = layers.get("assumed")
    if o_trav is None:
        source: Source = "unknown"
    elif interp is not None and bool(interp[i, j]):
        source = "interpolated"
    elif assumed is not None and bool(assumed[i, j]):
        source = "assumed"
    else:
        source = "measured"
    mat = layers.get("material")
    mat_id = int(mat[i, j]) if mat is not None else -1
    stamps = (_cell(layers, "slope_t", i, j), _cell(layers, "fric_t", i, j))
    times = [t for t in stamps if t is not None]
    return CellExplanation(
        i=i,
        j=j,
        x=float(cx),
        y=float(cy),
        alpha_deg=None if alpha is None else math.degrees(alpha),
        mu=None if o_fric is None else float(friction_mu(o_fric, params.mu_max)),
        material=material_names.get(mat_id) if mat_id >= 0 else None,
        confidence=_cell(layers, "trav_c", i, j) if o_trav is not None else None,
        age_s=now_s - max(times) if times else None,
        source=source,
        o_trav=o_trav,
        # Eq. 3, the slope cost alone, clamped like eq. 15.
        o_slope=None if alpha is None else min(100.0 * alpha / params.alpha_max_rad, 100.0),
        o_friction=o_fric,
        mu_assumed=params.mu_default if source == "assumed" else None,
    )
