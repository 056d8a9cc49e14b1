"""Friction from segmented RGB-D frames, and its fusion into the global map.

METHOD.md §2-3, the paper's eqs. 4-10:

* eqs. 4-5: a pixel (u, v) with depth z back-projects to the camera optical
  frame (x right, y down, z forward) as ``x = (u - cx) z / fx``,
  ``y = (v - cy) z / fy``. Here ``u`` is the column index and ``v`` the row
  index, taken at the pixel *centre*: pixel ``[v, u]`` of the depth image is
  the point ``(u, v)`` of the OpenCV pinhole model, whose principal point
  ``(cx, cy)`` is also in pixel-centre coordinates (``cx = (W - 1) / 2`` for a
  centred sensor, as in TUM's 319.5 for 640 columns).
* eq. 6: ``p_w = T_w_c p_c``.
* eq. 7: ``O_f = 1 + 99 mu / mu_max``.
* eqs. 8-9: ``w = c_old^2 / (c_old^2 + c_new^2)``, ``O = w O_old + (1 - w) O_new``.
* eq. 10: ``c = c_old c_new / (c_old c_new + (1 - c_old)(1 - c_new))``,
  confidences clamped to ``[eps, 1 - eps]`` so a cell never locks at 0 or 1.

Depth: float metres; ``0`` and NaN mean "no return" (RealSense, ROS
``32FC1``) and are skipped; negative or infinite depth is a caller bug and
raises ``ValueError``.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import numba
import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec
from workers.grid import Window

__all__ = [
    "CameraIntrinsics",
    "FrictionObservation",
    "FrictionParams",
    "backproject",
    "depth_edges",
    "depth_to_metres",
    "friction_mu",
    "friction_occupancy",
    "fuse_confidence",
    "fuse_friction",
    "fuse_value",
    "project_masks",
    "project_masks_reference",
]

FloatArray = npt.NDArray[np.floating[Any]]

# A rigid transform's rotation is orthonormal to this tolerance; anything
# looser is a scaled or sheared matrix, i.e. a bug upstream.
_RIGID_TOL = 1e-4


@dataclass(frozen=True, kw_only=True, slots=True)
class FrictionParams:
    """Parameters of projection (eqs. 4-6) and fusion (eqs. 7-10).

    mu_max: highest anticipated friction coefficient (eq. 7), dimensionless.
    d_max: pixels at or beyond this depth are not projected, metres (paper: 10).
    conf_eps: confidences are clamped to ``[conf_eps, 1 - conf_eps]``.
    pixel_stride: project every n-th pixel along u and v (1 = all pixels).
    min_pixels: a cell needs at least this many pixels of its winning
        material in one frame to be observed.
    surface_tol: when a surface height per cell is given (the LiDAR map), a
        projected point more than this far above or below it is not on the
        drivable surface of that cell (a ramp's side wall, a post) and is
        dropped, metres. Beyond the paper: without it, the many pixels of a
        vertical face seen from the side paint its material onto the ground
        cell beside it.
    depth_edge_rel: pixels within ``depth_edge_px`` of a depth discontinuity
        (two 4-neighbours whose depths differ by more than this fraction of
        the nearer one) are not projected; None projects them (the paper).
        Beyond the paper: a mask that bleeds a pixel or two across an
        occlusion edge (SAM's masks do, and so do the simulator's) puts the
        near surface's material on the far one, metres behind: a snow ramp's
        mask painted snow onto the OSB ramp 4 m beyond its top, and that
        first, wrong label stuck (docs/DESIGN.md, "Mask bleed at depth edges").
    depth_edge_px: how far from a depth discontinuity pixels are dropped, pixels.
    """

    mu_max: float = 1.5
    d_max: float = 10.0
    conf_eps: float = 0.02
    pixel_stride: int = 1
    min_pixels: int = 1
    surface_tol: float = 0.1
    depth_edge_rel: float | None = None
    depth_edge_px: int = 2

    def __post_init__(self) -> None:
        if not (math.isfinite(self.mu_max) and self.mu_max > 0):
            msg = f"FrictionParams.mu_max must be finite and > 0, got {self.mu_max!r}"
            raise ValueError(msg)
        if not (math.isfinite(self.d_max) and self.d_max > 0):
            msg = f"FrictionParams.d_max must be finite and > 0 m, got {self.d_max!r}"
            raise ValueError(msg)
        if not (0 < self.conf_eps < 0.5):
            msg = f"FrictionParams.conf_eps must be in (0, 0.5), got {self.conf_eps!r}"
            raise ValueError(msg)
        if not (math.isfinite(self.surface_tol) and self.surface_tol > 0):
            msg = f"FrictionParams.surface_tol must be finite and > 0 m, got {self.surface_tol!r}"
            raise ValueError(msg)
        for name in ("pixel_stride", "min_pixels"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                msg = f"FrictionParams.{name} must be an integer >= 1, got {v!r}"
                raise ValueError(msg)
        if self.depth_edge_rel is not None and not (
            math.isfinite(self.depth_edge_rel) and self.depth_edge_rel > 0
        ):
            msg = f"FrictionParams.depth_edge_rel must be finite and > 0, got {self.depth_edge_rel}"
            raise ValueError(msg)
        v = self.depth_edge_px
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            msg = f"FrictionParams.depth_edge_px must be an integer >= 0, got {v!r}"
            raise ValueError(msg)


@dataclass(frozen=True, kw_only=True, slots=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the depth image (no distortion: rectified depth).

    fx, fy: focal lengths, pixels. cx, cy: principal point, pixels, in
    pixel-centre coordinates (column, row). width, height: image size, pixels.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            v = getattr(self, name)
            if not math.isfinite(v):
                msg = f"CameraIntrinsics.{name} must be finite, got {v!r}"
                raise ValueError(msg)
        for name in ("fx", "fy"):
            if getattr(self, name) <= 0:
                msg = f"CameraIntrinsics.{name} must be > 0 pixels, got {getattr(self, name)!r}"
                raise ValueError(msg)
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                msg = f"CameraIntrinsics.{name} must be an integer >= 1, got {v!r}"
                raise ValueError(msg)

    @classmethod
    def from_matrix(cls, K: npt.ArrayLike, width: int, height: int) -> CameraIntrinsics:
        """From a row-major 3x3 camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``."""
        k = np.asarray(K, dtype=np.float64)
        if k.shape != (3, 3):
            msg = f"camera matrix K must be 3x3, got shape {k.shape}"
            raise ValueError(msg)
        if k[0, 1] != 0 or k[1, 0] != 0 or not np.array_equal(k[2], [0.0, 0.0, 1.0]):
            msg = (
                "camera matrix K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew); "
                f"got {k.tolist()} (a column-major matrix needs transposing first)"
            )
            raise ValueError(msg)
        return cls(
            fx=float(k[0, 0]),
            fy=float(k[1, 1]),
            cx=float(k[0, 2]),
            cy=float(k[1, 2]),
            width=int(width),
            height=int(height),
        )

    @property
    def matrix(self) -> npt.NDArray[np.float64]:
        """The row-major 3x3 camera matrix K."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )


@dataclass(frozen=True, slots=True)
class FrictionObservation:
    """One frame's friction evidence: at most one observation per grid cell.

    cell_i, cell_j: (M,) int64 row and column of the observed cells.
    material: (M,) int64 index into the frame's K masks (the material with
        the most pixels in the cell; ties go to the higher-confidence mask).
    confidence: (M,) float32, that mask's confidence, as given (unclamped).
    pixels: (M,) int32, pixels of the winning material in the cell.
    window: the cells touched (``Window.none()`` when M == 0).
    n_masks: K, the number of masks of the frame.
    """

    cell_i: npt.NDArray[np.int64]
    cell_j: npt.NDArray[np.int64]
    material: npt.NDArray[np.int64]
    confidence: npt.NDArray[np.float32]
    pixels: npt.NDArray[np.int32]
    window: Window
    n_masks: int

    @property
    def size(self) -> int:
        return int(self.cell_i.shape[0])

    @staticmethod
    def empty(n_masks: int) -> FrictionObservation:
        return FrictionObservation(
            cell_i=np.zeros(0, np.int64),
            cell_j=np.zeros(0, np.int64),
            material=np.zeros(0, np.int64),
            confidence=np.zeros(0, np.float32),
            pixels=np.zeros(0, np.int32),
            window=Window.none(),
            n_masks=n_masks,
        )


# ---------------------------------------------------------------- eq. 7


def _as_float(a: npt.ArrayLike) -> FloatArray:
    """A float array view of ``a``; float32 stays float32, anything else becomes float64."""
    arr = np.asarray(a)
    if np.issubdtype(arr.dtype, np.floating):
        return arr
    return arr.astype(np.float64)


def friction_occupancy(mu: npt.ArrayLike, mu_max: float = 1.5) -> FloatArray:
    """Eq. 7: ``O_f = 1 + 99 mu / mu_max`` in [1, 100]; mu clipped to [0, mu_max]. NaN stays NaN."""
    out: FloatArray = 1.0 + 99.0 * np.clip(_as_float(mu), 0.0, mu_max) / mu_max
    return out


def friction_mu(o: npt.ArrayLike, mu_max: float = 1.5) -> FloatArray:
    """Inverse of eq. 7: ``mu = (O_f - 1) / 99 * mu_max``; O clipped to [1, 100]. NaN stays NaN."""
    out: FloatArray = (np.clip(_as_float(o), 1.0, 100.0) - 1.0) / 99.0 * mu_max
    return out


# ---------------------------------------------------------------- eqs. 8-10


def fuse_value(
    o_old: npt.ArrayLike, c_old: npt.ArrayLike, o_new: npt.ArrayLike, c_new: npt.ArrayLike
) -> FloatArray:
    """Eqs. 8-9, elementwise: ``w = c_old^2/(c_old^2 + c_new^2)``, ``w O_old + (1-w) O_new``.

    Where ``o_old`` is NaN (an unknown cell) the result is ``o_new``.
    Confidences are used as given: clamp them first (``fuse_friction`` does).
    """
    oo, co = _as_float(o_old), _as_float(c_old)
    on, cn = _as_float(o_new), _as_float(c_new)
    co2 = co * co
    w = co2 / (co2 + cn * cn)
    fused = w * oo + (1.0 - w) * on
    out: FloatArray = np.where(np.isnan(oo), on, fused)
    return out


def fuse_confidence(c_old: npt.ArrayLike, c_new: npt.ArrayLike, eps: float = 0.02) -> FloatArray:
    """Eq. 10, elementwise, with inputs and output clamped to ``[eps, 1 - eps]``.

    ``c = c_old c_new / (c_old c_new + (1 - c_old)(1 - c_new))`` is Bayes'
    rule for two independent binary observations; it is symmetric in its
    arguments, so the order of fusion does not matter. Where ``c_old`` is NaN
    the result is the clamped ``c_new``.
    """
    lo, hi = eps, 1.0 - eps
    co_raw = _as_float(c_old)
    co = np.clip(co_raw, lo, hi)
    cn = np.clip(_as_float(c_new), lo, hi)
    num = co * cn
    c = np.clip(num / (num + (1.0 - co) * (1.0 - cn)), lo, hi)
    out: FloatArray = np.where(np.isnan(co_raw), cn, c)
    return out


def fuse_friction(  # noqa: PLR0917 - the positional contract of docs/DESIGN.md
    fric_o: npt.NDArray[np.float32],
    fric_c: npt.NDArray[np.float32],
    material: npt.NDArray[np.int16],
    fric_t: npt.NDArray[np.float64],
    obs: FrictionObservation,
    mu_of: npt.ArrayLike,
    material_id_of: npt.ArrayLike,
    stamp_s: float,
    params: FrictionParams = FrictionParams(),
) -> Window:
    """Fuse one frame's observation into the map's friction layers, in place.

    fric_o: (H, W) O_ftot in [1, 100], NaN unknown. fric_c: (H, W) confidence.
    material: (H, W) canonical material id, -1 unknown. fric_t: (H, W) last
    update time, s. obs: from :func:`project_masks` on the same grid.
    mu_of: (K,) friction coefficient of each of the frame's masks.
    material_id_of: (K,) canonical material id of each mask.
    stamp_s: the frame's time, s.

    An unknown cell takes the new value and (clamped) confidence; a known cell
    is fused by eqs. 8-10. The cell's ``material`` becomes the observed one
    when the new observation carries at least the weight of the stored value
    (``c_new >= c_old``, i.e. ``w <= 1/2`` in eq. 9): the id follows whichever
    side dominates the fused value. Returns the window touched.
    """
    shape = fric_o.shape
    for name, arr in (("fric_c", fric_c), ("material", material), ("fric_t", fric_t)):
        if arr.shape != shape:
            msg = f"{name} has shape {arr.shape}, fric_o has {shape}"
            raise ValueError(msg)
    mu = np.asarray(mu_of, dtype=np.float64).reshape(-1)
    ids = np.asarray(material_id_of).reshape(-1)
    if mu.shape[0] != obs.n_masks or ids.shape[0] != obs.n_masks:
        msg = (
            f"mu_of ({mu.shape[0]}) and material_id_of ({ids.shape[0]}) must have one entry "
            f"per mask of the observation ({obs.n_masks})"
        )
        raise ValueError(msg)
    if not np.all(np.isfinite(mu)) or np.any(mu < 0) or np.any(mu > params.mu_max):
        msg = f"mu_of must be finite and in [0, {params.mu_max}], got {mu.tolist()}"
        raise ValueError(msg)
    if not np.issubdtype(ids.dtype, np.integer):
        msg = f"material_id_of must be integers, got dtype {ids.dtype}"
        raise ValueError(msg)
    if not math.isfinite(stamp_s):
        msg = f"stamp_s must be finite, got {stamp_s!r}"
        raise ValueError(msg)
    if obs.size == 0:
        return Window.none()
    w = obs.window
    if w.i1 > shape[0] or w.j1 > shape[1]:
        msg = f"observation window {w} lies outside the layers of shape {shape}"
        raise ValueError(msg)

    ci, cj, k = obs.cell_i, obs.cell_j, obs.material
    # One observation per cell per frame, so fancy-index writes never collide.
    o_old = fric_o[ci, cj].astype(np.float64)
    c_old = fric_c[ci, cj].astype(np.float64)
    o_new = friction_occupancy(mu[k], params.mu_max)
    c_new = np.clip(obs.confidence.astype(np.float64), params.conf_eps, 1.0 - params.conf_eps)
    unknown = np.isnan(o_old) | np.isnan(c_old)
    c_old_k = np.where(unknown, np.nan, np.clip(c_old, params.conf_eps, 1.0 - params.conf_eps))
    o_old_k = np.where(unknown, np.nan, o_old)

    fric_o[ci, cj] = fuse_value(o_old_k, c_old_k, o_new, c_new)
    fric_c[ci, cj] = fuse_confidence(c_old_k, c_new, params.conf_eps)
    take_new = unknown | (c_new >= c_old_k)
    new_ids = ids[k].astype(material.dtype)
    material[ci, cj] = np.where(take_new, new_ids, material[ci, cj])
    fric_t[ci, cj] = stamp_s
    return w


# ---------------------------------------------------------------- eqs. 4-6


def depth_to_metres(raw: npt.ArrayLike, units_per_metre: float) -> npt.NDArray[np.float32]:
    """An integer depth image (e.g. uint16, TUM: 5000 per metre) to float32 metres; 0 stays 0."""
    a = np.asarray(raw)
    if not np.issubdtype(a.dtype, np.integer):
        msg = f"raw depth must be an integer image, got dtype {a.dtype}"
        raise ValueError(msg)
    if not (math.isfinite(units_per_metre) and units_per_metre > 0):
        msg = f"units_per_metre must be > 0, got {units_per_metre!r}"
        raise ValueError(msg)
    return (a.astype(np.float32) / np.float32(units_per_metre)).astype(np.float32)


def _check_depth(depth: npt.ArrayLike, intr: CameraIntrinsics) -> npt.NDArray[np.floating[Any]]:
    d = np.asarray(depth)
    if not np.issubdtype(d.dtype, np.floating):
        msg = (
            f"depth must be a float image in metres, got dtype {d.dtype} "
            "(convert raw units with depth_to_metres)"
        )
        raise ValueError(msg)
    if d.shape != (intr.height, intr.width):
        msg = (
            f"depth has shape {d.shape}, the intrinsics say "
            f"(height, width) = ({intr.height}, {intr.width})"
        )
        raise ValueError(msg)
    if np.any(d < 0):
        msg = "depth has negative values (0 or NaN mean no return; negative is invalid)"
        raise ValueError(msg)
    if np.any(np.isinf(d)):
        msg = "depth has infinite values (0 or NaN mean no return; inf is invalid)"
        raise ValueError(msg)
    return d


def _check_pose(T_w_c: npt.ArrayLike) -> npt.NDArray[np.float64]:
    T = np.asarray(T_w_c, dtype=np.float64)
    if T.shape != (4, 4):
        msg = f"T_w_c must be a 4x4 matrix, got shape {T.shape}"
        raise ValueError(msg)
    if not np.all(np.isfinite(T)):
        msg = "T_w_c has non-finite entries"
        raise ValueError(msg)
    R = T[:3, :3]
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]) or not np.allclose(
        R.T @ R, np.eye(3), atol=_RIGID_TOL
    ):
        msg = "T_w_c must be a rigid transform (orthonormal rotation, last row [0, 0, 0, 1])"
        raise ValueError(msg)
    return T


def _check_surface(
    surface_z: npt.NDArray[np.floating[Any]] | None, spec: GridSpec
) -> npt.NDArray[np.floating[Any]] | None:
    if surface_z is None:
        return None
    a = np.asarray(surface_z)
    if a.shape != spec.shape:
        msg = f"surface_z must have the grid's shape {spec.shape}, got {a.shape}"
        raise ValueError(msg)
    return a


def _check_masks(
    masks: npt.ArrayLike, confidences: npt.ArrayLike, shape: tuple[int, ...]
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.float64]]:
    m = np.asarray(masks)
    if m.ndim != 3 or m.shape[1:] != shape:
        msg = f"masks must be (K, H, W) = (K, {shape[0]}, {shape[1]}), got shape {m.shape}"
        raise ValueError(msg)
    if m.dtype != np.bool_:
        msg = f"masks must be bool, got dtype {m.dtype}"
        raise ValueError(msg)
    c = np.asarray(confidences, dtype=np.float64)
    if c.shape != (m.shape[0],):
        msg = f"confidences must be ({m.shape[0]},), one per mask, got shape {c.shape}"
        raise ValueError(msg)
    if not np.all((c >= 0) & (c <= 1)):
        msg = f"confidences must be in [0, 1], got {c.tolist()}"
        raise ValueError(msg)
    return m, c


def depth_edges(depth: npt.NDArray[np.floating[Any]], rel: float, px: int) -> npt.NDArray[np.bool_]:
    """Pixels within ``px`` pixels of a depth discontinuity, (H, W) bool.

    A discontinuity lies between two 4-neighbours with valid depths (finite,
    > 0) that differ by more than ``rel`` times the nearer one: relative,
    because a surface seen at a grazing angle grows in depth with range (flat
    ground 10 m ahead of a camera 0.8 m up: ~12 % per row at fy = 107 px,
    ~3 % at 430), and an occlusion edge jumps far more (a ramp's top edge at
    6 m against the ground 10 m behind it: 70 %). Both pixels of a pair are
    marked (a mask may bleed either way), then the marks are dilated by ``px``
    (the segmenter's boundary error). A no-return pixel marks nothing.
    """
    z = np.asarray(depth, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        zv = np.where(np.isfinite(z) & (z > 0), z, np.float32(np.nan))
        edge = np.zeros(zv.shape, dtype=np.uint8)
        # Across columns, then across rows; both pixels of a jumping pair are marked.
        jump = np.abs(zv[:, :-1] - zv[:, 1:]) > np.float32(rel) * np.fmin(zv[:, :-1], zv[:, 1:])
        edge[:, :-1] |= jump
        edge[:, 1:] |= jump
        jump = np.abs(zv[:-1] - zv[1:]) > np.float32(rel) * np.fmin(zv[:-1], zv[1:])  # NaN: False
        edge[:-1] |= jump
        edge[1:] |= jump
    if px > 0 and edge.any():
        import cv2

        kernel = np.ones((2 * px + 1, 2 * px + 1), dtype=np.uint8)
        edge = np.asarray(cv2.dilate(edge, kernel), dtype=np.uint8)
    return edge.view(np.bool_)


def _without_depth_edges(
    d: npt.NDArray[np.floating[Any]], params: FrictionParams
) -> npt.NDArray[np.floating[Any]]:
    """``d`` with the pixels near depth discontinuities set to no return (0)."""
    if params.depth_edge_rel is None:
        return d
    edge = depth_edges(d, params.depth_edge_rel, params.depth_edge_px)
    if not edge.any():
        return d
    out = d.copy()
    out[edge] = 0
    return out


def backproject(
    depth: npt.ArrayLike,
    intrinsics: CameraIntrinsics,
    *,
    d_max: float = 10.0,
    pixel_stride: int = 1,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Eqs. 4-5 for every pixel with ``0 < z < d_max`` (on the stride lattice).

    Returns ``(points_c, rows, cols)``: (N, 3) float64 points in the camera
    optical frame, metres, and the (N,) pixel rows (v) and columns (u).
    """
    d = _check_depth(depth, intrinsics)
    if isinstance(pixel_stride, bool) or not isinstance(pixel_stride, int) or pixel_stride < 1:
        msg = f"pixel_stride must be an integer >= 1, got {pixel_stride!r}"
        raise ValueError(msg)
    rows, cols = np.mgrid[0 : d.shape[0] : pixel_stride, 0 : d.shape[1] : pixel_stride]
    v, u = rows.ravel(), cols.ravel()
    z = d[v, u].astype(np.float64)
    ok = (z > 0) & (z < d_max)  # NaN fails both
    v, u, z = v[ok], u[ok], z[ok]
    x = (u - intrinsics.cx) * z / intrinsics.fx
    y = (v - intrinsics.cy) * z / intrinsics.fy
    return np.stack([x, y, z], axis=1), v.astype(np.int64), u.astype(np.int64)


def project_masks_reference(  # noqa: PLR0917 - the positional contract of docs/DESIGN.md
    masks: npt.ArrayLike,
    confidences: npt.ArrayLike,
    depth: npt.ArrayLike,
    intrinsics: CameraIntrinsics,
    T_w_c: npt.ArrayLike,
    spec: GridSpec,
    params: FrictionParams = FrictionParams(),
    *,
    surface_z: npt.NDArray[np.floating[Any]] | None = None,
) -> FrictionObservation:
    """Slow, obvious :func:`project_masks`: float64, per-pixel winner, a Counter per cell."""
    T = _check_pose(T_w_c)
    d = _without_depth_edges(_check_depth(depth, intrinsics), params)
    m, conf = _check_masks(masks, confidences, d.shape)
    surf = _check_surface(surface_z, spec)
    n_masks = m.shape[0]
    pts_c, rows, cols = backproject(
        d, intrinsics, d_max=params.d_max, pixel_stride=params.pixel_stride
    )
    pts_w = pts_c @ T[:3, :3].T + T[:3, 3]
    ci, cj = spec.world_to_cell(pts_w[:, :2])
    counts: dict[tuple[int, int], Counter[int]] = {}
    for n in range(pts_w.shape[0]):
        i, j = int(ci[n]), int(cj[n])
        if not (0 <= i < spec.height and 0 <= j < spec.width):
            continue
        if surf is not None and abs(pts_w[n, 2] - surf[i, j]) > params.surface_tol:
            continue  # NaN (no surface known) compares False: kept
        best = -1
        for k in range(n_masks):
            if m[k, rows[n], cols[n]] and (best < 0 or conf[k] > conf[best]):
                best = k
        if best >= 0:
            counts.setdefault((i, j), Counter())[best] += 1
    out_i: list[int] = []
    out_j: list[int] = []
    out_k: list[int] = []
    out_n: list[int] = []
    for (i, j), ctr in sorted(counts.items()):
        # Most pixels wins; a tie goes to the higher-confidence mask, then the lower index.
        k, n = max(ctr.items(), key=lambda kn: (kn[1], conf[kn[0]], -kn[0]))
        if n >= params.min_pixels:
            out_i.append(i)
            out_j.append(j)
            out_k.append(k)
            out_n.append(n)
    return _observation(
        ci=np.array(out_i, np.int64),
        cj=np.array(out_j, np.int64),
        k=np.array(out_k, np.int64),
        n=np.array(out_n, np.int32),
        conf=conf,
        n_masks=n_masks,
    )


def _observation(
    *,
    ci: npt.NDArray[np.int64],
    cj: npt.NDArray[np.int64],
    k: npt.NDArray[np.int64],
    n: npt.NDArray[np.int32],
    conf: npt.NDArray[np.float64],
    n_masks: int,
) -> FrictionObservation:
    if ci.shape[0] == 0:
        return FrictionObservation.empty(n_masks)
    window = Window(int(ci.min()), int(ci.max()) + 1, int(cj.min()), int(cj.max()) + 1)
    return FrictionObservation(
        cell_i=ci,
        cell_j=cj,
        material=k,
        confidence=conf[k].astype(np.float32),
        pixels=n,
        window=window,
        n_masks=n_masks,
    )


def _count_pixels_py(  # noqa: PLR0917 - numba calls it positionally
    masks: npt.NDArray[np.bool_],
    by_conf: npt.NDArray[np.int64],
    depth: npt.NDArray[np.floating[Any]],
    rj_u: npt.NDArray[np.float64],
    rj_v: npt.NDArray[np.float64],
    aj: float,
    ri_u: npt.NDArray[np.float64],
    ri_v: npt.NDArray[np.float64],
    ai: float,
    d_max: float,
    stride: int,
    hh: int,
    ww: int,
    counts: npt.NDArray[np.int32],
    rz_u: npt.NDArray[np.float64],
    rz_v: npt.NDArray[np.float64],
    cam_z: float,
    surf: npt.NDArray[np.float32],
    tol: float,
) -> None:
    """One pass over the pixels: winning mask, cell in the box, count (K, hh*ww).

    Compiled by numba (~2 ms for 848x480 here; the same steps as whole-frame
    numpy passes took 5-6 ms). Arithmetic is float64, as in the reference.
    """
    n_masks = masks.shape[0]
    for v in range(0, depth.shape[0], stride):
        cj = rj_v[v]
        ci = ri_v[v]
        for u in range(0, depth.shape[1], stride):
            z = float(depth[v, u])
            if not (z > 0.0 and z < d_max):  # NaN fails too
                continue
            lab = -1
            for n in range(n_masks):
                if masks[by_conf[n], v, u]:
                    lab = by_conf[n]
                    break
            if lab < 0:
                continue
            fj = aj + z * (rj_u[u] + cj)
            if not (fj >= 0.0 and fj < ww):
                continue
            fi = ai + z * (ri_u[u] + ci)
            if not (fi >= 0.0 and fi < hh):
                continue
            cell = int(fi) * ww + int(fj)
            if tol > 0.0:
                dz = cam_z + z * (rz_u[u] + rz_v[v]) - surf[cell]
                if dz > tol or dz < -tol:  # NaN surface: both False, kept
                    continue
            counts[lab, cell] += 1


_count_pixels = cast(
    "Callable[..., None]",
    numba.njit(cache=True, nogil=True, boundscheck=False)(_count_pixels_py),
)


def project_masks(  # noqa: PLR0917 - the positional contract of docs/DESIGN.md
    masks: npt.ArrayLike,
    confidences: npt.ArrayLike,
    depth: npt.ArrayLike,
    intrinsics: CameraIntrinsics,
    T_w_c: npt.ArrayLike,
    spec: GridSpec,
    params: FrictionParams = FrictionParams(),
    *,
    surface_z: npt.NDArray[np.floating[Any]] | None = None,
) -> FrictionObservation:
    """Project a frame's material masks into grid cells (eqs. 4-6), one observation per cell.

    masks: (K, H, W) bool, one per material prompt. confidences: (K,) in [0, 1].
    depth: (H, W) float metres along the optical axis; 0 / NaN = no return.
    intrinsics: of the depth image. T_w_c: (4, 4) camera optical frame -> world.
    spec: the grid; points outside it are dropped. surface_z: optional (H, W)
    height of each cell's drivable surface, metres (NaN = unknown); points
    farther than ``params.surface_tol`` from it are dropped.

    Pixels with ``0 < z < d_max`` are projected. Where masks overlap, the
    higher-confidence mask wins the pixel (ties: the lower index). In each
    cell the material with the most pixels wins (ties: the higher-confidence
    mask); cells with fewer than ``params.min_pixels`` such pixels are dropped.

    Fast path: a per-frame ray table (one row and one column vector per
    axis) and a single compiled pass over the pixels that picks the winning
    mask, the cell and counts into a (K, cells) table of the box the frame
    can reach; whole-frame numpy passes were 2-3x slower. It matches
    :func:`project_masks_reference` (float64 both) except, in principle, for
    a point within rounding of a cell edge.
    """
    T = _check_pose(T_w_c)
    d = _without_depth_edges(_check_depth(depth, intrinsics), params)
    m, conf = _check_masks(masks, confidences, d.shape)
    surf = _check_surface(surface_z, spec)
    n_masks = m.shape[0]
    if n_masks == 0:
        return FrictionObservation.empty(0)
    s = params.pixel_stride
    by_conf = np.argsort(-conf, kind="stable")  # descending; ties: lower index first

    # Rays of the pixel lattice in world axes, scaled to cells: the fractional
    # cell index of pixel (v, u) at depth z is a + z * (r_u[u] + r_v[v])
    # (eq. 6 divided by the resolution, the grid origin folded into a).
    # Every valid point lies within d_max * max|ray| of the camera, which
    # bounds the window of cells one frame can touch; counting is over that
    # box only, whatever the map's size.
    R = T[:3, :3]
    res = spec.resolution
    rx = (np.arange(intrinsics.width, dtype=np.float64) - intrinsics.cx) / intrinsics.fx
    ry = (np.arange(intrinsics.height, dtype=np.float64) - intrinsics.cy) / intrinsics.fy
    reach = params.d_max * math.sqrt(1.0 + float(np.max(rx * rx)) + float(np.max(ry * ry))) / res
    cam_j = (T[0, 3] - spec.origin_x) / res
    cam_i = (T[1, 3] - spec.origin_y) / res
    box = Window(
        int(np.clip(math.floor(cam_i - reach), 0, spec.height)),
        int(np.clip(math.floor(cam_i + reach) + 1, 0, spec.height)),
        int(np.clip(math.floor(cam_j - reach), 0, spec.width)),
        int(np.clip(math.floor(cam_j + reach) + 1, 0, spec.width)),
    )
    if box.empty:
        return FrictionObservation.empty(n_masks)
    hh, ww = box.shape
    ncell = hh * ww
    counts = np.zeros((n_masks, ncell), dtype=np.int32)
    if surf is None:
        box_surf = np.zeros(1, dtype=np.float32)
        tol = 0.0
    else:
        box_surf = np.ascontiguousarray(surf[box.slices], dtype=np.float32).ravel()
        tol = params.surface_tol
    _count_pixels(
        m,
        by_conf.astype(np.int64),
        d,
        R[0, 0] * rx / res,
        (R[0, 1] * ry + R[0, 2]) / res,
        cam_j - box.j0,
        R[1, 0] * rx / res,
        (R[1, 1] * ry + R[1, 2]) / res,
        cam_i - box.i0,
        params.d_max,
        s,
        hh,
        ww,
        counts,
        R[2, 0] * rx,
        R[2, 1] * ry + R[2, 2],
        float(T[2, 3]),
        box_surf,
        tol,
    )

    # Most pixels wins; scanning the masks by descending confidence and
    # replacing only on a strictly larger count gives ties to the more
    # confident mask (then the lower index: the sort is stable).
    best = np.full(ncell, by_conf[0], dtype=np.int64)
    nbest = counts[by_conf[0]].copy()
    for k in by_conf[1:]:
        more = counts[k] > nbest
        best[more] = k
        np.maximum(nbest, counts[k], out=nbest)
    cells = np.flatnonzero(nbest >= params.min_pixels)
    k = best[cells]
    return _observation(
        ci=(cells // ww + box.i0).astype(np.int64),
        cj=(cells % ww + box.j0).astype(np.int64),
        k=k,
        n=nbest[cells].astype(np.int32),
        conf=conf,
        n_masks=n_masks,
    )
