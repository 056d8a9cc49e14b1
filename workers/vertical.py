"""Points on vertical faces, found scan by scan so they do not tilt the cells beside them.

Beyond the paper. A plane fitted to a 0.25 m cell that borders a wall (a
ramp's side face, a kerb, a box) takes in the wall's points, which a LiDAR
samples densely because the face looks at it. A handful among a hundred
ground points is enough: three returns 0.6 m up at the cell's edge tilt its
plane by ~20 degrees. Measured on the simulated arena with perfect
perception, the ring of cells around the ramps carried 76 % of the squared
error of the whole map.

The test is local and cheap, and only runs where a cell holds a step (its
points, in this scan or any earlier one, span more than ``mixed_dz``). There
the points are binned into ``sub`` x ``sub`` sub-cells (5 cm at the
defaults) whose height range is remembered across scans. A sub-cell whose
points span more than ``sub_dz`` is a slice of a vertical face: its points
are marked, and so are those of a sparse sub-cell (fewer than
``min_surface_points``) beside it — one stray return off a face has no
spread of its own. A drivable surface rises at most 5 cm * tan(alpha_max)
within a sub-cell, so a sloped ramp top is never marked; a face taller than
``sub_dz`` always is, once a few scans have seen it.

The memory is a sparse map of the sub-cells of stepped cells only, keyed on
the world lattice (so it survives the map growing). A face that goes away
leaves its 5 cm strip excluded until :meth:`VerticalFilter.reset`.

What this does not do: a flat-topped box keeps its top, so a slope-only cost
sees a flat cell there. The step layer (``zmax - zmin`` of all points, faces
included) is what reports the box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, cast

import numba
import numpy as np
import numpy.typing as npt
from numba import types
from numba.typed import Dict

from schemas.grid import GridSpec

__all__ = ["VerticalFilter", "VerticalFilterReference", "VerticalParams"]


@dataclass(frozen=True, kw_only=True, slots=True)
class VerticalParams:
    """mixed_dz: a cell whose points span more height than this holds a step, m.
    sub: sub-cells per cell edge. sub_dz: a sub-cell spanning more is a vertical face, m.
    min_surface_points: a sub-cell beside a face needs this many points to count as surface.
    max_memory: sub-cells remembered; past it the memory starts afresh."""

    mixed_dz: float = 0.25
    sub: int = 5
    sub_dz: float = 0.12
    min_surface_points: int = 3
    max_memory: int = 2_000_000

    def __post_init__(self) -> None:
        for name in ("mixed_dz", "sub_dz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                msg = f"VerticalParams.{name} must be finite and > 0 m, got {v!r}"
                raise ValueError(msg)
        if not (isinstance(self.sub, int) and 1 <= self.sub <= 16):
            msg = f"VerticalParams.sub must be an integer in [1, 16], got {self.sub!r}"
            raise ValueError(msg)
        for name in ("min_surface_points", "max_memory"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                msg = f"VerticalParams.{name} must be an integer >= 1, got {v!r}"
                raise ValueError(msg)


def _mark_py(  # noqa: PLR0917 - numba calls it positionally
    pts: npt.NDArray[np.floating[Any]],
    ox: float,
    oy: float,
    res: float,
    zmin: npt.NDArray[np.float32],
    zmax: npt.NDArray[np.float32],
    mixed_dz: float,
    sub: int,
    sub_dz: float,
    min_pts: int,
    lo: Any,
    hi: Any,
    cnt: Any,
    out: npt.NDArray[np.bool_],
) -> int:
    n = pts.shape[0]
    h, w = zmin.shape
    cell = np.full(n, -1, np.int64)
    slo_c: dict[int, float] = {}
    shi_c: dict[int, float] = {}
    # Pass 1: each touched cell's height range, this scan joined with the map's.
    for p in range(n):
        j = int(math.floor((pts[p, 0] - ox) / res))
        i = int(math.floor((pts[p, 1] - oy) / res))
        if i < 0 or i >= h or j < 0 or j >= w:
            continue
        c = i * w + j
        cell[p] = c
        z = pts[p, 2]
        if c in slo_c:
            slo_c[c] = min(slo_c[c], z)
            shi_c[c] = max(shi_c[c], z)
        else:
            slo_c[c] = min(z, float(zmin[i, j]))
            shi_c[c] = max(z, float(zmax[i, j]))
    fine = res / sub
    # Sub-cell keys on the world lattice, so they survive the map growing;
    # non-negative for |x|, |y| below ~100 km at 5 cm.
    off = 2147483648
    span = 2 * off
    # Pass 2: remember the sub-cell height ranges of stepped cells.
    for p in range(n):
        c = cell[p]
        if c < 0 or shi_c[c] - slo_c[c] <= mixed_dz:
            continue
        si = int(math.floor(pts[p, 1] / fine))
        sj = int(math.floor(pts[p, 0] / fine))
        k = (si + off) * span + (sj + off)
        z = pts[p, 2]
        if k in lo:
            lo[k] = min(lo[k], z)
            hi[k] = max(hi[k], z)
            cnt[k] += 1
        else:
            lo[k] = z
            hi[k] = z
            cnt[k] = 1
    # Pass 3: mark the points of tall sub-cells, and of sparse ones beside them.
    marked = 0
    for p in range(n):
        c = cell[p]
        if c < 0 or shi_c[c] - slo_c[c] <= mixed_dz:
            continue
        si = int(math.floor(pts[p, 1] / fine))
        sj = int(math.floor(pts[p, 0] / fine))
        k = (si + off) * span + (sj + off)
        face = hi[k] - lo[k] > sub_dz
        if not face and cnt[k] < min_pts:
            for di in range(-1, 2):
                for dj in range(-1, 2):
                    q = (si + di + off) * span + (sj + dj + off)
                    if q in lo and hi[q] - lo[q] > sub_dz:
                        face = True
        if face:
            out[p] = True
            marked += 1
    return marked


_mark = cast("Any", numba.njit(cache=True, nogil=True)(_mark_py))


def _check(points_w: npt.ArrayLike) -> npt.NDArray[np.float64]:
    pts = np.asarray(points_w)
    if pts.ndim != 2 or pts.shape[1] < 3:
        msg = f"points_w must be (N, 3+), got shape {pts.shape}"
        raise ValueError(msg)
    return np.ascontiguousarray(pts[:, :3], dtype=np.float64)


def _check_layers(spec: GridSpec, zmin: npt.NDArray[Any], zmax: npt.NDArray[Any]) -> None:
    if zmin.shape != spec.shape or zmax.shape != spec.shape:
        msg = f"zmin/zmax must have the grid's shape {spec.shape}, got {zmin.shape}/{zmax.shape}"
        raise ValueError(msg)


class VerticalFilter:
    """Marks vertical-face points scan by scan, remembering stepped cells' sub-cells."""

    def __init__(self, params: VerticalParams | None = None) -> None:
        self.params = params or VerticalParams()
        self.reset()

    def reset(self) -> None:
        self._lo = Dict.empty(key_type=types.int64, value_type=types.float64)
        self._hi = Dict.empty(key_type=types.int64, value_type=types.float64)
        self._cnt = Dict.empty(key_type=types.int64, value_type=types.int64)

    @property
    def remembered(self) -> int:
        """Sub-cells in memory."""
        return len(self._lo)

    def mark(
        self,
        points_w: npt.ArrayLike,
        spec: GridSpec,
        zmin: npt.NDArray[np.float32],
        zmax: npt.NDArray[np.float32],
    ) -> npt.NDArray[np.bool_]:
        """(N,) True for points on vertical faces.

        points_w: (N, 3+) metres, world frame. zmin/zmax: the map's height range
        per cell before this scan (``spec.shape``; +inf/-inf where empty).
        Points outside ``spec`` are never marked.
        """
        pts = _check(points_w)
        _check_layers(spec, zmin, zmax)
        out = np.zeros(pts.shape[0], dtype=np.bool_)
        if pts.shape[0] == 0:
            return out
        if len(self._lo) > self.params.max_memory:
            self.reset()
        p = self.params
        zlo = np.ascontiguousarray(zmin, dtype=np.float32)
        zhi = np.ascontiguousarray(zmax, dtype=np.float32)
        _mark(
            pts, spec.origin_x, spec.origin_y, spec.resolution, zlo, zhi,
            p.mixed_dz, p.sub, p.sub_dz, p.min_surface_points, self._lo, self._hi, self._cnt, out,
        )  # fmt: skip
        return out


class VerticalFilterReference:
    """The same with Python dicts and numpy group-bys: the readable specification."""

    def __init__(self, params: VerticalParams | None = None) -> None:
        self.params = params or VerticalParams()
        self._range: dict[tuple[int, int], list[float]] = {}  # (si, sj) -> [lo, hi, count]

    def mark(
        self,
        points_w: npt.ArrayLike,
        spec: GridSpec,
        zmin: npt.NDArray[np.float32],
        zmax: npt.NDArray[np.float32],
    ) -> npt.NDArray[np.bool_]:
        pts = _check(points_w)
        _check_layers(spec, zmin, zmax)
        p = self.params
        out = np.zeros(pts.shape[0], dtype=np.bool_)
        i, j = spec.world_to_cell(pts[:, :2])
        inside = spec.contains(i, j)
        stepped = np.zeros(pts.shape[0], dtype=np.bool_)
        cells: dict[tuple[int, int], list[int]] = {}
        for n in np.flatnonzero(inside):
            cells.setdefault((int(i[n]), int(j[n])), []).append(int(n))
        for (ci, cj), members in cells.items():
            z = pts[members, 2]
            lo = min(float(z.min()), float(zmin[ci, cj]))
            hi = max(float(z.max()), float(zmax[ci, cj]))
            if hi - lo > p.mixed_dz:
                stepped[members] = True
        fine = spec.resolution / p.sub
        si = np.floor(pts[:, 1] / fine).astype(np.int64)
        sj = np.floor(pts[:, 0] / fine).astype(np.int64)
        for n in np.flatnonzero(stepped):
            k = (int(si[n]), int(sj[n]))
            zf = float(pts[n, 2])
            r = self._range.get(k)
            if r is None:
                self._range[k] = [zf, zf, 1.0]
            else:
                r[0], r[1], r[2] = min(r[0], zf), max(r[1], zf), r[2] + 1

        def tall(key: tuple[int, int]) -> bool:
            r = self._range.get(key)
            return r is not None and r[1] - r[0] > p.sub_dz

        for n in np.flatnonzero(stepped):
            k = (int(si[n]), int(sj[n]))
            face = tall(k)
            if not face and self._range[k][2] < p.min_surface_points:
                face = any(tall((k[0] + a, k[1] + b)) for a in (-1, 0, 1) for b in (-1, 0, 1))
            out[n] = face
        return out
