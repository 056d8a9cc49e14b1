"""Vertical faces of a scene and the grid cells a robot cannot cross because of them.

The terrain (:mod:`workers.sim.terrain`) is piecewise planar: the ground
``z = 0`` and each ramp's top face over its footprint. Its height is
continuous everywhere except on the footprints' edges, where a wedge has a
vertical face: the sides and the high end (the low end has height 0, no
face). Those edges are the scene's only discontinuities, so they are the
only places a robot meets a step.

:func:`step_faces` lists them as straight pieces along which the height
jump is linear: the jump is the ramp top's height minus the height on the
other side, which is the ground's 0 or, where another ramp's footprint
touches the edge, that ramp's top. :func:`step_cells` marks every grid cell
whose closed square (its interior and its edges to its neighbours) meets a
part of a face whose jump exceeds the step limit. Both are exact
(segment against square, no sampling).

World frame, metres throughout.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec
from workers.sim.scene import Scene
from workers.sim.terrain import NO_RAMP, Terrain

__all__ = ["DEFAULT_STEP_LIMIT_M", "StepFace", "step_cells", "step_faces"]

DEFAULT_STEP_LIMIT_M = 0.15
"""The highest step (m) the robot drives up or down: a face above it is impassable."""

_TOUCH_M = 1e-9
"""A face this close to a cell's edge meets the cell (ramp edges on cell boundaries)."""
_OPEN_M = 1e-7
"""Where a jump just reaches the limit, the lethal part starts this far along the face:
exactly at the limit is still passable (the rule is ``jump > limit``)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class StepFace:
    """One straight piece of a vertical face, along which the jump is linear.

    a, b: world xy of its ends, m. jump_a, jump_b: height of the ramp's top
    above the other side at each end, m (negative where the other side is
    higher). ramp: the ramp whose footprint edge it lies on. other: the
    ramp on the other side, ``NO_RAMP`` for the ground. edge: which edge,
    ``"right"`` (local -y), ``"high"``, ``"left"`` (local +y) or ``"low"``.
    """

    a: tuple[float, float]
    b: tuple[float, float]
    jump_a: float
    jump_b: float
    ramp: int
    other: int
    edge: str

    def above(self, limit_m: float) -> list[tuple[float, float, bool, bool]]:
        """The parts of the piece (t: 0 at ``a``, 1 at ``b``) where ``|jump| > limit_m``.

        Each part is ``(t0, t1, open0, open1)``; an end is open where the jump
        only reaches the limit there. The jump is linear, so each sign gives
        at most one part.
        """
        parts = (
            _where_above(self.jump_a, self.jump_b, limit_m),
            _where_above(-self.jump_a, -self.jump_b, limit_m),
        )
        return [p for p in parts if p is not None]


def _where_above(f0: float, f1: float, limit: float) -> tuple[float, float, bool, bool] | None:
    """``{t in [0, 1]: f0 + (f1 - f0) t > limit}``: ``(t0, t1, open0, open1)`` or None."""
    if f0 <= limit and f1 <= limit:
        return None
    if f0 > limit and f1 > limit:
        return 0.0, 1.0, False, False
    tc = (limit - f0) / (f1 - f0)
    return (tc, 1.0, True, False) if f1 > limit else (0.0, tc, False, True)


_EDGES = (("right", 0, 1), ("high", 1, 2), ("left", 2, 3), ("low", 3, 0))
"""Footprint corners (``Ramp.footprint`` order) at each edge's ends, counter-clockwise."""


def _clip_to_footprint(
    a: npt.NDArray[np.float64], b: npt.NDArray[np.float64], poly: npt.NDArray[np.float64]
) -> tuple[float, float] | None:
    """The part ``[t0, t1]`` of segment a-b inside the closed convex ``poly`` (CCW), or None."""
    t0, t1 = 0.0, 1.0
    d = b - a
    n = poly.shape[0]
    for k in range(n):
        p, q = poly[k], poly[(k + 1) % n]
        e = q - p
        # Inside is to the left of each CCW edge: cross(e, x - p) >= -tol.
        num = e[0] * (a[1] - p[1]) - e[1] * (a[0] - p[0])
        den = e[0] * d[1] - e[1] * d[0]
        tol = 1e-9 * float(np.hypot(e[0], e[1]))
        if abs(den) < 1e-15:
            if num < -tol:
                return None
            continue
        t = (-tol - num) / den
        if den > 0:
            t0 = max(t0, t)
        else:
            t1 = min(t1, t)
    return (t0, t1) if t1 - t0 > 1e-12 else None


def step_faces(scene: Scene) -> list[StepFace]:
    """Every footprint edge of every ramp, split where the other side changes owner.

    A piece shared by two touching ramps appears twice (once from each, with
    opposite jumps); the low ends are listed too (their jump against the
    ground is 0, so no step).
    """
    terrain = Terrain.from_scene(scene)
    feet = [r.footprint() for r in scene.ramps]
    faces: list[StepFace] = []
    for k, foot in enumerate(feet):
        for name, i0, i1 in _EDGES:
            a, b = foot[i0], foot[i1]
            # Breakpoints where another footprint starts or stops touching the edge.
            cuts = {0.0, 1.0}
            spans: list[tuple[float, float, int]] = []
            for q, foot_q in enumerate(feet):
                if q == k:
                    continue
                span = _clip_to_footprint(a, b, foot_q)
                # A span of a micrometre is a corner grazing within tolerance, not an edge.
                if span is not None and (span[1] - span[0]) * np.hypot(*(b - a)) > 1e-6:
                    cuts.update(span)
                    spans.append((*span, q))
            ts = sorted(cuts)
            for t0, t1 in itertools.pairwise(ts):
                if t1 - t0 <= 1e-12:
                    continue
                mid = 0.5 * (t0 + t1)
                other = next((q for s0, s1, q in spans if s0 <= mid <= s1), NO_RAMP)
                if other != NO_RAMP:
                    # A footprint that only grazes the edge (a corner within tolerance)
                    # is not on its other side: check just outside the edge's middle.
                    d = b - a
                    out = a + mid * d + 1e-6 * np.array([d[1], -d[0]]) / np.hypot(*d)
                    if int(terrain.ramp_at(out[0], out[1])) != other:
                        other = NO_RAMP
                pa, pb = a + t0 * (b - a), a + t1 * (b - a)
                ends = np.stack([pa, pb])
                z_in = terrain.ramp_top_height(k, ends[:, 0], ends[:, 1])
                z_out = (
                    np.zeros(2)
                    if other == NO_RAMP
                    else terrain.ramp_top_height(other, ends[:, 0], ends[:, 1])
                )
                jump = z_in - z_out
                faces.append(
                    StepFace(
                        a=(float(pa[0]), float(pa[1])),
                        b=(float(pb[0]), float(pb[1])),
                        jump_a=float(jump[0]),
                        jump_b=float(jump[1]),
                        ramp=k,
                        other=other,
                        edge=name,
                    )
                )
    return faces


def _segment_cells(
    spec: GridSpec, p: npt.NDArray[np.float64], q: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """``(i, j)`` of every cell of ``spec`` whose closed square meets segment p-q (Liang-Barsky)."""
    res = spec.resolution
    lo = np.minimum(p, q) - _TOUCH_M
    hi = np.maximum(p, q) + _TOUCH_M
    j0 = max(0, int(np.floor((lo[0] - spec.origin_x) / res)))
    j1 = min(spec.width - 1, int(np.floor((hi[0] - spec.origin_x) / res)))
    i0 = max(0, int(np.floor((lo[1] - spec.origin_y) / res)))
    i1 = min(spec.height - 1, int(np.floor((hi[1] - spec.origin_y) / res)))
    if j1 < j0 or i1 < i0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    mi, mj = np.meshgrid(np.arange(i0, i1 + 1), np.arange(j0, j1 + 1), indexing="ij")
    ii, jj = mi.ravel(), mj.ravel()
    xmin = spec.origin_x + jj * res - _TOUCH_M
    xmax = xmin + res + 2 * _TOUCH_M
    ymin = spec.origin_y + ii * res - _TOUCH_M
    ymax = ymin + res + 2 * _TOUCH_M
    t0 = np.zeros(ii.shape)
    t1 = np.ones(ii.shape)
    ok = np.ones(ii.shape, dtype=np.bool_)
    for d, start, bmin, bmax in ((q[0] - p[0], p[0], xmin, xmax), (q[1] - p[1], p[1], ymin, ymax)):
        if abs(d) < 1e-15:
            ok &= (start >= bmin) & (start <= bmax)
            continue
        ta, tb = (bmin - start) / d, (bmax - start) / d
        t0 = np.maximum(t0, np.minimum(ta, tb))
        t1 = np.minimum(t1, np.maximum(ta, tb))
    ok &= t0 <= t1
    return ii[ok], jj[ok]


def step_cells(
    scene: Scene, spec: GridSpec, step_limit_m: float = DEFAULT_STEP_LIMIT_M
) -> npt.NDArray[np.bool_]:
    """Cells of ``spec`` that a face higher than ``step_limit_m`` (m) passes through or borders.

    A face on the edge between two cells marks both (a robot in either is
    at the step); a face ending on a cell corner marks the cells around it.

    Raises:
        ValueError: ``step_limit_m`` is negative or not finite.
    """
    if not np.isfinite(step_limit_m) or step_limit_m < 0:
        msg = f"step_limit_m must be a finite height >= 0 m, got {step_limit_m!r}"
        raise ValueError(msg)
    out = np.zeros(spec.shape, dtype=np.bool_)
    for face in step_faces(scene):
        a, b = np.asarray(face.a), np.asarray(face.b)
        length = float(np.hypot(*(b - a)))
        # Exactly at the limit is still passable: an open end moves in by _OPEN_M.
        shrink = _OPEN_M / length if length > 0 else 0.0
        for lo, hi, open0, open1 in face.above(step_limit_m):
            t0 = lo + (shrink if open0 else 0.0)
            t1 = hi - (shrink if open1 else 0.0)
            if t1 < t0:
                continue
            i, j = _segment_cells(spec, a + t0 * (b - a), a + t1 * (b - a))
            out[i, j] = True
    return out
