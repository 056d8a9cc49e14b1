"""The arena's surface, analytically: height, slope, normal and material at any (x, y).

The surface is the ground plane ``z = 0`` plus each ramp's top face over the
ramp's footprint (scenes reject overlapping footprints, so at most one ramp
owns a point; a point on a shared edge goes to the lower ramp index). A
point on a footprint's boundary belongs to the ramp: the wedge's vertical
faces have no horizontal extent.

Everything is float64 and vectorised over arrays of query points; the values
are the analytic ones (the slope of a ramp cell is ``radians(slope_deg)``,
not a number recovered from a normal), so ground truth can be compared
exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from workers.sim.scene import Scene

__all__ = ["NO_RAMP", "Surface", "Terrain"]

NO_RAMP = -1
"""Ramp index of a point on the bare ground."""

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True, kw_only=True)
class Surface:
    """The surface at a set of query points (all arrays the query's shape ``S``).

    z: height, m, world frame. alpha: slope angle, rad, in [0, pi/2).
    normal: ``S + (3,)`` upward unit normal, world frame.
    material: material id (the scene's). ramp: ramp index or ``NO_RAMP``.
    """

    z: F64
    alpha: F64
    normal: F64
    material: npt.NDArray[np.int16]
    ramp: npt.NDArray[np.int16]


@dataclass(frozen=True, slots=True, kw_only=True)
class Terrain:
    """The ramps of a scene as arrays (``K`` ramps), world frame, metres and radians.

    center: ``(K, 2)``. axis: ``(K, 2)`` unit vector of ascent (the ramp's local +x).
    half_length, half_width, slope, tan_slope: ``(K,)``.
    material: ``(K,)`` material ids. ground_material: the ground's material id.
    """

    center: F64
    axis: F64
    half_length: F64
    half_width: F64
    slope: F64
    tan_slope: F64
    material: npt.NDArray[np.int16]
    ground_material: int

    @classmethod
    def from_scene(cls, scene: Scene) -> Terrain:
        ramps = scene.ramps
        yaw = np.array([r.yaw for r in ramps], dtype=np.float64)
        slope = np.array([r.slope for r in ramps], dtype=np.float64)
        return cls(
            center=np.array([r.center for r in ramps], dtype=np.float64).reshape(-1, 2),
            axis=np.stack([np.cos(yaw), np.sin(yaw)], axis=-1).reshape(-1, 2),
            half_length=np.array([r.length / 2 for r in ramps], dtype=np.float64),
            half_width=np.array([r.width / 2 for r in ramps], dtype=np.float64),
            slope=slope,
            tan_slope=np.tan(slope),
            material=np.array(scene.ramp_material_ids, dtype=np.int16),
            ground_material=scene.ground_id,
        )

    @property
    def n_ramps(self) -> int:
        return int(self.center.shape[0])

    @property
    def ramp_height(self) -> F64:
        """``(K,)`` height of each ramp's high edge, m."""
        out: F64 = 2 * self.half_length * self.tan_slope
        return out

    def local(self, x: npt.ArrayLike, y: npt.ArrayLike) -> tuple[F64, F64]:
        """Ramp-local ``(u, v)``, each ``(K,) + S``: u along the ascent, v to its left."""
        xa = np.asarray(x, dtype=np.float64)
        ya = np.asarray(y, dtype=np.float64)
        ex = self.axis[:, 0].reshape((-1,) + (1,) * xa.ndim)
        ey = self.axis[:, 1].reshape((-1,) + (1,) * xa.ndim)
        cx = self.center[:, 0].reshape(ex.shape)
        cy = self.center[:, 1].reshape(ex.shape)
        dx, dy = xa - cx, ya - cy
        return dx * ex + dy * ey, -dx * ey + dy * ex

    def ramp_at(self, x: npt.ArrayLike, y: npt.ArrayLike) -> npt.NDArray[np.int16]:
        """Index of the ramp whose footprint (boundary included) holds each point, or NO_RAMP."""
        xa = np.asarray(x, dtype=np.float64)
        if self.n_ramps == 0:
            return np.full(xa.shape, NO_RAMP, dtype=np.int16)
        u, v = self.local(xa, y)
        shape = (-1,) + (1,) * xa.ndim
        inside = (np.abs(u) <= self.half_length.reshape(shape)) & (
            np.abs(v) <= self.half_width.reshape(shape)
        )
        first = np.argmax(inside, axis=0)
        return np.where(inside.any(axis=0), first, NO_RAMP).astype(np.int16)

    def surface(self, x: npt.ArrayLike, y: npt.ArrayLike) -> Surface:
        """Height, slope, normal and material of the surface at world ``(x, y)`` (any shape)."""
        xa = np.asarray(x, dtype=np.float64)
        ya = np.broadcast_to(np.asarray(y, dtype=np.float64), xa.shape)
        ramp = self.ramp_at(xa, ya)
        on = ramp >= 0
        k = np.where(on, ramp, 0)
        z = np.zeros(xa.shape)
        alpha = np.zeros(xa.shape)
        normal = np.zeros((*xa.shape, 3))
        normal[..., 2] = 1.0
        material = np.full(xa.shape, self.ground_material, dtype=np.int16)
        if self.n_ramps:
            c = self.center[k]
            a = self.axis[k]
            u = (xa - c[..., 0]) * a[..., 0] + (ya - c[..., 1]) * a[..., 1]
            # Top face: 0 at the low edge u = -L/2, rising at tan(slope) along +u.
            z = np.where(on, (u + self.half_length[k]) * self.tan_slope[k], 0.0)
            alpha = np.where(on, self.slope[k], 0.0)
            s, co = np.sin(alpha), np.cos(alpha)
            normal = np.stack([-s * a[..., 0], -s * a[..., 1], co], axis=-1)
            material = np.where(on, self.material[k], material).astype(np.int16)
        return Surface(z=z, alpha=alpha, normal=normal, material=material, ramp=ramp)

    def height(self, x: npt.ArrayLike, y: npt.ArrayLike) -> F64:
        """Surface height at world ``(x, y)``, m."""
        return self.surface(x, y).z

    def ramp_top_height(self, k: int, x: npt.ArrayLike, y: npt.ArrayLike) -> F64:
        """Height of ramp ``k``'s top plane (extended beyond its footprint) at ``(x, y)``, m."""
        xa = np.asarray(x, dtype=np.float64)
        ya = np.asarray(y, dtype=np.float64)
        u = (xa - self.center[k, 0]) * self.axis[k, 0] + (ya - self.center[k, 1]) * self.axis[k, 1]
        out: F64 = (u + self.half_length[k]) * self.tan_slope[k]
        return out

    def slope_deg(self, k: int) -> float:
        return math.degrees(float(self.slope[k]))
