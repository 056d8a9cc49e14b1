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

The memory holds sub-cell ranges of stepped cells only, in blocks the map
points to from a layer (so it moves with the map when the map grows). A face that goes away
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

from schemas.grid import GridSpec

__all__ = ["VerticalFilter", "VerticalFilterReference", "VerticalParams"]


@dataclass(frozen=True, kw_only=True, slots=True)
class VerticalParams:
    """mixed_dz: a cell whose points span more height than this holds a step, m.
    sub: sub-cells per cell edge. sub_dz: a sub-cell spanning more is a vertical face, m.
    min_surface_points: a sub-cell beside a face needs this many points to count as surface.
    max_memory: stepped cells remembered (12 bytes per sub-cell each); past it the
        memory starts afresh."""

    mixed_dz: float = 0.25
    sub: int = 5
    sub_dz: float = 0.12
    min_surface_points: int = 3
    max_memory: int = 200_000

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


@numba.njit(cache=True, nogil=True, inline="always")
def _sub_cell(x, y, ox, oy, fine, sub, inv_sub):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba helper
    """Sub-cell (si, sj) of world point (x, y) and its cell (si // sub, sj // sub).

    The cell without an integer division (~25 cycles, four of them per point were
    most of the kernel's time): the float quotient is within one of it and the two
    corrections make it exact (for si >= 0, the only ones used).
    """
    si = int(math.floor((y - oy) / fine))
    sj = int(math.floor((x - ox) / fine))
    i = int(si * inv_sub)
    i += 1 if (i + 1) * sub <= si else 0
    i -= 1 if i * sub > si else 0
    j = int(sj * inv_sub)
    j += 1 if (j + 1) * sub <= sj else 0
    j -= 1 if j * sub > sj else 0
    return si, sj, i, j


def _mark_py(  # noqa: PLR0917 - numba calls it positionally
    pts: npt.NDArray[np.floating[Any]],
    ox: float,
    oy: float,
    fine: float,
    zmin: npt.NDArray[np.float32],
    zmax: npt.NDArray[np.float32],
    mixed_dz: float,
    sub: int,
    sub_dz: float,
    min_pts: int,
    block: npt.NDArray[np.int32],
    plo: npt.NDArray[np.float32],
    phi: npt.NDArray[np.float32],
    pcnt: npt.NDArray[np.int32],
    used: int,
    out: npt.NDArray[np.bool_],
) -> tuple[int, int]:
    """Returns (marked, blocks used); (-1, used) when the pool is full (nothing changed)."""
    n = pts.shape[0]
    h, w = zmin.shape
    inv_sub = 1.0 / sub
    # Pass 1: each touched cell's height range, this scan joined with the map's.
    # Per point only its flat cell index (-1 outside) is kept, not four indices
    # (32 bytes a point, whose memory traffic cost more than the arithmetic that
    # recomputes them for the few points of stepped cells).
    cell = np.empty(n, np.int64)
    slo = zmin.copy()
    shi = zmax.copy()
    lo = slo.reshape(-1)
    hi = shi.reshape(-1)
    for p in range(n):
        si, sj, i, j = _sub_cell(pts[p, 0], pts[p, 1], ox, oy, fine, sub, inv_sub)
        if si < 0 or sj < 0 or i >= h or j >= w:
            cell[p] = -1
            continue
        c = i * w + j
        cell[p] = c
        z = np.float32(pts[p, 2])
        lo[c] = min(lo[c], z)
        hi[c] = max(hi[c], z)
    # The points of stepped cells, and blocks for the cells that have none yet
    # (all or nothing: a full pool changes nothing and asks for a bigger one).
    # Their sub-cells and cells go in lists of their own (only m entries are
    # written: the untouched pages of np.empty cost nothing).
    idx = np.empty(n, np.int64)
    fi = np.empty(n, np.int64)  # sub-cell row / column from the grid origin
    fj = np.empty(n, np.int64)
    cell_i = np.empty(n, np.int64)  # and the cell's
    cell_j = np.empty(n, np.int64)
    m = 0
    need = 0
    for p in range(n):
        c = cell[p]
        if c < 0:
            continue
        if hi[c] - lo[c] > mixed_dz:
            si, sj, i, j = _sub_cell(pts[p, 0], pts[p, 1], ox, oy, fine, sub, inv_sub)
            idx[m] = p
            fi[m] = si
            fj[m] = sj
            cell_i[m] = i
            cell_j[m] = j
            m += 1
            if block[i, j] == -1:
                block[i, j] = -2
                need += 1
    if used + need > plo.shape[0]:
        for q in range(m):
            if block[cell_i[q], cell_j[q]] == -2:
                block[cell_i[q], cell_j[q]] = -1
        return -1, used
    # Pass 2: remember the sub-cell height ranges of stepped cells.
    for q in range(m):
        p = idx[q]
        i = cell_i[q]
        j = cell_j[q]
        if block[i, j] == -2:
            block[i, j] = used
            used += 1
        b = block[i, j]
        k = (fi[q] - i * sub) * sub + (fj[q] - j * sub)
        z = np.float32(pts[p, 2])
        if pcnt[b, k] == 0:
            plo[b, k] = z
            phi[b, k] = z
        else:
            plo[b, k] = min(plo[b, k], z)
            phi[b, k] = max(phi[b, k], z)
        pcnt[b, k] += 1
    # Pass 3: mark the points of tall sub-cells, and of sparse ones beside them.
    marked = 0
    for q in range(m):
        p = idx[q]
        i = cell_i[q]
        j = cell_j[q]
        b = block[i, j]
        k = (fi[q] - i * sub) * sub + (fj[q] - j * sub)
        face = phi[b, k] - plo[b, k] > sub_dz
        if not face and pcnt[b, k] < min_pts:
            for di in range(-1, 2):
                for dj in range(-1, 2):
                    qi = fi[q] + di
                    qj = fj[q] + dj
                    ci = qi // sub
                    cj = qj // sub
                    if qi < 0 or qj < 0 or ci >= h or cj >= w:
                        continue
                    qb = block[ci, cj]
                    if qb < 0:
                        continue
                    qk = (qi - ci * sub) * sub + (qj - cj * sub)
                    if pcnt[qb, qk] > 0 and phi[qb, qk] - plo[qb, qk] > sub_dz:
                        face = True
        if face:
            out[p] = True
            marked += 1
    return marked, used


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
    """Marks vertical-face points scan by scan, remembering stepped cells' sub-cells.

    The memory is a pool of ``sub`` x ``sub`` blocks; the map owns a ``block``
    layer (int32, -1 = none) that says which block a cell uses, so the memory
    moves with the map when it grows.
    """

    def __init__(self, params: VerticalParams | None = None) -> None:
        self.params = params or VerticalParams()
        self.reset()

    def reset(self) -> None:
        """Forget every block (the caller clears its ``block`` layer to -1)."""
        n = self.params.sub * self.params.sub
        self._lo = np.zeros((1024, n), np.float32)
        self._hi = np.zeros((1024, n), np.float32)
        self._cnt = np.zeros((1024, n), np.int32)
        self._used = 0

    @property
    def remembered(self) -> int:
        """Stepped cells in memory."""
        return self._used

    @property
    def nbytes(self) -> int:
        """Bytes the sub-cell memory takes."""
        return self._lo.nbytes + self._hi.nbytes + self._cnt.nbytes

    def compact(self, block: npt.NDArray[np.int32]) -> None:
        """Keep only the blocks ``block`` (the map's layer) still points to.

        After the map's window slid, cells that left it no longer need their
        sub-cell memory: the kept blocks are renumbered 0..k-1 (``block`` is
        rewritten in place) and the pool shrinks to fit, so the memory follows
        the resident window rather than the whole drive.
        """
        if block.dtype != np.int32:
            msg = f"block must be the map's int32 layer, got {block.dtype}"
            raise ValueError(msg)
        ref = block >= 0
        keep = np.unique(block[ref])
        remap = np.full(max(self._used, 1), -1, np.int32)
        remap[keep] = np.arange(keep.size, dtype=np.int32)
        block[ref] = remap[block[ref]]
        size = 1024
        while size < 2 * keep.size:
            size *= 2
        size = min(max(size, keep.size), max(self.params.max_memory, keep.size))
        for name in ("_lo", "_hi", "_cnt"):
            old = getattr(self, name)
            new = np.zeros((size, old.shape[1]), old.dtype)
            new[: keep.size] = old[keep]
            setattr(self, name, new)
        self._used = int(keep.size)

    def mark(
        self,
        points_w: npt.ArrayLike,
        spec: GridSpec,
        zmin: npt.NDArray[np.float32],
        zmax: npt.NDArray[np.float32],
        block: npt.NDArray[np.int32],
    ) -> npt.NDArray[np.bool_]:
        """(N,) True for points on vertical faces.

        points_w: (N, 3+) metres, world frame. zmin/zmax: the map's height range
        per cell before this scan (``spec.shape``; +inf/-inf where empty).
        block: the map's block layer, updated in place. Points outside ``spec``
        are never marked.
        """
        pts = _check(points_w)
        _check_layers(spec, zmin, zmax)
        if block.shape != spec.shape or block.dtype != np.int32:
            msg = f"block must be an int32 layer of the grid's shape {spec.shape}"
            raise ValueError(msg)
        out = np.zeros(pts.shape[0], dtype=np.bool_)
        if pts.shape[0] == 0:
            return out
        p = self.params
        zlo = np.ascontiguousarray(zmin, dtype=np.float32)
        zhi = np.ascontiguousarray(zmax, dtype=np.float32)
        fresh = False
        while True:
            marked, used = _mark(
                pts, spec.origin_x, spec.origin_y, spec.resolution / p.sub, zlo, zhi,
                p.mixed_dz, p.sub, p.sub_dz, p.min_surface_points, block,
                self._lo, self._hi, self._cnt, self._used, out,
            )  # fmt: skip
            if marked >= 0:
                self._used = used
                return out
            if self._lo.shape[0] >= self.params.max_memory:
                if fresh:  # one scan steps on more cells than the memory holds
                    return out
                self.reset()
                block[...] = -1
                fresh = True
                continue
            grow = min(2 * self._lo.shape[0], self.params.max_memory)
            for name in ("_lo", "_hi", "_cnt"):
                old = getattr(self, name)
                new = np.zeros((grow, old.shape[1]), old.dtype)
                new[: old.shape[0]] = old
                setattr(self, name, new)


class VerticalFilterReference:
    """The same with Python dicts keyed on the world sub-cell lattice: the readable spec."""

    def __init__(self, params: VerticalParams | None = None) -> None:
        self.params = params or VerticalParams()
        self._range: dict[tuple[int, int], list[float]] = {}  # world (si, sj) -> [lo, hi, n]

    def mark(
        self,
        points_w: npt.ArrayLike,
        spec: GridSpec,
        zmin: npt.NDArray[np.float32],
        zmax: npt.NDArray[np.float32],
        block: npt.NDArray[np.int32] | None = None,
    ) -> npt.NDArray[np.bool_]:
        pts = _check(points_w)
        _check_layers(spec, zmin, zmax)
        p = self.params
        fine = spec.resolution / p.sub
        out = np.zeros(pts.shape[0], dtype=np.bool_)
        si = np.floor((pts[:, 1] - spec.origin_y) / fine).astype(np.int64)
        sj = np.floor((pts[:, 0] - spec.origin_x) / fine).astype(np.int64)
        ci, cj = si // p.sub, sj // p.sub
        inside = (si >= 0) & (sj >= 0) & (ci < spec.height) & (cj < spec.width)
        # World-anchored keys: the grid's origin lies on the cell lattice.
        oi = round(spec.origin_y / fine)
        oj = round(spec.origin_x / fine)
        cells: dict[tuple[int, int], list[int]] = {}
        for n in np.flatnonzero(inside):
            cells.setdefault((int(ci[n]), int(cj[n])), []).append(int(n))
        stepped = np.zeros(pts.shape[0], dtype=np.bool_)
        for (i, j), members in cells.items():
            z = pts[members, 2].astype(np.float32)
            lo = min(float(z.min()), float(zmin[i, j]))
            hi = max(float(z.max()), float(zmax[i, j]))
            if hi - lo > p.mixed_dz:
                stepped[members] = True
        for n in np.flatnonzero(stepped):
            k = (int(si[n]) + oi, int(sj[n]) + oj)
            zf = float(np.float32(pts[n, 2]))
            r = self._range.get(k)
            if r is None:
                self._range[k] = [zf, zf, 1.0]
            else:
                r[0], r[1], r[2] = min(r[0], zf), max(r[1], zf), r[2] + 1

        def tall(key: tuple[int, int]) -> bool:
            r = self._range.get(key)
            return r is not None and r[1] - r[0] > p.sub_dz

        for n in np.flatnonzero(stepped):
            k = (int(si[n]) + oi, int(sj[n]) + oj)
            face = tall(k)
            if not face and self._range[k][2] < p.min_surface_points:
                face = any(tall((k[0] + a, k[1] + b)) for a in (-1, 0, 1) for b in (-1, 0, 1))
            out[n] = face
        return out
