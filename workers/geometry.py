"""LiDAR geometry: per-cell raw moments and a neighbour-fused plane fit (eqs. 1-3).

The slope pipeline of METHOD.md §1, as pure kernels over the map's layers:

1. ``transform_points``: sensor points into the world frame, ``p_w = T_w_l p_l``.
2. ``accumulate_moments``: each point adds to its cell's ten raw moments
   ``MOMENT_FIELDS`` (x, y relative to the cell centre, so world coordinates of
   kilometres keep their centimetres) and to the cell's ``zmin``/``zmax``.
   Scans merge by addition, which is the paper's weighted average made exact;
   a cap on a cell's weight (``max_weight``) lets a changed scene converge.
3. ``fit_slope``: per cell, the moments of the cell and its neighbours are
   fused (shifted into the centre cell's frame and added), the 3x3 covariance
   is formed and its smallest eigenvector, oriented upward, is the normal
   ``n_c``; ``alpha = arccos(n_c . z)`` (eq. 2). No ``eigh`` (METHOD: batched
   it is ~20x slower): the smallest eigenvalue is the smallest root of the
   characteristic cubic, reached by Newton's method from 0 (monotone, a few
   steps), and its eigenvector is a cross product of two rows of ``A - l I``.
   Only the cells of a given window are fitted (``refit_window``: the cells a
   scan touched, grown by the neighbour radius).
4. ``slope_occupancy``: ``O_slope = 100 alpha / alpha_max`` clamped (eq. 3).

Beyond the paper, **step-aware fusion**: a neighbour joins a cell's fit only
if it lies on the centre cell's plane: its mean height, at its centroid, is
within ``tol = max(fusion_max_dz, resolution * tan(fusion_bend_rad))`` of the
plane fitted to the centre cell's own points (z on x, y by least squares).
Without it, the vertical side wall of a ramp (or a kerb) is fused into the
flat cells beside it and smears a large slope onto them. The test is on the
*plane*, not on the mean height, so that on coarse cells a hill's neighbours
(metres above and below the centre) still join; the tolerance grows with the
cell because a neighbour's centroid lies about a cell beyond the centre's, so
a surface that bends by ``fusion_bend_rad`` there is still one surface (a
0.25 m grid keeps 0.2 m; a 5 m survey grid allows 1.8 m). A centre with too
few points of its own for a plane (fewer than 3, or a scan ring's line) takes
the neighbours whose mean height is within ``tol`` of its own, plus those of
the rest that lie on the plane of these; on coarse cells only (where the
tolerance is set by the cell size: sparse survey points), if these form no
plane, on the plane of all neighbours when a robot could drive it (at most
``alpha_max``). On fine cells such a centre is usually a wall's foot, and the
plane of all its neighbours is the wall's.

Each fast kernel (numba, compiled on first call and cached on disk) has a
slow, obviously correct numpy reference beside it (``*_reference``); the tests
run both on the same inputs.

Units: metres and radians; frames as in docs/DESIGN.md (world ``map``, z up).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from numba import njit

from schemas.grid import GridSpec
from workers.grid import Window
from workers.jit import Vectorised

__all__ = [
    "MOMENT_FIELDS",
    "N_MOMENTS",
    "SlopeFit",
    "SlopeParams",
    "accumulate_moments",
    "accumulate_moments_reference",
    "fit_slope",
    "fit_slope_reference",
    "fold_heights",
    "fusion_tolerance",
    "refit_window",
    "sensor_to_world",
    "slope_occupancy",
    "transform_points",
]

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

MOMENT_FIELDS: tuple[str, ...] = ("n", "sx", "sy", "sz", "sxx", "sxy", "sxz", "syy", "syz", "szz")
"""Channels of the ``moments`` layer: count and raw sums of x, y, z and their
products; x, y in metres relative to the cell centre, z in metres (world)."""
N_MOMENTS = len(MOMENT_FIELDS)


@dataclass(frozen=True, kw_only=True, slots=True)
class SlopeParams:
    """Parameters of the slope fit (METHOD.md §1).

    alpha_max_rad: the robot's maximum traversable angle, rad (eq. 3; paper 1.22).
    neighbour_radius: cells fused around each cell, a (2r+1) x (2r+1) square;
        1 (3x3) is the minimum METHOD allows at 0.25 m.
    min_points: points (weight) needed in the fused neighbourhood for a fit.
    max_weight: cap on one cell's point count; above it all ten moments of the
        cell are scaled by ``max_weight / n`` (mean and covariance unchanged,
        old scans' weight bounded so a changed scene converges).
    fusion_max_dz: m; a neighbour joins the fit only if its mean height is
        within ``max(fusion_max_dz, resolution * tan(fusion_bend_rad))`` of the
        centre cell's plane at the neighbour's centroid (step-aware fusion;
        ``math.inf`` turns it off and fuses every neighbour, as the paper would).
    fusion_bend_rad: rad, the bend between neighbouring cells still read as
        one surface; sets the tolerance on coarse cells (see the module doc).
    min_spread_cells: the fused points must spread at least this many cells
        (standard deviation) along their second principal axis. Far from the
        sensor a neighbourhood often holds one scan ring, a line, around which
        any plane fits: such cells stay unknown instead of taking a random slope.
    """

    alpha_max_rad: float = 1.22
    neighbour_radius: int = 1
    min_points: int = 6
    max_weight: float = 500.0
    fusion_max_dz: float = 0.2
    fusion_bend_rad: float = math.radians(20.0)
    min_spread_cells: float = 0.15

    def __post_init__(self) -> None:
        if not (0 < self.alpha_max_rad <= math.pi / 2):
            msg = f"SlopeParams.alpha_max_rad must be in (0, pi/2] rad, got {self.alpha_max_rad!r}"
            raise ValueError(msg)
        if not _is_int(self.neighbour_radius) or self.neighbour_radius < 0:
            msg = f"SlopeParams.neighbour_radius must be an int >= 0, got {self.neighbour_radius!r}"
            raise ValueError(msg)
        if not _is_int(self.min_points) or self.min_points < 3:
            msg = f"SlopeParams.min_points must be an int >= 3, got {self.min_points!r}"
            raise ValueError(msg)
        _check_max_weight(self.max_weight, "SlopeParams.max_weight")
        if not self.fusion_max_dz > 0:  # also rejects NaN; inf is allowed
            msg = f"SlopeParams.fusion_max_dz must be > 0 m, got {self.fusion_max_dz!r}"
            raise ValueError(msg)
        if not (0 <= self.fusion_bend_rad < math.pi / 2):
            msg = f"SlopeParams.fusion_bend_rad must be in [0, pi/2), got {self.fusion_bend_rad!r}"
            raise ValueError(msg)
        if not (math.isfinite(self.min_spread_cells) and self.min_spread_cells >= 0):
            msg = f"SlopeParams.min_spread_cells must be >= 0, got {self.min_spread_cells!r}"
            raise ValueError(msg)


@dataclass(frozen=True, kw_only=True, slots=True)
class SlopeFit:
    """The geometric layers of one window of the grid (arrays of ``window.shape``).

    alpha: rad, float32, slope angle (eq. 2); NaN where unknown (the cell has
        no point of its own, fewer than ``min_points`` in the fused
        neighbourhood, or a degenerate, line-like neighbourhood).
    normal: float32 (h, w, 3), unit plane normal in the world frame, n_z >= 0;
        None when ``fit_slope`` was asked for no normals (the map keeps none).
    step: m, float32: the height range of the neighbourhood (``zmax - zmin``
        over every neighbour with points, fused or not) less the rise the
        fitted plane itself explains across the (2r+1)-cell square. A ramp
        has ~0 (noise); a flat cell beside a 0.5 m wall has ~0.5.
    rough: m, float32: RMS orthogonal residual of the fused points to the
        plane (square root of the smallest covariance eigenvalue).
    """

    window: Window
    alpha: F32
    normal: F32 | None
    step: F32
    rough: F32


# ---------------------------------------------------------------- validation


def _is_int(v: object) -> bool:
    return isinstance(v, int | np.integer) and not isinstance(v, bool)


def _check_max_weight(max_weight: float, name: str) -> None:
    if not (math.isfinite(max_weight) and max_weight > 0):
        msg = f"{name} must be a finite number > 0, got {max_weight!r}"
        raise ValueError(msg)


def _check_layers(
    moments: npt.NDArray[Any],
    zmin: npt.NDArray[Any],
    zmax: npt.NDArray[Any],
    shape: tuple[int, int] | None = None,
) -> tuple[int, int]:
    """The layers must be the map's own arrays: kernels write into them in place."""
    if moments.ndim != 3 or moments.shape[2] != N_MOMENTS or moments.dtype != np.float64:
        msg = f"moments must be float64 (H, W, {N_MOMENTS}), got {moments.dtype} {moments.shape}"
        raise ValueError(msg)
    hw = (int(moments.shape[0]), int(moments.shape[1]))
    if shape is not None and hw != shape:
        msg = f"moments shape {moments.shape[:2]} does not match the grid spec {shape}"
        raise ValueError(msg)
    for name, arr in (("zmin", zmin), ("zmax", zmax)):
        if arr.shape != hw or arr.dtype != np.float32:
            msg = f"{name} must be float32 {hw}, got {arr.dtype} {arr.shape}"
            raise ValueError(msg)
    return hw


def _check_window(window: Window, shape: tuple[int, int]) -> None:
    if window.i0 < 0 or window.j0 < 0 or window.i1 > shape[0] or window.j1 > shape[1]:
        msg = f"window {window} is outside the grid of shape {shape}"
        raise ValueError(msg)


def _check_resolution(resolution: float) -> None:
    if not (math.isfinite(resolution) and resolution > 0):
        msg = f"resolution must be a finite number > 0 m, got {resolution!r}"
        raise ValueError(msg)


def _as_points(points: npt.ArrayLike, name: str = "points") -> npt.NDArray[np.floating[Any]]:
    """(N, 3) C-contiguous float32/float64 view or copy of ``points`` (N, 3+)."""
    a = np.asarray(points)
    if a.ndim != 2 or a.shape[1] < 3:
        msg = f"{name} must have shape (N, 3+), got {a.shape}"
        raise ValueError(msg)
    if a.shape[0] == 0:
        msg = f"{name} is empty (0 points)"
        raise ValueError(msg)
    if a.dtype not in (np.float32, np.float64):
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            msg = f"{name} must be a real-valued array, got dtype {a.dtype}"
            raise ValueError(msg)
        a = a.astype(np.float64)
    if a.shape[1] != 3 or not a.flags.c_contiguous:
        a = np.ascontiguousarray(a[:, :3])
    return a


def _raise_nonfinite(pts: npt.NDArray[np.floating[Any]], name: str) -> None:
    bad = int((~np.isfinite(pts[:, :3]).all(axis=1)).sum())
    msg = (
        f"{name} holds {bad} non-finite (NaN/inf) point(s) of {pts.shape[0]}; "
        "drop them first (read_points does)"
    )
    raise ValueError(msg)


def _pose_rows(T: npt.ArrayLike, name: str = "T") -> tuple[F64, list[list[float]]]:
    """A finite 4x4 homogeneous transform as an array and as nested lists, or
    ValueError. Checked on the lists: a handful of numpy calls cost tens of
    microseconds per scan when the caches are cold, plain floats do not."""
    Ta = np.asarray(T, dtype=np.float64)
    if Ta.shape != (4, 4):
        msg = f"{name} must be a 4x4 homogeneous matrix, got shape {Ta.shape}"
        raise ValueError(msg)
    rows: list[list[float]] = Ta.tolist()
    if not all(math.isfinite(v) for row in rows for v in row):
        msg = f"{name} (pose) holds non-finite values"
        raise ValueError(msg)
    # np.allclose's test (atol 1e-8, rtol 1e-5) on plain floats.
    b0, b1, b2, b3 = rows[3]
    if not (abs(b0) <= 1e-8 and abs(b1) <= 1e-8 and abs(b2) <= 1e-8 and abs(b3 - 1.0) <= 1.001e-5):
        msg = f"{name}'s bottom row must be [0, 0, 0, 1], got {rows[3]}"
        raise ValueError(msg)
    return Ta, rows


def _check_pose(T: npt.ArrayLike, name: str = "T") -> F64:
    """A finite 4x4 homogeneous transform, or ValueError."""
    return _pose_rows(T, name)[0]


# ---------------------------------------------------------------- transform


def transform_points(points: npt.ArrayLike, T: npt.ArrayLike) -> F64:
    """``p_a = T_a_b p_b`` for points (N, 3+) in frame b (extra columns ignored).

    T: 4x4 homogeneous rigid transform (bottom row ``[0, 0, 0, 1]``).
    Returns (N, 3) float64, metres, frame a.
    """
    Ta = _check_pose(T)
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] < 3:
        msg = f"points must have shape (N, 3+), got {p.shape}"
        raise ValueError(msg)
    out: F64 = p[:, :3].astype(np.float64) @ Ta[:3, :3].T + Ta[:3, 3]
    return out


@njit(cache=True, nogil=True, boundscheck=False)
def _sensor_to_world(pts, R, t, min_r2, max_r2, out, bbox):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel
    # Branch-light: every point is written at out[m] and m advances only for a kept
    # one (the usual compaction), and the box takes selects, so the loop carries no
    # unpredictable branch (0.5 -> 0.2 ms for 60k points; the values are the same
    # products and sums in the same order).
    r00, r01, r02, t0 = R[0, 0], R[0, 1], R[0, 2], t[0]
    r10, r11, r12, t1 = R[1, 0], R[1, 1], R[1, 2], t[1]
    r20, r21, r22, t2 = R[2, 0], R[2, 1], R[2, 2], t[2]
    m = 0
    bad = 0
    x0 = y0 = np.inf
    x1 = y1 = -np.inf
    for p in range(pts.shape[0]):
        x = float(pts[p, 0])
        y = float(pts[p, 1])
        z = float(pts[p, 2])
        r2 = x * x + y * y + z * z
        if not math.isfinite(r2):
            bad += 1
            continue
        keep = (r2 >= min_r2) & (r2 <= max_r2)
        wx = r00 * x + r01 * y + r02 * z + t0
        wy = r10 * x + r11 * y + r12 * z + t1
        out[m, 0] = wx
        out[m, 1] = wy
        out[m, 2] = r20 * x + r21 * y + r22 * z + t2
        x0 = min(x0, wx) if keep else x0
        y0 = min(y0, wy) if keep else y0
        x1 = max(x1, wx) if keep else x1
        y1 = max(y1, wy) if keep else y1
        m += 1 if keep else 0
    bbox[0] = x0
    bbox[1] = y0
    bbox[2] = x1
    bbox[3] = y1
    return m, bad


def sensor_to_world(
    points_s: npt.ArrayLike,
    T_w_s: npt.ArrayLike,
    *,
    min_range: float = 0.0,
    max_range: float = math.inf,
) -> tuple[F64, tuple[float, float, float, float] | None]:
    """Range-gate sensor-frame points and move them to the world, in one pass.

    points_s: (N, 3+) metres, sensor frame. T_w_s: 4x4 sensor -> world.
    Points nearer than ``min_range`` (the robot itself) or beyond ``max_range``
    from the sensor are dropped. Returns the (M, 3) float64 world points and
    their ``(xmin, ymin, xmax, ymax)`` box (None when none is left).
    Non-finite points raise ValueError: a driver's NaN "no return" points
    must be dropped (counted) where the cloud is read, not silently here.
    """
    Ta = _check_pose(T_w_s)
    p = np.asarray(points_s)
    if p.ndim != 2 or p.shape[1] < 3:
        msg = f"points must have shape (N, 3+), got {p.shape}"
        raise ValueError(msg)
    min_r2, max_r2 = _range_limits(min_range, max_range) or (0.0, math.inf)
    out = np.empty((p.shape[0], 3), dtype=np.float64)
    bbox = np.zeros(4, dtype=np.float64)
    m, bad = _sensor_to_world(
        p, np.ascontiguousarray(Ta[:3, :3]), np.ascontiguousarray(Ta[:3, 3]), min_r2, max_r2,
        out, bbox,
    )  # fmt: skip
    if bad:
        msg = f"{bad} of {p.shape[0]} points are NaN or infinite"
        raise ValueError(msg)
    if m == 0:
        return out[:0], None
    return out[:m], (float(bbox[0]), float(bbox[1]), float(bbox[2]), float(bbox[3]))


@njit(cache=True, nogil=True)
def _fold_heights(zmin, zmax, ox, oy, res, pts):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel
    h, w = zmin.shape
    for p in range(pts.shape[0]):
        j = int(math.floor((pts[p, 0] - ox) / res))
        i = int(math.floor((pts[p, 1] - oy) / res))
        if i < 0 or i >= h or j < 0 or j >= w:
            continue
        z = np.float32(pts[p, 2])
        zmin[i, j] = min(zmin[i, j], z)
        zmax[i, j] = max(zmax[i, j], z)


def fold_heights(zmin: F32, zmax: F32, spec: GridSpec, points_w: npt.ArrayLike) -> None:
    """Widen the cells' height range by points that stay out of the moments (in place)."""
    pts = np.asarray(points_w)
    if pts.ndim != 2 or pts.shape[1] < 3:
        msg = f"points must have shape (N, 3+), got {pts.shape}"
        raise ValueError(msg)
    if zmin.shape != spec.shape or zmax.shape != spec.shape:
        msg = f"zmin/zmax must have the grid's shape {spec.shape}"
        raise ValueError(msg)
    _fold_heights(zmin, zmax, spec.origin_x, spec.origin_y, spec.resolution, pts)


# ---------------------------------------------------------------- accumulation (fast)

_U = np.uint64
"""Index type of the kernels' flat views (see ``_accumulate_kernel``)."""


@njit(cache=True, nogil=True)
def _any_nonfinite(bits, exp_mask):  # type: ignore[no-untyped-def]  # numba kernel
    # A float is NaN or inf exactly when its exponent bits are all set: a
    # branch-free max over the masked bits, one read of the cloud (~0.1 ms).
    top = bits.dtype.type(0)
    for k in range(bits.shape[0]):
        v = bits[k] & exp_mask
        top = max(top, v)
    return top == exp_mask


_CHUNK = 1024
"""Points per chunk of the accumulation: its scratch (7 x 8 kB) stays in L1."""
_OUTSIDE = -1
"""Cell index of a point the accumulation drops (off the grid, or range-gated)."""
_NO_CELL = 1 << 62
"""Start of a running minimum of cell rows or columns."""


@njit(cache=True, nogil=True, error_model="numpy")
def _cells_of(  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel, positional
    n, X, Y, Z, ox, oy, res, inv_res, W, H, R, t, min_r2, max_r2, cell, dx, dy, z
):  # fmt: skip
    """Cell of each of n points (X, Y, Z: metres, sensor frame with a pose R,
    t, else world) and its offset from the cell's centre, world frame.

    cell[q] = i W + j, or _OUTSIDE for a point off the grid, outside the
    range gate or with a non-finite coordinate; dx, dy: m from the cell
    centre; z: world height, m. Returns the extreme rows and columns of the
    kept points (_NO_CELL / -1 if none).
    R, t: None for no pose; min_r2, max_r2: None for no range gate; inv_res:
    1 / res where that product is the division exactly (res a power of two),
    else None (divide). None is a type of its own to numba: each combination
    compiles to its own loop, with the other paths' arithmetic pruned (a
    runtime flag would keep their registers and selects, 0.06 ms per scan).
    Straight-line code (selects, the numpy error model: no zero-divisor
    test), which the compiler vectorises across points; no fused
    multiply-adds, so every value is bit for bit the per-point loop's.
    """
    r00 = r01 = r02 = r10 = r11 = r12 = r20 = r21 = r22 = t0 = t1 = t2 = 0.0
    if R is not None:
        r00, r01, r02, t0 = R[0, 0], R[0, 1], R[0, 2], t[0]
        r10, r11, r12, t1 = R[1, 0], R[1, 1], R[1, 2], t[1]
        r20, r21, r22, t2 = R[2, 0], R[2, 1], R[2, 2], t[2]
    lo_r2 = hi_r2 = 0.0
    if min_r2 is not None:
        lo_r2 = min_r2
        hi_r2 = max_r2
    inv = 0.0
    if inv_res is not None:
        inv = inv_res
    wf = np.float64(W)
    hf = np.float64(H)
    i0 = j0 = _NO_CELL
    i1 = j1 = -1
    for q in range(n):
        px = X[q]
        py = Y[q]
        pz = Z[q]
        x = px if R is None else r00 * px + r01 * py + r02 * pz + t0
        y = py if R is None else r10 * px + r11 * py + r12 * pz + t1
        zw = pz if R is None else r20 * px + r21 * py + r22 * pz + t2
        # The same arithmetic as GridSpec.world_to_cell / cell_center, so a
        # point on a cell edge lands in the same cell on every path. Bounds
        # as floats (a far point must not overflow an int); inside, the
        # truncation is the floor. For a cell edge that is a power of two
        # (0.25 m, 0.5 m, 1 m), multiplying by its inverse is that division
        # exactly, and cheaper (0.05 ms per 200k points).
        u = (x - ox) / res if inv_res is None else (x - ox) * inv
        v = (y - oy) / res if inv_res is None else (y - oy) * inv
        # A NaN or infinite x or y fails the bounds; z is tested itself, so
        # a non-finite point is never added (see assume_finite).
        keep = (u >= 0.0) & (u < wf) & (v >= 0.0) & (v < hf) & (abs(zw) < np.inf)
        if min_r2 is not None:
            r2 = px * px + py * py + pz * pz
            keep = keep & (r2 >= lo_r2) & (r2 <= hi_r2)
        i = int(v if keep else 0.0)
        j = int(u if keep else 0.0)
        dx[q] = x - (ox + (j + 0.5) * res)
        dy[q] = y - (oy + (i + 0.5) * res)
        z[q] = zw
        cell[q] = i * W + j if keep else _OUTSIDE
        i0 = min(i0, i if keep else _NO_CELL)
        i1 = max(i1, i if keep else -1)
        j0 = min(j0, j if keep else _NO_CELL)
        j1 = max(j1, j if keep else -1)
    return i0, i1, j0, j1


@Vectorised
def _accumulate_kernel(  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel, positional
    moments, zmin, zmax, pts, ox, oy, res, inv_res, max_weight, R, t, min_r2, max_r2
):
    """The points in chunks, each in three passes: copy to float64 columns;
    cells and offsets (``_cells_of``, vectorised); add to the moments.
    Splitting the arithmetic from the scattered adds lets it run on several
    points per vector instruction (1.45 -> 1.1 ms on the OS1-128 scan).
    inv_res, R, t, min_r2, max_r2: as ``_cells_of`` (None: not used)."""
    H = zmin.shape[0]
    W = zmin.shape[1]
    # Flat views (C-contiguous, checked by the caller): one cell index c for
    # the three layers, no per-layer strides; unsigned, because numba adds a
    # negative-index fix-up to every access with a signed index.
    flat = moments.reshape(-1)
    zlo = zmin.reshape(-1)
    zhi = zmax.reshape(-1)
    src = pts.reshape(-1)
    u1 = _U(1)
    u2 = _U(2)
    u3 = _U(3)
    u10 = _U(10)
    X = np.empty(_CHUNK)
    Y = np.empty(_CHUNK)
    Z = np.empty(_CHUNK)
    cell = np.empty(_CHUNK, dtype=np.int64)
    dxs = np.empty(_CHUNK)
    dys = np.empty(_CHUNK)
    zs = np.empty(_CHUNK)
    i0 = j0 = np.int64(_NO_CELL)
    i1 = j1 = np.int64(-1)
    # Cells whose count went over the cap, capped after the pass (so the cap
    # keeps this scan's own mean and covariance); one entry per run of points.
    over = np.empty(pts.shape[0], dtype=np.uint64)
    n_over = _U(0)
    total = _U(pts.shape[0])
    k0 = _U(0)
    while k0 < total:
        n = min(_U(_CHUNK), total - k0)
        base = k0 * u3
        for q in range(n):
            o = base + q * u3
            X[q] = np.float64(src[o])
            Y[q] = np.float64(src[o + u1])
            Z[q] = np.float64(src[o + u2])
        k0 += n
        a0, a1, b0, b1 = _cells_of(
            n, X, Y, Z, ox, oy, res, inv_res, W, H, R, t, min_r2, max_r2, cell, dxs, dys, zs
        )  # fmt: skip
        i0 = min(i0, a0)
        i1 = max(i1, a1)
        j0 = min(j0, b0)
        j1 = max(j1, b1)
        for q in range(n):
            cq = cell[q]
            if cq < 0:
                continue
            c = _U(cq)
            dx = dxs[q]
            dy = dys[q]
            z = zs[q]
            # The cell's ten moments: all loaded, then all stored (the
            # compiler cannot prove the stores leave the other loads alone
            # otherwise; and so the SLP vectoriser can pack them, see
            # workers/jit.py).
            b = c * u10
            m0 = flat[b] + 1.0
            m1 = flat[b + u1] + dx
            m2 = flat[b + u2] + dy
            m3 = flat[b + u3] + z
            m4 = flat[b + _U(4)] + dx * dx
            m5 = flat[b + _U(5)] + dx * dy
            m6 = flat[b + _U(6)] + dx * z
            m7 = flat[b + _U(7)] + dy * dy
            m8 = flat[b + _U(8)] + dy * z
            m9 = flat[b + _U(9)] + z * z
            flat[b] = m0
            flat[b + u1] = m1
            flat[b + u2] = m2
            flat[b + u3] = m3
            flat[b + _U(4)] = m4
            flat[b + _U(5)] = m5
            flat[b + _U(6)] = m6
            flat[b + _U(7)] = m7
            flat[b + _U(8)] = m8
            flat[b + _U(9)] = m9
            zf = np.float32(z)
            zlo[c] = min(zlo[c], zf)
            zhi[c] = max(zhi[c], zf)
            if m0 > max_weight and (n_over == 0 or over[n_over - u1] != c):
                over[n_over] = c
                n_over += u1
    for q in range(n_over):
        b = over[q] * u10
        n = flat[b]
        if n > max_weight:  # a cell listed twice is already capped
            s = max_weight / n
            for ch in range(10):
                flat[b + _U(ch)] *= s
            flat[b] = max_weight
    if i1 < 0:
        return 0, 0, 0, 0
    return i0, i1 + 1, j0, j1 + 1


_IDENTITY_ROWS = np.eye(4).tolist()


def _pose_parts(T_w_l: npt.ArrayLike | None) -> tuple[F64 | None, F64 | None]:
    """R, t of the pose, or None, None for none (or the identity, which
    would cost ~0.5 ms per 200k points for nothing)."""
    if T_w_l is None:
        return None, None
    Ta, rows = _pose_rows(T_w_l)
    if rows == _IDENTITY_ROWS:
        return None, None
    return np.ascontiguousarray(Ta[:3, :3]), np.ascontiguousarray(Ta[:3, 3])


def _range_limits(min_range: float, max_range: float) -> tuple[float, float] | None:
    """Squared range limits, m^2, or None where they drop nothing."""
    if not (min_range >= 0 and max_range > min_range) or math.isnan(max_range):
        msg = (
            f"range limits must satisfy 0 <= min_range < max_range, "
            f"got min_range={min_range!r}, max_range={max_range!r}"
        )
        raise ValueError(msg)
    if min_range == 0 and max_range == math.inf:
        return None
    return min_range * min_range, max_range * max_range


def _exact_inverse(res: float) -> float | None:
    """1 / res where multiplying by it is dividing by res exactly (res a
    power of two: 0.25 m, 0.5 m, 1 m), else None."""
    return 1.0 / res if math.frexp(res)[0] == 0.5 else None


def accumulate_moments(
    moments: F64,
    zmin: F32,
    zmax: F32,
    spec: GridSpec,
    points_w: npt.ArrayLike,
    *,
    max_weight: float = 500.0,
    T_w_l: npt.ArrayLike | None = None,
    min_range: float = 0.0,
    max_range: float = math.inf,
    assume_finite: bool = False,
) -> Window:
    """Add a cloud to the per-cell moments, in place; one pass over the points.

    moments: float64 (H, W, 10) layer (``MOMENT_FIELDS``); zmin, zmax: float32
    (H, W) layers (fill +inf / -inf). spec: the grid of those layers.
    points_w: (N, 3+) float32/float64, metres, world frame; extra columns are
    ignored; points outside the grid are dropped.
    T_w_l: optional 4x4 pose; when given, ``points_w`` are in the sensor frame
    l and are moved to the world inside the same pass (no (N, 3) temporary).
    min_range, max_range: m; points whose distance from the origin of their
    own frame (the sensor, with ``T_w_l``) is outside the limits are dropped.
    After the pass, every touched cell whose count exceeds ``max_weight`` has
    all ten moments scaled by ``max_weight / n``: mean and covariance stay,
    the weight of old scans is bounded. zmin/zmax are extremes over all scans
    and are not decayed.
    Returns the touched window (``Window.none()`` if no point was used).
    Raises ValueError for an empty cloud, a wrong shape, non-finite points or
    a non-finite pose (nothing is written then).
    assume_finite: the caller has already checked every point, where the
    cloud came in (``sensor_to_world`` raises on them, ``load_points`` drops
    them), so the check is not made again (a pass over the cloud, 0.1-0.2 ms
    for 200k points). A non-finite point is still never added: the pass
    drops it, without a word.
    """
    hw = _check_layers(moments, zmin, zmax, spec.shape)
    _check_max_weight(max_weight, "max_weight")
    if not (moments.flags.c_contiguous and zmin.flags.c_contiguous and zmax.flags.c_contiguous):
        msg = "moments, zmin and zmax must be C-contiguous arrays (the map's own layers)"
        raise ValueError(msg)
    pts = _as_points(points_w, "points_w")
    R, t = _pose_parts(T_w_l)
    limits = _range_limits(min_range, max_range)
    min_r2, max_r2 = (None, None) if limits is None else limits
    if not assume_finite:
        flat = pts.reshape(-1)
        if pts.dtype == np.float32:
            nonfinite = _any_nonfinite(flat.view(np.uint32), np.uint32(0x7F800000))
        else:
            nonfinite = _any_nonfinite(flat.view(np.uint64), np.uint64(0x7FF0000000000000))
        if nonfinite:
            _raise_nonfinite(pts, "points_w")
    if hw[0] == 0 or hw[1] == 0:
        return Window.none()
    i0, i1, j0, j1 = _accumulate_kernel(
        moments,
        zmin,
        zmax,
        pts,
        float(spec.origin_x),
        float(spec.origin_y),
        float(spec.resolution),
        _exact_inverse(float(spec.resolution)),
        float(max_weight),
        R,
        t,
        min_r2,
        max_r2,
    )
    if i1 == 0:  # no point in the grid
        return Window.none()
    return Window(int(i0), int(i1), int(j0), int(j1))


# ---------------------------------------------------------------- accumulation (reference)


def accumulate_moments_reference(
    moments: F64,
    zmin: F32,
    zmax: F32,
    spec: GridSpec,
    points_w: npt.ArrayLike,
    *,
    max_weight: float = 500.0,
    T_w_l: npt.ArrayLike | None = None,
    min_range: float = 0.0,
    max_range: float = math.inf,
) -> Window:
    """``accumulate_moments`` with plain numpy (ten ``np.bincount`` passes)."""
    _check_layers(moments, zmin, zmax, spec.shape)
    _check_max_weight(max_weight, "max_weight")
    raw = np.asarray(_as_points(points_w, "points_w"), dtype=np.float64)
    if not np.isfinite(raw).all():
        _raise_nonfinite(raw, "points_w")
    if T_w_l is not None:
        _check_pose(T_w_l)
    limits = _range_limits(min_range, max_range)
    # Absurd (finite) coordinates overflow r2 and the int cast: they are dropped.
    with np.errstate(over="ignore", invalid="ignore"):
        if limits is not None:
            r2 = (raw * raw).sum(axis=1)
            raw = raw[(r2 >= limits[0]) & (r2 <= limits[1])]
        pts = raw if T_w_l is None else transform_points(raw, T_w_l)
        i, j = spec.world_to_cell(pts)
    inside = spec.contains(i, j)
    if not inside.any():
        return Window.none()
    i, j, p = i[inside], j[inside], pts[inside]
    cx, cy = spec.cell_center(i, j)
    dx, dy, z = p[:, 0] - cx, p[:, 1] - cy, p[:, 2]
    terms = (np.ones_like(z), dx, dy, z, dx * dx, dx * dy, dx * z, dy * dy, dy * z, z * z)
    flat = i * spec.width + j
    size = spec.width * spec.height
    for c, term in enumerate(terms):
        moments[..., c] += np.bincount(flat, weights=term, minlength=size).reshape(spec.shape)
    z32 = z.astype(np.float32)
    np.minimum.at(zmin, (i, j), z32)
    np.maximum.at(zmax, (i, j), z32)
    touched = np.unique(flat)
    ti, tj = touched // spec.width, touched % spec.width
    n = moments[ti, tj, 0]
    over = n > max_weight
    moments[ti[over], tj[over]] *= (max_weight / n[over])[:, None]
    moments[ti[over], tj[over], 0] = max_weight
    return Window(int(i.min()), int(i.max()) + 1, int(j.min()), int(j.max()) + 1)


# ---------------------------------------------------------------- plane fit (fast)
#
# Three passes, so the per-cell eigen solve runs as straight-line code over
# compact arrays (which the compiler partly vectorises) instead of inside the branchy
# neighbour loop: (1) fuse each cell's neighbourhood into a covariance,
# (2) smallest eigenpair of every covariance, (3) write the layers.

_NEWTON_STEPS = 6
"""Newton steps every cell takes (enough for a planar patch, l3 << l2)."""
_NEWTON_MAX_STEPS = 60
"""Cap for the few cells (clustered eigenvalues) that need more."""


@njit(cache=True, nogil=True, fastmath={"contract", "arcp"})
def _regress(s, min_l2):  # type: ignore[no-untyped-def]  # numba kernel
    """Least-squares plane z = mz + gx (x - mx) + gy (y - my) of fused sums
    s = (n, sx, sy, sz, sxx, sxy, sxz, syy, syz, ...).

    Returns (ok, mx, my, mz, gx, gy); not ok for fewer than 3 points or points
    that do not spread over an area (smaller xy-covariance eigenvalue < min_l2).
    """
    n, sx, sy, sz, sxx, sxy, sxz, syy, syz = s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8]
    if n < 3.0:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0
    # n^2 times the covariances: the test needs no division, and the two
    # divisions left run side by side, not one after the other.
    cxx = n * sxx - sx * sx
    cxy = n * sxy - sx * sy
    cxz = n * sxz - sx * sz
    cyy = n * syy - sy * sy
    cyz = n * syz - sy * sz
    det = cxx * cyy - cxy * cxy
    # The smaller eigenvalue is >= min_l2 exactly when C - min_l2 I is positive
    # semi-definite (trace and determinant >= 0): no square root on this path.
    m = min_l2 * n * n
    a = cxx - m
    b = cyy - m
    if not (a + b >= 0.0 and a * b - cxy * cxy >= 0.0 and det > 0.0):
        return False, 0.0, 0.0, 0.0, 0.0, 0.0
    inv = 1.0 / n
    inv_det = 1.0 / det
    gx = (cyy * cxz - cxy * cyz) * inv_det
    gy = (cxx * cyz - cxy * cxz) * inv_det
    mx = sx * inv
    my = sy * inv
    mz = sz * inv
    return True, mx, my, mz, gx, gy


_ALL = 0
_NEAR = 1
_PLANE = 2
_Z32_SLACK = 2.5e-7
"""Relative slack for the rounding of float32 heights (half an ulp is 6e-8), both ends."""
_N_SUMS = 18
"""``_direct3``'s stored sums: ten raw moments, sum dj (n, sx, sy, sz), sum di (same)."""
_OFFSET3 = (0, 3, 6, 1, 4, 7, 2, 5, 8)
"""``(di + 1) 3 + dj + 1`` of the 3x3 neighbours in ``_direct3``'s order (dj outer)."""


@njit(cache=True, nogil=True, fastmath={"contract", "arcp"})
def _sum_neighbours(  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel, positional
    moments, zmax, i, j, r, res, mode, mzc, tol, mx, my, mz, gx, gy, left
):
    """Moments of the neighbours of (i, j) that join its fit, in its frame.

    mode _ALL: every neighbour (the paper's fusion); _NEAR: mean height within
    tol of mzc; _PLANE: mean height within tol of the plane (mx, my, mz, gx,
    gy) at the neighbour's centroid, the centre cell always in. The last value
    returned is how many neighbours with points _NEAR left out; their offsets
    ``(di + r) (2r + 1) + dj + r`` are in ``left`` (for ``_sum_listed``).
    """
    H = zmax.shape[0]
    W = zmax.shape[1]
    wsum = Sx = Sy = Sz = Sxx = Sxy = Sxz = Syy = Syz = Szz = 0.0
    out = 0
    # Column by column: neighbours' moments (x, y about their own centres) are
    # shifted in y into the column's sums, then each column once in x
    # (x' = x + ox, y' = y + oy): a third of the flops of shifting every
    # neighbour in both axes.
    for dj in range(max(-r, -j), min(r, W - 1 - j) + 1):
        jj = j + dj
        ox = dj * res
        cn = cx = cy = cz = cxx = cxy = cxz = cyy = cyz = czz = 0.0
        for di in range(max(-r, -i), min(r, H - 1 - i) + 1):
            ii = i + di
            if zmax[ii, jj] == -np.inf:
                continue
            n = moments[ii, jj, 0]
            sz = moments[ii, jj, 3]
            sx = moments[ii, jj, 1]
            sy = moments[ii, jj, 2]
            oy = di * res
            if mode == _NEAR:
                if not abs(sz - n * mzc) <= tol * n:
                    if n > 0.0:
                        left[out] = (di + r) * (2 * r + 1) + dj + r
                        out += 1
                    continue  # step-aware fusion: a wall or kerb is not this plane
            elif mode == _PLANE and (di != 0 or dj != 0):
                # n * (mean z - plane at the centroid), without a division
                dz = sz - n * mz - gx * (sx + n * ox - n * mx) - gy * (sy + n * oy - n * my)
                if not abs(dz) <= tol * n:
                    continue  # step-aware fusion: a wall or kerb is not this plane
            cn += n
            cx += sx
            cy += sy + n * oy
            cz += sz
            cxx += moments[ii, jj, 4]
            cxy += moments[ii, jj, 5] + oy * sx
            cxz += moments[ii, jj, 6]
            cyy += moments[ii, jj, 7] + 2.0 * oy * sy + n * oy * oy
            cyz += moments[ii, jj, 8] + oy * sz
            czz += moments[ii, jj, 9]
        wsum += cn
        Sx += cx + cn * ox
        Sy += cy
        Sz += cz
        Sxx += cxx + 2.0 * ox * cx + cn * ox * ox
        Sxy += cxy + ox * cy
        Sxz += cxz + ox * cz
        Syy += cyy
        Syz += cyz
        Szz += czz
    return wsum, Sx, Sy, Sz, Sxx, Sxy, Sxz, Syy, Syz, Szz, out


@njit(cache=True, nogil=True, fastmath={"contract", "arcp"})
def _sum_listed(  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel, positional
    moments, i, j, r, res, left, count, on_plane, tol, mx, my, mz, gx, gy
):
    """Moments, in the frame of (i, j), of the neighbours listed in ``left[:count]``
    (by ``_sum_neighbours``); with ``on_plane`` only those on the plane."""
    side = 2 * r + 1
    wsum = Sx = Sy = Sz = Sxx = Sxy = Sxz = Syy = Syz = Szz = 0.0
    for q in range(count):
        di = left[q] // side - r
        dj = left[q] % side - r
        ii = i + di
        jj = j + dj
        n = moments[ii, jj, 0]
        sx = moments[ii, jj, 1]
        sy = moments[ii, jj, 2]
        sz = moments[ii, jj, 3]
        ox = dj * res
        oy = di * res
        if on_plane:
            dz = sz - n * mz - gx * (sx + n * ox - n * mx) - gy * (sy + n * oy - n * my)
            if not abs(dz) <= tol * n:
                continue
        wsum += n
        Sx += sx + n * ox
        Sy += sy + n * oy
        Sz += sz
        Sxx += moments[ii, jj, 4] + 2.0 * ox * sx + n * ox * ox
        Sxy += moments[ii, jj, 5] + ox * sy + oy * sx + n * ox * oy
        Sxz += moments[ii, jj, 6] + ox * sz
        Syy += moments[ii, jj, 7] + 2.0 * oy * sy + n * oy * oy
        Syz += moments[ii, jj, 8] + oy * sz
        Szz += moments[ii, jj, 9]
    return wsum, Sx, Sy, Sz, Sxx, Sxy, Sxz, Syy, Syz, Szz, 0


@njit(cache=True, nogil=True)
def _add(s, e):  # type: ignore[no-untyped-def]  # numba kernel
    return (
        s[0] + e[0], s[1] + e[1], s[2] + e[2], s[3] + e[3], s[4] + e[4],
        s[5] + e[5], s[6] + e[6], s[7] + e[7], s[8] + e[8], s[9] + e[9], 0,
    )  # fmt: skip


@njit(cache=True, nogil=True, fastmath={"contract", "arcp"})
def _fuse_general(  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel, positional
    moments, zmin, zmax, i, j, r, res, tol, min_l2, max_g2, plain, left
):
    """Fused sums (n, sx, ..., szz) of the cell (i, j) that joins it, and the
    height range over every neighbour with points: any radius, any cell."""
    H = zmin.shape[0]
    W = zmin.shape[1]
    nc = moments[i, j, 0]
    mzc = moments[i, j, 3] / nc
    zlo = np.inf
    zhi = -np.inf
    for ii in range(max(0, i - r), min(H, i + r + 1)):
        for jj in range(max(0, j - r), min(W, j + r + 1)):
            top = zmax[ii, jj]
            if top != -np.inf:
                zlo = min(zlo, zmin[ii, jj])
                zhi = max(zhi, top)
    if plain:
        s = _sum_neighbours(
            moments, zmax, i, j, r, res, _ALL, mzc, tol, 0.0, 0.0, 0.0, 0.0, 0.0, left
        )
        return s, zhi - zlo
    # The seed plane: the centre's own points (x, y about its centre).
    ok = False
    mx = my = mz = gx = gy = 0.0
    if nc >= 3.0:  # (most cells of a scan hold fewer: skip the loads)
        own = (
            nc, moments[i, j, 1], moments[i, j, 2], moments[i, j, 3], moments[i, j, 4],
            moments[i, j, 5], moments[i, j, 6], moments[i, j, 7], moments[i, j, 8],
        )  # fmt: skip
        ok, mx, my, mz, gx, gy = _regress(own, min_l2)
    if ok:
        s = _sum_neighbours(moments, zmax, i, j, r, res, _PLANE, mzc, tol, mx, my, mz, gx, gy, left)
        return s, zhi - zlo
    # No plane of its own (a ring's line of points, or too few): the
    # neighbours near its mean height, and those the plane of these (else of
    # all) takes beside them.
    s = _sum_neighbours(moments, zmax, i, j, r, res, _NEAR, mzc, tol, 0.0, 0.0, 0.0, 0.0, 0.0, left)
    n_left = s[10]
    if n_left > 0:
        # Only the few neighbours left out are read again.
        ok, mx, my, mz, gx, gy = _regress(s, min_l2)
        if not ok and max_g2 > 0.0:
            rest = _sum_listed(
                moments, i, j, r, res, left, n_left, False, tol, 0.0, 0.0, 0.0, 0.0, 0.0
            )
            ok, mx, my, mz, gx, gy = _regress(_add(s, rest), min_l2)
            # A plane through everything around is a seed only if a robot
            # could drive it: steeper, it is a wall beside the cell, not the
            # cell's own surface.
            ok = ok and gx * gx + gy * gy <= max_g2
        if ok:
            on = _sum_listed(moments, i, j, r, res, left, n_left, True, tol, mx, my, mz, gx, gy)
            s = _add(s, on)
    return s, zhi - zlo


@njit(cache=True, nogil=True, inline="always")
def _min9(a, b, c, d, e, f, g, h, k):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel
    """min of nine, as a tree (depth 4, not a chain of 8): the gate waits on it."""
    ab = min(a, b)
    cd = min(c, d)
    ef = min(e, f)
    gh = min(g, h)
    abcd = min(ab, cd)
    efgh = min(ef, gh)
    top = min(abcd, efgh)
    return min(top, k)


@njit(cache=True, nogil=True, inline="always")
def _max9(a, b, c, d, e, f, g, h, k):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel
    """max of nine, as a tree (see ``_min9``)."""
    ab = max(a, b)
    cd = max(c, d)
    ef = max(e, f)
    gh = max(g, h)
    abcd = max(ab, cd)
    efgh = max(ef, gh)
    top = max(abcd, efgh)
    return max(top, k)


@njit(cache=True, nogil=True, fastmath={"contract", "arcp"}, inline="always")
def _weight(flat, b, di, dj, gate, mzc, tol, kn, gx, gy):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel, positional
    """1.0 if the gate keeps the neighbour at offset (di, dj), moments at
    ``flat[b:b + 10]``, else 0.0 (inlined with literal di, dj and gate)."""
    if gate == _PLANE and (di != 0 or dj != 0):
        n = flat[b]
        keep = (
            abs(flat[b + _U(3)] - gx * flat[b + _U(1)] - gy * flat[b + _U(2)] - n * kn) <= tol * n
        )
    elif gate == _NEAR:
        n = flat[b]
        keep = abs(flat[b + _U(3)] - n * mzc) <= tol * n
    else:
        keep = True
    return 1.0 if keep else 0.0


@njit(cache=True, nogil=True, fastmath={"contract", "arcp"}, inline="always")
def _direct3(flat, b, row, res, gate, mzc, tol, mx, my, mz, gx, gy, left, sums):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel, positional
    """Fused sums of the 3x3 neighbourhood of an inner cell in its frame, and
    how many neighbours the gate left out; their offsets ``(di + 1) 3 + dj +
    1`` are in ``left`` (for ``_sum_listed``).

    b: flat index of the cell's moments; row: flat stride of a grid row.
    _PLANE keeps a neighbour if its mean height at its centroid is within tol
    of the plane z = mz + gx (x - mx) + gy (y - my), written as ``|sz - gx sx
    - gy sy - n k| <= tol n`` with k the plane's height at the neighbour's
    centre offset less its own share; the centre always joins. _NEAR keeps it
    if its mean height is within tol of mzc; _ALL keeps all. Empty cells (zero
    moments) pass and add nothing: no occupancy test, which would be a branch
    the processor mispredicts on sparse rings.

    The gate gives each neighbour a weight, 1 or 0, and every sum is a chain
    of weighted terms, ``s + w m`` (exact: ``w m`` is m or 0): the raw sums of
    the ten moments (each about its own cell's centre), then sum dj (n, sx,
    sy, sz), sum di (n, sx, sy, sz), sum |dj| n, sum |di| n and sum di dj n,
    which move the raw sums into the centre's frame at the end. No branch per
    neighbour, and the same expression on adjacent moments, stored together
    into ``sums``: LLVM's SLP vectoriser (``Vectorised``) packs them four to
    a vector. The sums agree with ``_sum_neighbours``' up to rounding.
    """
    kc = mz - gx * mx - gy * my
    kx = gx * res
    ky = gy * res
    u10 = _U(10)
    lo = b - row
    hi = b + row
    l0 = lo - u10
    l2 = lo + u10
    c0 = b - u10
    c2 = b + u10
    h0 = hi - u10
    h2 = hi + u10
    wmm = _weight(flat, l0, -1, -1, gate, mzc, tol, kc - kx - ky, gx, gy)
    wzm = _weight(flat, c0, 0, -1, gate, mzc, tol, kc - kx, gx, gy)
    wpm = _weight(flat, h0, 1, -1, gate, mzc, tol, kc - kx + ky, gx, gy)
    wmz = _weight(flat, lo, -1, 0, gate, mzc, tol, kc - ky, gx, gy)
    wzz = _weight(flat, b, 0, 0, gate, mzc, tol, kc, gx, gy)
    wpz = _weight(flat, hi, 1, 0, gate, mzc, tol, kc + ky, gx, gy)
    wmp = _weight(flat, l2, -1, 1, gate, mzc, tol, kc + kx - ky, gx, gy)
    wzp = _weight(flat, c2, 0, 1, gate, mzc, tol, kc + kx, gx, gy)
    wpp = _weight(flat, h2, 1, 1, gate, mzc, tol, kc + kx + ky, gx, gy)
    lost = 0
    if gate == _NEAR:
        # The left-out neighbours' offsets (di + 1) 3 + dj + 1, in order.
        weights = (wmm, wzm, wpm, wmz, wzz, wpz, wmp, wzp, wpp)
        for q in range(9):
            left[lost] = _OFFSET3[q]
            lost += weights[q] == 0.0
    # Sums of columns (dj = -1, 0, 1), then of those: short chains of adds,
    # so that the cell's sums are ready a few adds after its loads (the
    # fusion is bound by each cell's chain of dependent operations).
    for ch in range(10):
        u = _U(ch)
        sums[u] = (
            (wmm * flat[l0 + u] + wzm * flat[c0 + u] + wpm * flat[h0 + u])
            + (wmz * flat[lo + u] + wzz * flat[b + u] + wpz * flat[hi + u])
        ) + (wmp * flat[l2 + u] + wzp * flat[c2 + u] + wpp * flat[h2 + u])  # fmt: skip
    for ch in range(4):
        u = _U(ch)
        sums[_U(10) + u] = (  # sum dj (.): right column less left
            (wmp * flat[l2 + u] + wzp * flat[c2 + u] + wpp * flat[h2 + u])
            - (wmm * flat[l0 + u] + wzm * flat[c0 + u] + wpm * flat[h0 + u])
        )  # fmt: skip
        sums[_U(14) + u] = (  # sum di (.): bottom row less top
            (wpm * flat[h0 + u] + wpz * flat[hi + u] + wpp * flat[h2 + u])
            - (wmm * flat[l0 + u] + wmz * flat[lo + u] + wmp * flat[l2 + u])
        )  # fmt: skip
    n_mm = wmm * flat[l0]
    n_zm = wzm * flat[c0]
    n_pm = wpm * flat[h0]
    n_mz = wmz * flat[lo]
    n_pz = wpz * flat[hi]
    n_mp = wmp * flat[l2]
    n_zp = wzp * flat[c2]
    n_pp = wpp * flat[h2]
    an = (n_mm + n_zm + n_pm) + (n_mp + n_zp + n_pp)
    bn = (n_mm + n_mz + n_mp) + (n_pm + n_pz + n_pp)
    dn = (n_mm + n_pp) - (n_pm + n_mp)
    r0, r1, r2, r3, r4, r5, r6, r7, r8, r9 = (
        sums[0], sums[_U(1)], sums[_U(2)], sums[_U(3)], sums[_U(4)],
        sums[_U(5)], sums[_U(6)], sums[_U(7)], sums[_U(8)], sums[_U(9)],
    )  # fmt: skip
    xn, xsx, xsy, xsz = sums[_U(10)], sums[_U(11)], sums[_U(12)], sums[_U(13)]
    yn, ysx, ysy, ysz = sums[_U(14)], sums[_U(15)], sums[_U(16)], sums[_U(17)]
    res2 = res * res
    return (
        r0, r1 + res * xn, r2 + res * yn, r3,
        r4 + 2.0 * res * xsx + res2 * an,
        r5 + res * (xsy + ysx) + res2 * dn,
        r6 + res * xsz,
        r7 + 2.0 * res * ysy + res2 * bn,
        r8 + res * ysz,
        r9, lost,
    )  # fmt: skip


@Vectorised.with_options(fastmath={"contract", "arcp"})
def _fuse_window(  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel, positional
    moments, zmin, zmax, i0, i1, j0, j1, res, r, min_points, tol, min_l2, max_g2, cov, zrange, cells
):
    """Covariance (a, b, c, d, e, f) = (xx, xy, xz, yy, yz, zz) of each fitted cell.

    The 3x3 neighbourhood of a cell off the grid's edge, the common case, is
    summed without occupancy tests (``_direct3``, and ``_sum_listed`` for the
    neighbours a centre without a plane of its own left out); the grid's edge
    and other radii take the general path (``_fuse_general``). Both fuse the
    same neighbours; the sums agree up to rounding.
    """
    H = zmin.shape[0]
    W = zmin.shape[1]
    w = j1 - j0
    plain = tol == np.inf
    left = np.empty((2 * r + 1) ** 2, dtype=np.int64)  # neighbours _NEAR left out
    # Flat views indexed with unsigned integers: numba adds a negative-index
    # fix-up to every access with a signed index (two instructions each).
    flat = moments.reshape(-1)
    zlo_f = zmin.reshape(-1)
    zhi_f = zmax.reshape(-1)
    u1 = _U(1)
    u10 = _U(10)
    wu = _U(W)
    row = wu * u10
    k = _U(0)
    occupied = np.empty(max(j1 - j0, 0), dtype=np.int64)
    sums = np.empty(_N_SUMS)  # _direct3's sums: stored together, so SLP packs them
    few = min_points * (1.0 - 1e-9)
    for i in range(i0, i1):
        inner_row = r == 1 and 0 < i < H - 1
        base = _U(i * W)
        # The row's cells with points, listed without a branch: zmax is -inf
        # exactly where a cell never had a point, and on sparse rings a test
        # per cell is a branch the processor mispredicts.
        n_occ = 0
        for j in range(j0, j1):
            occupied[n_occ] = j
            n_occ += zhi_f[base + _U(j)] != -np.inf
        for t in range(n_occ):
            j = occupied[t]
            c = base + _U(j)
            b = c * u10
            nc = flat[b]
            if nc <= 0.0:
                continue
            done = False
            if inner_row and 0 < j < W - 1:
                # Too few points in the whole 3x3 for a fit, whatever the gate
                # keeps (a tenth of a scan's cells, on sparse far rings): no
                # more work. The fused weight is a sum of some of these nine,
                # so it is no larger (``few``: slack for its rounding).
                bl = b - row
                bh = b + row
                c9 = (
                    (flat[bl - u10] + flat[b - u10] + flat[bh - u10])
                    + (flat[bl] + nc + flat[bh])
                ) + (flat[bl + u10] + flat[b + u10] + flat[bh + u10])  # fmt: skip
                if c9 < few:
                    continue
                # Empty neighbours hold +inf / -inf: no test needed.
                lo = c - wu
                hi = c + wu
                zlo = _min9(
                    zlo_f[lo - u1], zlo_f[lo], zlo_f[lo + u1],
                    zlo_f[c - u1], zlo_f[c], zlo_f[c + u1],
                    zlo_f[hi - u1], zlo_f[hi], zlo_f[hi + u1],
                )  # fmt: skip
                zhi = _max9(
                    zhi_f[lo - u1], zhi_f[lo], zhi_f[lo + u1],
                    zhi_f[c - u1], zhi_f[c], zhi_f[c + u1],
                    zhi_f[hi - u1], zhi_f[hi], zhi_f[hi + u1],
                )  # fmt: skip
                mzc = flat[b + _U(3)] / nc
                ok = False
                mx = my = mz = gx = gy = 0.0
                if not plain and nc >= 3.0:
                    own = (
                        nc, flat[b + u1], flat[b + _U(2)], flat[b + _U(3)], flat[b + _U(4)],
                        flat[b + _U(5)], flat[b + _U(6)], flat[b + _U(7)], flat[b + _U(8)],
                    )  # fmt: skip
                    ok, mx, my, mz, gx, gy = _regress(own, min_l2)
                zr = np.float64(zhi) - np.float64(zlo)  # as the general path: in float64
                gate = _ALL if plain else (_PLANE if ok else _NEAR)
                if gate == _NEAR and zr + _Z32_SLACK * max(abs(zlo), abs(zhi)) <= tol:
                    # Every mean height, the centre's too, lies in [zlo, zhi]:
                    # none is more than the range from another, so the test
                    # would keep all (zlo, zhi are float32: their rounding is
                    # the slack). Most ring cells on flat ground.
                    gate = _ALL
                # One inlined copy per gate, each with its tests folded away.
                if gate == _PLANE:
                    d = _direct3(
                        flat, b, row, res, _PLANE, mzc, tol, mx, my, mz, gx, gy, left, sums
                    )
                elif gate == _NEAR:
                    d = _direct3(flat, b, row, res, _NEAR, mzc, tol, mx, my, mz, gx, gy, left, sums)
                else:
                    d = _direct3(flat, b, row, res, _ALL, mzc, tol, mx, my, mz, gx, gy, left, sums)
                done = True
                s = (d[0], d[1], d[2], d[3], d[4], d[5], d[6], d[7], d[8], d[9], 0)
                if gate == _NEAR and d[10]:
                    # Neighbours left out: those on the plane of the rest (on
                    # coarse cells, else of all, if drivable) join after all,
                    # as on the general path.
                    ok, mx, my, mz, gx, gy = _regress(s, min_l2)
                    if not ok and max_g2 > 0.0:
                        rest = _sum_listed(
                            moments, i, j, 1, res, left, d[10], False, tol, 0.0, 0.0, 0.0, 0.0, 0.0
                        )
                        ok, mx, my, mz, gx, gy = _regress(_add(s, rest), min_l2)
                        ok = ok and gx * gx + gy * gy <= max_g2
                    if ok:
                        on = _sum_listed(
                            moments, i, j, 1, res, left, d[10], True, tol, mx, my, mz, gx, gy
                        )
                        s = _add(s, on)
            if not done:
                s, zr = _fuse_general(
                    moments, zmin, zmax, i, j, r, res, tol, min_l2, max_g2, plain, left
                )
            wsum = s[0]
            if wsum < min_points:
                continue
            inv = 1.0 / wsum
            mx = s[1] * inv
            my = s[2] * inv
            mz = s[3] * inv
            cov[0, k] = s[4] * inv - mx * mx
            cov[1, k] = s[5] * inv - mx * my
            cov[2, k] = s[6] * inv - mx * mz
            cov[3, k] = s[7] * inv - my * my
            cov[4, k] = s[8] * inv - my * mz
            cov[5, k] = s[9] * inv - mz * mz
            zrange[k] = zr
            cells[k] = (i - i0) * w + (j - j0)
            k += u1
    return np.int64(k)


@njit(cache=True, nogil=True, fastmath={"contract", "arcp"})
def _char_poly(a, b, c, d, e, f):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba
    """Coefficients of det(A - l I) = -l^3 + c2 l^2 - c1 l + c0."""
    m_df = d * f - e * e
    c2 = a + d + f
    c1 = (a * d - b * b) + (a * f - c * c) + m_df
    c0 = a * m_df - b * (b * f - c * e) + c * (b * e - c * d)
    return c2, c1, c0


@njit(cache=True, nogil=True, fastmath={"contract", "arcp"})
def _newton_step(l3, c2, c1, c0):  # type: ignore[no-untyped-def]  # numba kernel
    dp = (2.0 * c2 - 3.0 * l3) * l3 - c1
    pv = ((c2 - l3) * l3 - c1) * l3 + c0
    # From below p > 0 and p' < 0; rounding at the root may flip a sign: stay put.
    return max(-pv / dp, 0.0) if dp < 0.0 else 0.0


@njit(cache=True, nogil=True, fastmath={"contract", "arcp"})
def _smallest_eigenvalues(cov, k, lam):  # type: ignore[no-untyped-def]  # numba kernel
    """lam[0] = l3 (smallest), lam[1] = l2 (middle) of each covariance.

    l3 is the smallest root of p(l) = det(A - l I). On [0, l3] p is positive,
    decreasing and convex, so Newton's method from 0 climbs to l3
    monotonically, without overshoot: 2-4 steps on a planar patch (l3 << l2).
    A fixed number of steps for every cell keeps the loop branch-free (the
    closed-form cubic would cost an acos and two cos per cell); the rare cell
    with clustered eigenvalues, still moving, gets more steps after.
    """
    for q in range(k):
        c2, c1, c0 = _char_poly(cov[0, q], cov[1, q], cov[2, q], cov[3, q], cov[4, q], cov[5, q])
        l3 = 0.0
        dl = 0.0
        for _ in range(_NEWTON_STEPS):
            dl = _newton_step(l3, c2, c1, c0)
            l3 += dl
        lam[0, q] = l3
        lam[2, q] = dl
    for q in range(k):
        if lam[2, q] > 1e-8 * lam[0, q]:  # not converged yet (quadratic from here)
            c2, c1, c0 = _char_poly(
                cov[0, q], cov[1, q], cov[2, q], cov[3, q], cov[4, q], cov[5, q]
            )
            l3 = lam[0, q]
            for _ in range(_NEWTON_MAX_STEPS - _NEWTON_STEPS):
                dl = _newton_step(l3, c2, c1, c0)
                l3 += dl
                if dl <= 1e-8 * l3:
                    break
            lam[0, q] = l3
    for q in range(k):
        c2, c1, _ = _char_poly(cov[0, q], cov[1, q], cov[2, q], cov[3, q], cov[4, q], cov[5, q])
        l3 = lam[0, q]
        # l1 and l2 are the roots of t^2 - s t + p12 (from c2 and c1); the
        # form 2 p12 / (s + sqrt(.)) does not cancel when l2 is small.
        s12 = c2 - l3
        p12 = max(c1 - l3 * s12, 0.0)
        den = s12 + math.sqrt(max(s12 * s12 - 4.0 * p12, 0.0))
        lam[1, q] = 2.0 * p12 / den if den > 0.0 else 0.0


_TAN_PI_8 = math.tan(math.pi / 8)
# atan(y) = y P(y^2) on |y| <= tan(pi/8): least squares on Chebyshev nodes,
# max error 1.3e-10 rad (a float32 alpha rounds at 6e-8 near 1 rad).
_ATAN_C = (
    0.9999999970175686, -0.3333327800238572, 0.19997219660286256, -0.14226550387434578,
    0.1049362899710988, -0.058640458049409254,
)  # fmt: skip


@njit(cache=True, nogil=True, fastmath={"contract", "arcp"}, error_model="numpy", inline="always")
def _atan2_pos(h, nz):  # type: ignore[no-untyped-def]  # numba kernel
    """atan2(h, nz) for h, nz >= 0, not both 0, rad: a polynomial, a third of
    the libm call's time (which was half of writing the fit)."""
    big = max(h, nz)
    x = min(h, nz) / big  # [0, 1]
    reduce = x > _TAN_PI_8
    y = (x - 1.0) / (x + 1.0) if reduce else x  # atan(x) = pi/4 + atan(y)
    y2 = y * y
    c0, c1, c2, c3, c4, c5 = _ATAN_C
    a = y * (c0 + y2 * (c1 + y2 * (c2 + y2 * (c3 + y2 * (c4 + y2 * c5)))))
    if reduce:
        a += 0.25 * math.pi
    return 0.5 * math.pi - a if h > nz else a


@njit(cache=True, nogil=True, fastmath={"contract", "arcp"}, error_model="numpy")
def _plane_of(cov, zrange, lam, k, min_l2, extent, out, normal):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel, positional
    """out[:, q] = (alpha, rough, step) of covariance q: alpha rad, roughness
    m, step m; alpha is NaN where no plane is defined. normal[:, q] = the unit
    normal (smallest eigenvector, upward), unless normal is None (a type of
    its own to numba: that build leaves out the normalisation, a square root
    and a division per cell: alpha and step do not need it).
    Straight-line code (selects, no branches), so the compiler vectorises it
    across cells."""
    for q in range(k):
        l3 = lam[0, q]
        a, b, c, d, e, f = cov[0, q], cov[1, q], cov[2, q], cov[3, q], cov[4, q], cov[5, q]
        # The eigenvector of l3 is orthogonal to the rows of A - l3 I: take
        # the best conditioned of the three row cross products.
        r0x, r0y, r0z = a - l3, b, c
        r1x, r1y, r1z = b, d - l3, e
        r2x, r2y, r2z = c, e, f - l3
        ux = r0y * r1z - r0z * r1y
        uy = r0z * r1x - r0x * r1z
        uz = r0x * r1y - r0y * r1x
        best = ux * ux + uy * uy + uz * uz
        vx = r0y * r2z - r0z * r2y
        vy = r0z * r2x - r0x * r2z
        vz = r0x * r2y - r0y * r2x
        nv = vx * vx + vy * vy + vz * vz
        better = nv > best
        ux = vx if better else ux
        uy = vy if better else uy
        uz = vz if better else uz
        best = nv if better else best
        vx = r1y * r2z - r1z * r2y
        vy = r1z * r2x - r1x * r2z
        vz = r1x * r2y - r1y * r2x
        nv = vx * vx + vy * vy + vz * vz
        better = nv > best
        ux = vx if better else ux
        uy = vy if better else uy
        uz = vz if better else uz
        best = nv if better else best
        # A line of points (one scan ring, l2 small) fits any plane through
        # it. (&, not `and`: a load behind a branch keeps the loop scalar.)
        l2 = lam[1, q]
        ok = (best > 0.0) & (l2 >= min_l2)
        # u, oriented upward, is the normal times |u|: alpha and the tilt
        # are ratios of its components, the same for any length.
        uz_up = abs(uz)
        h = math.sqrt(ux * ux + uy * uy)
        up = uz_up > 0.0
        # = arccos(n_z) (eq. 2), better conditioned near 0
        out[0, q] = _atan2_pos(h, uz_up) if ok else np.nan
        out[1, q] = math.sqrt(max(l3, 0.0))
        # The range the plane's tilt does not explain (a vertical plane explains any).
        tilt = extent * (abs(ux) + abs(uy)) / (uz_up if up else 1.0)
        out[2, q] = max(0.0, zrange[q] - tilt) if up else 0.0
        if normal is not None:
            s = 1.0 / math.sqrt(best if ok else 1.0)
            s = -s if uz < 0.0 else s  # orient upward
            normal[0, q] = ux * s
            normal[1, q] = uy * s
            normal[2, q] = uz * s


@njit(cache=True, nogil=True)
def _scatter_fit(out, rows, cells, k, alpha, normal, step, rough):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel, positional
    """Write ``out`` and the normals ``rows`` (``_plane_of``) where a plane is
    defined; ``cells`` are flat indices into the (C-contiguous) outputs,
    written through flat views (no division by the width, no signed
    indices). rows and normal: both None for no normals."""
    alpha_f = alpha.reshape(-1)
    step_f = step.reshape(-1)
    rough_f = rough.reshape(-1)
    if normal is not None:
        normal_f = normal.reshape(-1)
    for q in range(k):
        a = out[0, q]
        if math.isnan(a):  # no plane
            continue
        o = _U(cells[q])
        alpha_f[o] = a
        rough_f[o] = out[1, q]
        step_f[o] = out[2, q]
        if normal is not None:
            o3 = o * _U(3)
            normal_f[o3] = rows[0, q]
            normal_f[o3 + _U(1)] = rows[1, q]
            normal_f[o3 + _U(2)] = rows[2, q]


def _fit_outputs(window: Window, normals: bool = True) -> tuple[F32, F32 | None, F32, F32]:
    h, w = window.shape
    return (
        np.full((h, w), np.nan, dtype=np.float32),
        np.full((h, w, 3), np.nan, dtype=np.float32) if normals else None,
        np.full((h, w), np.nan, dtype=np.float32),
        np.full((h, w), np.nan, dtype=np.float32),
    )


def refit_window(touched: Window, shape: tuple[int, int], params: SlopeParams) -> Window:
    """The cells whose fit a change to ``touched`` can alter: it grown by the radius."""
    return touched.grow(params.neighbour_radius, shape)


def fit_slope(
    moments: F64,
    zmin: F32,
    zmax: F32,
    window: Window,
    params: SlopeParams,
    *,
    resolution: float,
    normals: bool = True,
) -> SlopeFit:
    """Slope, normal, step and roughness of the cells of ``window``.

    moments, zmin, zmax: the map's layers (see ``accumulate_moments``); cells
    outside ``window`` are read as neighbours but not fitted. A cell is empty
    where ``zmax`` is -inf (the layers' fill), so a caller that clears cells
    clears all three layers. resolution: the grid's cell edge, m (needed to
    shift neighbours' moments into a cell's frame). To refresh after a scan,
    pass ``refit_window(touched, ...)``.
    A cell is fitted only if it has points of its own; its neighbours join the
    fit only if they lie on its plane (``fusion_tolerance``; module doc).
    normals: False leaves ``SlopeFit.normal`` None: the map keeps only alpha,
    step and roughness, and writing the (h, w, 3) normals it would throw
    away costs about 0.05 ms per scan.
    """
    hw = _check_layers(moments, zmin, zmax)
    _check_window(window, hw)
    _check_resolution(resolution)
    if window.empty:
        alpha, normal, step, rough = _fit_outputs(window, normals)
        return SlopeFit(window=window, alpha=alpha, normal=normal, step=step, rough=rough)
    size = window.shape[0] * window.shape[1]
    # Scratch for the cells that reach the eigen solve; np.empty leaves the
    # pages untouched, so only the used part costs anything.
    cov = np.empty((6, size))
    zrange = np.empty(size)
    cells = np.empty(size, dtype=np.int64)
    lam = np.empty((3, size))
    k = _fuse_window(
        np.ascontiguousarray(moments),
        np.ascontiguousarray(zmin),
        np.ascontiguousarray(zmax),
        window.i0,
        window.i1,
        window.j0,
        window.j1,
        float(resolution),
        int(params.neighbour_radius),
        float(params.min_points),
        fusion_tolerance(params, resolution),
        (params.min_spread_cells * resolution) ** 2,
        math.tan(params.alpha_max_rad) ** 2 if _coarse(params, resolution) else 0.0,
        cov,
        zrange,
        cells,
    )
    _smallest_eigenvalues(cov, k, lam)
    extent = (2 * params.neighbour_radius + 1) * resolution
    min_l2 = (params.min_spread_cells * resolution) ** 2
    out = np.empty((3, max(k, 1)))
    rows = np.empty((3, max(k, 1))) if normals else None
    _plane_of(cov, zrange, lam, k, min_l2, extent, out, rows)
    alpha, normal, step, rough = _fit_outputs(window, normals)
    _scatter_fit(out, rows, cells, k, alpha, normal, step, rough)
    return SlopeFit(window=window, alpha=alpha, normal=normal, step=step, rough=rough)


# ---------------------------------------------------------------- plane fit (reference)


def _shift_moments(m: F64, dx: float, dy: float) -> F64:
    """One cell's moments with x, y measured from a point (-dx, -dy) away."""
    n, sx, sy, sz, sxx, sxy, sxz, syy, syz, szz = m
    return np.array(
        [
            n,
            sx + n * dx,
            sy + n * dy,
            sz,
            sxx + 2 * dx * sx + n * dx * dx,
            sxy + dx * sy + dy * sx + n * dx * dy,
            sxz + dx * sz,
            syy + 2 * dy * sy + n * dy * dy,
            syz + dy * sz,
            szz,
        ]
    )


def _regress_reference(s: F64, min_l2: float) -> tuple[float, float, float, float, float] | None:
    """Plane ``z = mz + gx (x - mx) + gy (y - my)`` of fused moments ``s``, by least squares
    of z on (x, y); None when the points do not spread over an area (2x2 xy covariance's
    smaller eigenvalue below ``min_l2``, m^2) or are fewer than 3."""
    n = s[0]
    if n < 3:
        return None
    mx, my, mz = s[1] / n, s[2] / n, s[3] / n
    cxx = s[4] / n - mx * mx
    cxy = s[5] / n - mx * my
    cxz = s[6] / n - mx * mz
    cyy = s[7] / n - my * my
    cyz = s[8] / n - my * mz
    det = cxx * cyy - cxy * cxy
    half = 0.5 * (cxx + cyy)
    l_small = half - math.sqrt(max(half * half - det, 0.0))
    if not (l_small >= min_l2 and det > 0.0):
        return None
    gx = (cyy * cxz - cxy * cyz) / det
    gy = (cxx * cyz - cxy * cxz) / det
    return mx, my, mz, gx, gy


def _gate_reference(nbrs: list[F64], centre: int, plane: tuple[float, ...], tol: float) -> F64:
    """Sum of the neighbours whose mean height is within ``tol`` (m) of ``plane`` at their
    centroid; the centre cell always joins."""
    mx, my, mz, gx, gy = plane
    fused = np.zeros(N_MOMENTS)
    for k, m in enumerate(nbrs):
        n = m[0]
        # n * (mean z - plane at the centroid), without a division (as the fast kernel)
        dz = m[3] - n * mz - gx * (m[1] - n * mx) - gy * (m[2] - n * my)
        if k == centre or abs(dz) <= tol * n:
            fused += m
    return fused


def fit_slope_reference(
    moments: F64,
    zmin: F32,
    zmax: F32,
    window: Window,
    params: SlopeParams,
    *,
    resolution: float,
) -> SlopeFit:
    """``fit_slope`` cell by cell with ``np.linalg.eigh``: slow, obviously correct."""
    hw = _check_layers(moments, zmin, zmax)
    _check_window(window, hw)
    _check_resolution(resolution)
    alpha, normal, step, rough = _fit_outputs(window)
    assert normal is not None  # asked for
    r = params.neighbour_radius
    extent = (2 * r + 1) * resolution
    min_l2 = (params.min_spread_cells * resolution) ** 2
    tol = fusion_tolerance(params, resolution)
    for i in range(window.i0, window.i1):
        for j in range(window.j0, window.j1):
            if moments[i, j, 0] <= 0 or zmax[i, j] == -np.inf:
                continue  # no point of its own: unknown
            mean_z_centre = moments[i, j, 3] / moments[i, j, 0]
            nbrs: list[F64] = []  # the neighbours' moments in the centre cell's frame
            centre = -1
            z_lo, z_hi = math.inf, -math.inf
            for ii in range(max(0, i - r), min(hw[0], i + r + 1)):
                for jj in range(max(0, j - r), min(hw[1], j + r + 1)):
                    if zmax[ii, jj] == -np.inf:
                        continue  # never had a point
                    z_lo = min(z_lo, float(zmin[ii, jj]))
                    z_hi = max(z_hi, float(zmax[ii, jj]))
                    m = moments[ii, jj]
                    if m[0] <= 0:
                        continue
                    if (ii, jj) == (i, j):
                        centre = len(nbrs)
                    nbrs.append(_shift_moments(m, (jj - j) * resolution, (ii - i) * resolution))
            if math.isinf(tol):
                fused = np.sum(nbrs, axis=0)  # the paper's plain fusion
            else:
                # Step-aware fusion: the neighbours on the plane of the centre's own
                # points.
                plane = _regress_reference(nbrs[centre], min_l2)
                if plane is not None:
                    fused = _gate_reference(nbrs, centre, plane, tol)
                else:
                    # No plane of its own: the neighbours near its mean height, and
                    # those the plane of these (else of all) takes beside them.
                    is_near = [abs(m[3] - m[0] * mean_z_centre) <= tol * m[0] for m in nbrs]
                    fused = np.sum([m for m, k in zip(nbrs, is_near, strict=True) if k], axis=0)
                    if not all(is_near):
                        plane = _regress_reference(fused, min_l2)
                        if plane is None and _coarse(params, resolution):
                            plane = _regress_reference(np.sum(nbrs, axis=0), min_l2)
                            # A plane through everything around is a seed only if a
                            # robot could drive it (steeper: a wall beside the cell).
                            if plane is not None and math.hypot(plane[3], plane[4]) > math.tan(
                                params.alpha_max_rad
                            ):
                                plane = None
                        if plane is not None:
                            rest = [m for m, k in zip(nbrs, is_near, strict=True) if not k]
                            fused = fused + _gate_reference(rest, -1, plane, tol)
            n = fused[0]
            if n < params.min_points:
                continue
            mean = fused[1:4] / n
            sxx, sxy, sxz, syy, syz, szz = fused[4:]
            second = np.array([[sxx, sxy, sxz], [sxy, syy, syz], [sxz, syz, szz]]) / n
            cov = second - np.outer(mean, mean)
            eigval, eigvec = np.linalg.eigh(cov)
            if eigval[1] < min_l2:
                continue
            nrm = eigvec[:, 0]
            if nrm[2] < 0:
                nrm = -nrm
            o = (i - window.i0, j - window.j0)
            alpha[o] = np.arccos(np.clip(nrm[2], -1.0, 1.0))  # eq. 2
            normal[o] = nrm
            rough[o] = math.sqrt(max(eigval[0], 0.0))
            if nrm[2] > 0:
                rise = extent * (abs(nrm[0]) + abs(nrm[1])) / nrm[2]
                step[o] = max(0.0, (z_hi - z_lo) - rise)
            else:
                step[o] = 0.0
    return SlopeFit(window=window, alpha=alpha, normal=normal, step=step, rough=rough)


# ---------------------------------------------------------------- occupancy


def slope_occupancy(alpha: npt.ArrayLike, alpha_max: float) -> npt.NDArray[np.floating[Any]]:
    """``O_slope = 100 alpha / alpha_max`` clamped to [0, 100] (eq. 3); NaN stays NaN.

    alpha: rad. alpha_max: rad, > 0 (paper: 1.22). Float32 in, float32 out.
    """
    if not (math.isfinite(alpha_max) and alpha_max > 0):
        msg = f"alpha_max must be a finite angle > 0 rad, got {alpha_max!r}"
        raise ValueError(msg)
    a = np.asarray(alpha)
    dtype = a.dtype if a.dtype in (np.float32, np.float64) else np.dtype(np.float64)
    o = np.clip(100.0 * a.astype(np.float64) / alpha_max, 0.0, 100.0)  # clip keeps NaN
    return o.astype(dtype)


def _coarse(params: SlopeParams, resolution: float) -> bool:
    """Cells coarse enough that the tolerance is set by their size (a survey grid:
    sparse points, every neighbour metres away): only there may a centre without
    a plane of its own borrow the plane of all its neighbours. On fine cells
    such a centre is usually the foot of a wall, and that plane is the wall's."""
    return resolution * math.tan(params.fusion_bend_rad) > params.fusion_max_dz


def fusion_tolerance(params: SlopeParams, resolution: float) -> float:
    """Step-aware fusion's tolerance, m: ``max(fusion_max_dz, resolution tan(fusion_bend_rad))``."""
    if math.isinf(params.fusion_max_dz):
        return math.inf
    return max(params.fusion_max_dz, resolution * math.tan(params.fusion_bend_rad))
