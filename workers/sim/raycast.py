"""Ray casting against the ground plane and the ramps (convex wedges).

Each wedge is the intersection of six half-spaces ``n . p <= c`` (top, high
end, the two sides, low end, bottom; outward unit normals, world frame). A
ray ``o + t d`` enters a convex solid at the largest ``t`` over the planes it
crosses inwards (``n . d < 0``) and leaves at the smallest over those it
crosses outwards; it hits when it enters before it leaves (slab clipping).

Two fast kernels, float32, which clip each wedge only against the rays that
can reach it:

* :func:`cast_camera` -- the rays inside the wedge's projected bounding box
  (the perspective image of a convex solid is the convex hull of its
  projected vertices, after clipping it at the near plane);
* :func:`cast_lidar` -- the beams and columns inside a conservative
  elevation/azimuth window (from a bounding circle of the wedge seen from
  above, in the sensor frame).

Both grids of rays separate by row and column (:class:`RayGrid`), so a
plane's ``n . d`` over a block of rays is one broadcast product and sum, not
a dot product per ray.

:func:`cast_rays_reference` is the obviously-correct version: float64, every
ray against every solid. Tests hold the fast kernels to it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from workers.sim.terrain import NO_RAMP, Terrain

__all__ = [
    "FACE_BOTTOM",
    "FACE_GROUND",
    "FACE_HIGH",
    "FACE_LEFT",
    "FACE_LOW",
    "FACE_NONE",
    "FACE_RIGHT",
    "FACE_TOP",
    "NEAR",
    "Intrinsics",
    "RayGrid",
    "RayHits",
    "Wedges",
    "camera_grid",
    "cast_camera",
    "cast_lidar",
    "cast_rays_reference",
    "lidar_rays",
]

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

# Face ids of a hit. Wedge faces are 1 + their plane index in `Wedges.planes`.
FACE_NONE = -1
FACE_GROUND = 0
FACE_TOP = 1
FACE_HIGH = 2  # vertical face at the high edge (local +x)
FACE_RIGHT = 3  # vertical side at local -y
FACE_LEFT = 4  # vertical side at local +y
FACE_LOW = 5  # degenerate (zero height): never hit, kept so the solid is closed
FACE_BOTTOM = 6

NEAR = 0.01
"""Smallest ray parameter that counts as a hit (m of depth or range): the
sensor is never inside a surface."""

# Vertex order of a wedge: bottom b0..b3 (counter-clockwise from the low
# right corner), then the two high top corners t1 (over b1), t2 (over b2).
_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [1, 4], [2, 5], [4, 5], [0, 4], [3, 5]])


class Intrinsics(NamedTuple):
    """Pinhole intrinsics, pixels. Pixel ``(u, v)`` (integers at pixel centres,
    OpenCV) looks along ``((u - cx) / fx, (v - cy) / fy, 1)`` in the optical frame."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def rays(self) -> F32:
        """``(H, W, 3)`` optical-frame ray directions with z = 1, so a ray's ``t`` is depth."""
        u = (np.arange(self.width, dtype=np.float64) - self.cx) / self.fx
        v = (np.arange(self.height, dtype=np.float64) - self.cy) / self.fy
        d = np.empty((self.height, self.width, 3), dtype=np.float32)
        d[..., 0] = u[None, :]
        d[..., 1] = v[:, None]
        d[..., 2] = 1.0
        return d


def lidar_rays(elevation: F64, azimuth: F64) -> F32:
    """``(B, C, 3)`` unit sensor-frame directions of beams at ``elevation`` (rad,
    ascending) and columns at ``azimuth`` (rad, counter-clockwise from +x)."""
    ce, se = np.cos(elevation)[:, None], np.sin(elevation)[:, None]
    d = np.empty((elevation.size, azimuth.size, 3), dtype=np.float32)
    d[..., 0] = ce * np.cos(azimuth)[None, :]
    d[..., 1] = ce * np.sin(azimuth)[None, :]
    d[..., 2] = np.broadcast_to(se, (elevation.size, azimuth.size))
    return d


@dataclass(frozen=True, slots=True, kw_only=True)
class Wedges:
    """The ramps as convex solids, world frame.

    planes: ``(K, 6, 4)`` float64 ``[nx, ny, nz, c]``, inside where ``n . p <= c``,
        in the order top, high, right, left, low, bottom.
    vertices: ``(K, 6, 3)`` float64 corners (see ``_EDGES``).
    material: ``(K,)`` material ids. ground_material: the ground plane's material id.
    """

    planes: F64
    vertices: F64
    material: npt.NDArray[np.int16]
    ground_material: int

    @classmethod
    def from_terrain(cls, terrain: Terrain) -> Wedges:
        k = terrain.n_ramps
        planes = np.zeros((k, 6, 4))
        verts = np.zeros((k, 6, 3))
        for i in range(k):
            ex, ey = terrain.axis[i]
            cx, cy = terrain.center[i]
            hl, hw = terrain.half_length[i], terrain.half_width[i]
            s, co = math.sin(terrain.slope[i]), math.cos(terrain.slope[i])
            eu = np.array([ex, ey, 0.0])
            ev = np.array([-ey, ex, 0.0])
            c = np.array([cx, cy, 0.0])
            # Top: z <= (u + hl) tan(slope), scaled by cos(slope) to a unit normal.
            top_n = np.array([-s * ex, -s * ey, co])
            planes[i, 0] = [*top_n, s * (hl - eu @ c)]
            planes[i, 1] = [*eu, hl + eu @ c]
            planes[i, 2] = [*(-ev), hw - ev @ c]
            planes[i, 3] = [*ev, hw + ev @ c]
            planes[i, 4] = [*(-eu), hl - eu @ c]
            planes[i, 5] = [0.0, 0.0, -1.0, 0.0]
            h = 2 * hl * terrain.tan_slope[i]
            b = [c - hl * eu - hw * ev, c + hl * eu - hw * ev, c + hl * eu + hw * ev]
            b.append(c - hl * eu + hw * ev)
            verts[i, :4] = b
            verts[i, 4] = b[1] + [0.0, 0.0, h]
            verts[i, 5] = b[2] + [0.0, 0.0, h]
        return cls(
            planes=planes,
            vertices=verts,
            material=terrain.material.copy(),
            ground_material=terrain.ground_material,
        )

    @property
    def n(self) -> int:
        return int(self.planes.shape[0])

    def face_normals(self) -> F64:
        """``(K * 6 + 1, 3)`` outward normal of face ``f`` of wedge ``k`` at row
        ``1 + 6 k + (f - 1)``; row 0 is the ground ``(0, 0, 1)``."""
        return np.concatenate([[[0.0, 0.0, 1.0]], self.planes[:, :, :3].reshape(-1, 3)])


@dataclass(frozen=True, slots=True, kw_only=True)
class RayHits:
    """What each ray hit (all arrays the rays' shape).

    t: ray parameter of the hit (depth for camera rays, range for unit LiDAR
       rays), ``inf`` where nothing was hit.
    material: material id, -1 for no hit. ramp: ramp index, ``NO_RAMP`` for
       ground or no hit. face: ``FACE_*``.
    """

    t: npt.NDArray[np.floating]
    material: npt.NDArray[np.int16]
    ramp: npt.NDArray[np.int16]
    face: npt.NDArray[np.int8]

    @property
    def hit(self) -> npt.NDArray[np.bool_]:
        out: npt.NDArray[np.bool_] = self.face != FACE_NONE
        return out

    def normal_row(self) -> npt.NDArray[np.intp]:
        """Row of :meth:`Wedges.face_normals` for each hit (0 for ground and misses)."""
        row = 1 + 6 * self.ramp.astype(np.intp) + (self.face.astype(np.intp) - 1)
        out: npt.NDArray[np.intp] = np.where(self.ramp >= 0, row, 0)
        return out


@dataclass(frozen=True, slots=True)
class RayGrid:
    """World directions of a ``(B, C)`` grid of rays that separate by row and column:
    ``d[i, j] = p[i] * q[j] + s[i]`` (so ``n . d`` is an outer product plus a
    column, two cheap broadcasts instead of a dot product per ray).

    Camera (rows v, columns u): ``p = 1``, ``q = x_u R[:, 0]``, ``s = y_v R[:, 1] + R[:, 2]``.
    LiDAR (beams e, columns a): ``p = cos e``, ``q = cos a R[:, 0] + sin a R[:, 1]``,
    ``s = sin e R[:, 2]``.
    """

    p: F32  # (B,)
    q: F32  # (C, 3)
    s: F32  # (B, 3)

    def dot(self, n: F64, rows: slice, cols: slice | npt.NDArray[np.intp]) -> F32:
        """``n . d`` over a block of rays, ``(rows, cols)`` shaped."""
        qn = self.q[cols] @ n.astype(np.float32)
        sn = self.s[rows] @ n.astype(np.float32)
        out: F32 = self.p[rows, None] * qn[None, :] + sn[:, None]
        return out

    def component(self, axis: int) -> F32:
        """One world component of every direction, ``(B, C)``."""
        out: F32 = self.p[:, None] * self.q[None, :, axis] + self.s[:, None, axis]
        return out


def _ground_hits(o_z: float, grid: RayGrid, t_min: float) -> F32:
    """Parameter of each ray's crossing of z = 0 (inf where it does not reach it)."""
    d_z = grid.component(2)
    if o_z <= 0.0:
        return np.full(d_z.shape, np.inf, dtype=np.float32)
    with np.errstate(divide="ignore", over="ignore"):
        t = np.float32(-o_z) / d_z
    ok = (d_z < 0) & (t > t_min)
    return np.where(ok, t, np.float32(np.inf)).astype(np.float32)


def _clip(
    planes: F64,
    origin: F64,
    grid: RayGrid,
    rows: slice,
    cols: slice | npt.NDArray[np.intp],
    *,
    t_min: float,
) -> tuple[F32, npt.NDArray[np.int8]]:
    """Slab clipping of a block of rays from ``origin`` against one convex solid.

    A ray from outside can only enter through planes whose half-space does not
    hold the origin (``c - n.o < 0``), and must cross each of them inwards;
    planes that hold the origin can only be exits. Splitting the planes so
    (on the origin, once per block) halves the work per ray.

    Returns the entry parameter (inf for a miss) and the entry face (``FACE_*``).
    """
    num = planes[:, 3] - planes[:, :3] @ origin  # >= 0: the origin is inside that half-space
    t_in: F32 | None = None
    t_out: F32 | None = None
    face: npt.NDArray[np.int8] | None = None
    ok: npt.NDArray[np.bool_] | None = None
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for k in range(planes.shape[0]):
            nd = grid.dot(planes[k, :3], rows, cols)
            t = np.float32(num[k]) / nd
            if num[k] < 0:
                enters = nd < 0
                ok = enters if ok is None else ok & enters
                if t_in is None or face is None:
                    t_in = t
                    face = np.full(t.shape, k + 1, dtype=np.int8)
                else:
                    later = t > t_in
                    t_in = np.where(later, t, t_in)
                    face = np.where(later, np.int8(k + 1), face)
            else:
                exit_t = np.where(nd > 0, t, np.float32(np.inf))
                t_out = exit_t if t_out is None else np.minimum(t_out, exit_t)
    if t_in is None or face is None or ok is None:  # origin inside the solid: sees out
        shape = np.broadcast_shapes((*grid.p[rows].shape, 1), (1, grid.q[cols].shape[0]))
        return np.full(shape, np.inf, dtype=np.float32), np.full(shape, FACE_NONE, np.int8)
    hit = ok & (t_in > t_min)
    if t_out is not None:
        hit &= t_in <= t_out
    return np.where(hit, t_in, np.float32(np.inf)).astype(np.float32), np.where(
        hit, face, np.int8(FACE_NONE)
    ).astype(np.int8)


def _cast_grid(
    wedges: Wedges,
    origin: F64,
    grid: RayGrid,
    windows: list[tuple[int, slice, slice | npt.NDArray[np.intp]]],
) -> RayHits:
    shape = (grid.p.shape[0], grid.q.shape[0])
    t = _ground_hits(float(origin[2]), grid, NEAR)
    ground = np.isfinite(t)
    mat = np.where(ground, wedges.ground_material, -1).astype(np.int16)
    ramp = np.full(shape, NO_RAMP, dtype=np.int16)
    face = np.where(ground, FACE_GROUND, FACE_NONE).astype(np.int8)
    for k, rows, cols in windows:
        t_k, f_k = _clip(wedges.planes[k], origin, grid, rows, cols, t_min=NEAR)
        closer = t_k < t[rows, cols]
        if not closer.any():
            continue
        t[rows, cols] = np.where(closer, t_k, t[rows, cols])
        mat[rows, cols] = np.where(closer, wedges.material[k], mat[rows, cols])
        ramp[rows, cols] = np.where(closer, k, ramp[rows, cols])
        face[rows, cols] = np.where(closer, f_k, face[rows, cols])
    return RayHits(t=t, material=mat, ramp=ramp, face=face)


def _image_box(vertices: F64, T_c_w: F64, cam: Intrinsics) -> tuple[int, int, int, int] | None:
    """Pixel rows ``[v0, v1)`` and columns ``[u0, u1)`` that can see a convex solid."""
    p = vertices @ T_c_w[:3, :3].T + T_c_w[:3, 3]
    z = p[:, 2]
    front = z >= NEAR
    if not front.any():
        return None
    pts = [p[front]]
    a, b = p[_EDGES[:, 0]], p[_EDGES[:, 1]]
    za, zb = a[:, 2], b[:, 2]
    cross = (za - NEAR) * (zb - NEAR) < 0
    if cross.any():
        s = (NEAR - za[cross]) / (zb[cross] - za[cross])
        pts.append(a[cross] + s[:, None] * (b[cross] - a[cross]))
    q = np.concatenate(pts)
    u = cam.fx * q[:, 0] / q[:, 2] + cam.cx
    v = cam.fy * q[:, 1] / q[:, 2] + cam.cy
    # One pixel of margin on each side absorbs float32 rounding at the silhouette.
    u0 = max(0, math.floor(u.min()) - 1)
    u1 = min(cam.width, math.ceil(u.max()) + 2)
    v0 = max(0, math.floor(v.min()) - 1)
    v1 = min(cam.height, math.ceil(v.max()) + 2)
    if u0 >= u1 or v0 >= v1:
        return None
    return v0, v1, u0, u1


def camera_grid(T_w_c: F64, cam: Intrinsics) -> RayGrid:
    """The world directions of :meth:`Intrinsics.rays` at pose ``T_w_c``, separated."""
    R = np.asarray(T_w_c[:3, :3], dtype=np.float64)
    x = (np.arange(cam.width) - cam.cx) / cam.fx
    y = (np.arange(cam.height) - cam.cy) / cam.fy
    return RayGrid(
        p=np.ones(cam.height, dtype=np.float32),
        q=(x[:, None] * R[:, 0]).astype(np.float32),
        s=(y[:, None] * R[:, 1] + R[:, 2]).astype(np.float32),
    )


def cast_camera(wedges: Wedges, T_w_c: F64, cam: Intrinsics) -> RayHits:
    """Cast every pixel's ray (see :meth:`Intrinsics.rays`) of a pinhole camera at ``T_w_c``.

    Args:
        T_w_c: 4x4 camera optical frame (x right, y down, z forward) -> world.

    Returns:
        ``(H, W)`` hits; ``t`` is the z-depth in metres (float32).
    """
    o = np.asarray(T_w_c[:3, 3], dtype=np.float64)
    grid = camera_grid(T_w_c, cam)
    T_c_w = np.linalg.inv(T_w_c).astype(np.float64)
    windows: list[tuple[int, slice, slice | npt.NDArray[np.intp]]] = []
    for k in range(wedges.n):
        box = _image_box(wedges.vertices[k], T_c_w, cam)
        if box is not None:
            windows.append((k, slice(box[0], box[1]), slice(box[2], box[3])))
    return _cast_grid(wedges, o, grid, windows)


def _lidar_window(
    vertices: F64, T_l_w: F64, elevation: F64, n_cols: int
) -> tuple[slice, slice | npt.NDArray[np.intp]] | None:
    """Beams and columns that can see a convex solid (conservative)."""
    p = vertices @ T_l_w[:3, :3].T + T_l_w[:3, 3]
    xy = p[:, :2]
    mid = (xy.min(axis=0) + xy.max(axis=0)) / 2
    radius = float(np.linalg.norm(xy - mid, axis=1).max()) + 1e-6
    dist = float(np.linalg.norm(mid))
    r_min, r_max = max(0.0, dist - radius), dist + radius
    z_lo, z_hi = float(p[:, 2].min()), float(p[:, 2].max())
    # atan2(z, r) grows with z; with r it falls for z > 0 and grows for z < 0.
    el_hi = math.atan2(z_hi, r_min if z_hi > 0 else r_max)
    el_lo = math.atan2(z_lo, r_min if z_lo < 0 else r_max)
    r0 = max(0, int(np.searchsorted(elevation, el_lo, side="left")) - 1)
    r1 = min(elevation.size, int(np.searchsorted(elevation, el_hi, side="right")) + 1)
    if r0 >= r1:
        return None
    if radius >= dist:
        return slice(r0, r1), slice(None)
    half = math.asin(radius / dist)
    step = 2 * math.pi / n_cols
    centre = math.atan2(float(mid[1]), float(mid[0]))
    j0 = math.floor((centre - half) / step) - 1
    j1 = math.ceil((centre + half) / step) + 2
    if j1 - j0 >= n_cols:
        return slice(r0, r1), slice(None)
    if j0 >= 0 and j1 <= n_cols:
        return slice(r0, r1), slice(j0, j1)
    cols: npt.NDArray[np.intp] = np.arange(j0, j1) % n_cols
    return slice(r0, r1), cols


def cast_lidar(wedges: Wedges, T_w_l: F64, elevation: F64, azimuth: F64) -> RayHits:
    """Cast a spinning LiDAR's rays (see :func:`lidar_rays`) at pose ``T_w_l``.

    Args:
        elevation: ``(B,)`` the beams' elevations, rad, ascending.
        azimuth: ``(C,)`` the columns' azimuths, rad: ``2 pi j / C`` for column ``j``.

    Returns:
        ``(B, C)`` hits; ``t`` is the range in metres (float32).
    """
    R = np.asarray(T_w_l[:3, :3], dtype=np.float64)
    o = np.asarray(T_w_l[:3, 3], dtype=np.float64)
    grid = RayGrid(
        p=np.cos(elevation).astype(np.float32),
        q=(np.cos(azimuth)[:, None] * R[:, 0] + np.sin(azimuth)[:, None] * R[:, 1]).astype(
            np.float32
        ),
        s=(np.sin(elevation)[:, None] * R[:, 2]).astype(np.float32),
    )
    T_l_w = np.linalg.inv(T_w_l).astype(np.float64)
    windows: list[tuple[int, slice, slice | npt.NDArray[np.intp]]] = []
    for k in range(wedges.n):
        win = _lidar_window(wedges.vertices[k], T_l_w, elevation, azimuth.size)
        if win is not None:
            windows.append((k, *win))
    return _cast_grid(wedges, o, grid, windows)


def cast_rays_reference(
    wedges: Wedges, origin: npt.ArrayLike, dirs: npt.ArrayLike, *, t_min: float = NEAR
) -> RayHits:
    """The obviously-correct caster: float64, every ray against the ground and every wedge.

    Args:
        origin: ``(3,)`` world position of the rays' common origin, m.
        dirs: ``(..., 3)`` world directions (any length; ``t`` is in their units).
    """
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(dirs, dtype=np.float64)
    shape = d.shape[:-1]
    d = d.reshape(-1, 3)
    t = np.full(d.shape[0], np.inf)
    mat = np.full(d.shape[0], -1, dtype=np.int16)
    ramp = np.full(d.shape[0], NO_RAMP, dtype=np.int16)
    face = np.full(d.shape[0], FACE_NONE, dtype=np.int8)
    if o[2] > 0:
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            tg = -o[2] / d[:, 2]
        g = (d[:, 2] < 0) & (tg > t_min)
        t[g], mat[g], face[g] = tg[g], wedges.ground_material, FACE_GROUND
    for k in range(wedges.n):
        n, c = wedges.planes[k, :, :3], wedges.planes[k, :, 3]
        nd = d @ n.T
        num = c - n @ o
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            tk = num / nd
        t_in = np.where(nd < 0, tk, -np.inf)
        f = np.argmax(t_in, axis=1)
        t_enter = t_in.max(axis=1)
        t_exit = np.where(nd > 0, tk, np.inf).min(axis=1)
        blocked = ((nd == 0) & (num < 0)).any(axis=1)
        h = (t_enter <= t_exit) & (t_enter > t_min) & ~blocked & (t_enter < t)
        t[h], mat[h], ramp[h], face[h] = t_enter[h], wedges.material[k], k, f[h] + 1
    return RayHits(
        t=t.reshape(shape),
        material=mat.reshape(shape),
        ramp=ramp.reshape(shape),
        face=face.reshape(shape),
    )
