"""A bounded, time-indexed pose buffer: look up T_w_sensor at a sensor's stamp.

Poses arrive as transforms ``parent -> child`` (a matrix mapping child-frame
points into the parent frame). Dynamic transforms (``map -> base_link``) are
kept for ``horizon_s``; static extrinsics (``base_link -> lidar``) are kept
as the latest value. A lookup chains them: ``T_map_lidar(t) =
T_map_base(t) @ T_base_lidar``. Between two samples the translation is
interpolated linearly and the rotation by quaternion slerp; a stamp farther
than ``tolerance_s`` from every sample is a miss (the caller counts and
drops the frame).

Time going backwards (a bag loop, a simulator restart): a dynamic stamp more
than ``jump_back_s`` older than the newest of its edge clears every dynamic
edge, as tf2 does ("jump back in time, clearing buffer"), and counts one in
``jumps``. Without this each new pose would be older than the newest ever
seen, pruned at once, and every lookup would miss for good.

Implausible poses are refused (:class:`ImplausiblePoseError`, counted in
``refused``) before they can move the map's resident window: a translation
beyond ``max_abs_m`` from the frame's origin (any edge, static too), or a
dynamic pose further from its edge's pose nearest in time than
``max_jump_m + max_speed_m_s * dt``. A real relocalisation (a kidnapped robot,
a localiser's correction) is taken once ``confirm_n`` refused poses in a row
agree with each other by the same bound: the edge's history starts over
there (counted in ``relocalised``). A clock jump back clears the history, so
the first pose of the new time line is judged only by ``max_abs_m``.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from schemas.messages import matrix_to_quaternion, quaternion_to_matrix
from service.runtime.clock_jump import ClockJumpDetector

__all__ = ["ImplausiblePoseError", "PoseBuffer", "matrix_from_quat", "quat_from_matrix"]

F64 = npt.NDArray[np.float64]


def quat_from_matrix(R: F64) -> F64:
    """Unit quaternion (x, y, z, w), w >= 0, of a 3x3 rotation matrix (the schemas' helper)."""
    return matrix_to_quaternion(R)


def matrix_from_quat(q: F64) -> F64:
    """3x3 rotation matrix of a quaternion (x, y, z, w), normalised first."""
    return quaternion_to_matrix(q / np.linalg.norm(q))


def _slerp(q0: F64, q1: F64, a: float) -> F64:
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + a * (q1 - q0)
        return q / np.linalg.norm(q)
    th = float(np.arccos(d))
    out: F64 = (np.sin((1 - a) * th) * q0 + np.sin(a * th) * q1) / np.sin(th)
    return out


def _interp(T0: F64, T1: F64, a: float) -> F64:
    out = np.eye(4)
    out[:3, 3] = (1 - a) * T0[:3, 3] + a * T1[:3, 3]
    out[:3, :3] = matrix_from_quat(
        _slerp(quat_from_matrix(T0[:3, :3]), quat_from_matrix(T1[:3, :3]), a)
    )
    return out


class ImplausiblePoseError(ValueError):
    """A transform refused as implausible (absurd coordinate or jump); the message says which."""


@dataclass(slots=True)
class _Track:
    stamps: list[int] = field(default_factory=list)
    poses: list[F64] = field(default_factory=list)


@dataclass(slots=True)
class PoseBuffer:
    """Poses by child frame; stamps in integer nanoseconds.

    horizon_s: dynamic history kept per edge, s. tolerance_s: how far from a
    sample a lookup may be, s. jump_back_s: a stamp this much older than its
    edge's newest is a clock jump back, s (clears the dynamic edges).
    ``jumps`` counts those; ``hits``/``misses`` count lookups.
    max_abs_m: the farthest a transform's translation may be from its parent
    frame's origin, m (any coordinate). max_jump_m, max_speed_m_s: a dynamic
    pose may be at most ``max_jump_m + max_speed_m_s * dt`` from its edge's
    pose nearest in time (``dt`` s apart). confirm_n: that many refused poses
    in a row, consistent with each other, are a relocalisation and are taken.
    ``refused`` and ``relocalised`` count those.
    """

    horizon_s: float = 10.0
    tolerance_s: float = 0.05
    jump_back_s: float = 1.0
    max_abs_m: float = 1e6
    max_jump_m: float = 20.0
    max_speed_m_s: float = 30.0
    confirm_n: int = 5
    refused: int = 0
    relocalised: int = 0
    _candidates: dict[tuple[str, str], _Track] = field(default_factory=dict)
    _dynamic: dict[tuple[str, str], _Track] = field(default_factory=dict)
    _static: dict[tuple[str, str], F64] = field(default_factory=dict)
    _clocks: dict[tuple[str, str], ClockJumpDetector] = field(default_factory=dict)
    misses: int = 0
    hits: int = 0
    jumps: int = 0

    def __post_init__(self) -> None:
        if not self.horizon_s > 0 or not self.tolerance_s >= 0 or not self.jump_back_s > 0:
            msg = (
                "PoseBuffer needs horizon_s > 0, tolerance_s >= 0 and jump_back_s > 0, got "
                f"{self.horizon_s!r}, {self.tolerance_s!r}, {self.jump_back_s!r}"
            )
            raise ValueError(msg)
        if not (
            self.max_abs_m > 0 and self.max_jump_m > 0 and self.max_speed_m_s >= 0
            and self.confirm_n >= 1
        ):  # fmt: skip
            msg = (
                "PoseBuffer needs max_abs_m > 0, max_jump_m > 0, max_speed_m_s >= 0 and "
                f"confirm_n >= 1, got {self.max_abs_m!r}, {self.max_jump_m!r}, "
                f"{self.max_speed_m_s!r}, {self.confirm_n!r}"
            )
            raise ValueError(msg)

    def clear(self) -> None:
        """Drop every dynamic pose (static extrinsics stay: they do not depend on time)."""
        self._dynamic.clear()
        self._candidates.clear()
        for clock in self._clocks.values():
            clock.reset()

    def add(self, parent: str, child: str, stamp_ns: int, T: F64, *, static: bool = False) -> None:
        """Record ``T_parent_child`` at ``stamp_ns``. Out-of-order stamps are inserted in order."""
        if T.shape != (4, 4) or not np.isfinite(T).all():
            msg = f"transform {parent}->{child} must be a finite 4x4 matrix"
            raise ValueError(msg)
        key = (parent, child)
        far = float(np.abs(T[:3, 3]).max())
        if far > self.max_abs_m:
            self.refused += 1
            msg = (
                f"transform {parent}->{child} puts {child} {far:.3g} m from {parent}'s origin "
                f"(more than max_abs_m = {self.max_abs_m:g} m): refused"
            )
            raise ImplausiblePoseError(msg)
        if static:
            self._static[key] = T
            return
        clock = self._clocks.get(key)
        if clock is None:
            clock = self._clocks[key] = ClockJumpDetector(self.jump_back_s, f"tf {parent}->{child}")
        if clock.observe(stamp_ns):
            # As tf2: the whole buffer goes, every edge's history belongs to the old time line.
            self.jumps += 1
            self.clear()
            clock.observe(stamp_ns)
        self._check_jump(key, stamp_ns, T)
        tr = self._dynamic.setdefault(key, _Track())
        k = bisect.bisect_right(tr.stamps, stamp_ns)
        tr.stamps.insert(k, stamp_ns)
        tr.poses.insert(k, T)
        cutoff = tr.stamps[-1] - int(self.horizon_s * 1e9)
        drop = bisect.bisect_left(tr.stamps, cutoff)
        if drop:
            del tr.stamps[:drop]
            del tr.poses[:drop]

    def _bound_m(self, dt_ns: int) -> float:
        return self.max_jump_m + self.max_speed_m_s * abs(dt_ns) * 1e-9

    def _check_jump(self, key: tuple[str, str], stamp_ns: int, T: F64) -> None:
        """Refuse a pose too far from its edge's nearest in time, unless it is a relocalisation.

        On a relocalisation (``confirm_n`` consistent refused poses) the edge's history
        is replaced by them and the call returns, so ``T`` is added after them.
        """
        tr = self._dynamic.get(key)
        if tr is None or not tr.stamps:
            return
        k = bisect.bisect_left(tr.stamps, stamp_ns)
        near = min((i for i in (k - 1, k) if 0 <= i < len(tr.stamps)),
                   key=lambda i: abs(tr.stamps[i] - stamp_ns))  # fmt: skip
        dt = stamp_ns - tr.stamps[near]
        d = float(np.linalg.norm(T[:3, 3] - tr.poses[near][:3, 3]))
        if d <= self._bound_m(dt):
            self._candidates.pop(key, None)  # back on the track: no relocalisation pending
            return
        cand = self._candidates.get(key)
        if cand is not None and cand.stamps:
            c_dt = stamp_ns - cand.stamps[-1]
            if float(np.linalg.norm(T[:3, 3] - cand.poses[-1][:3, 3])) > self._bound_m(c_dt):
                cand = None  # not the same place as the last refused one: start over
        if cand is None:
            cand = self._candidates[key] = _Track()
        if len(cand.stamps) + 1 >= self.confirm_n:
            # confirm_n poses (this one the last) agree on the new place: the robot is
            # there. The edge starts over with the earlier ones; add() inserts this one.
            self.relocalised += 1
            order = sorted(range(len(cand.stamps)), key=cand.stamps.__getitem__)
            self._dynamic[key] = _Track([cand.stamps[i] for i in order],
                                        [cand.poses[i] for i in order])  # fmt: skip
            del self._candidates[key]
            return
        cand.stamps.append(stamp_ns)
        cand.poses.append(T)
        self.refused += 1
        parent, child = key
        msg = (
            f"transform {parent}->{child} jumps {d:.3g} m in {abs(dt) * 1e-9:.3g} s (more than "
            f"max_jump_m + max_speed_m_s * dt = {self._bound_m(dt):.3g} m): refused "
            f"({len(cand.stamps)} of {self.confirm_n} in a row to take it as a relocalisation)"
        )
        raise ImplausiblePoseError(msg)

    def _edge(
        self, parent: str, child: str, stamp_ns: int, *, bracketed: bool = False
    ) -> F64 | None:
        key = (parent, child)
        if key in self._static:
            return self._static[key]
        tr = self._dynamic.get(key)
        if tr is None or not tr.stamps:
            return None
        tol = int(self.tolerance_s * 1e9)
        k = bisect.bisect_left(tr.stamps, stamp_ns)
        if k < len(tr.stamps) and tr.stamps[k] == stamp_ns:
            return tr.poses[k]
        if 0 < k < len(tr.stamps):
            t0, t1 = tr.stamps[k - 1], tr.stamps[k]
            # A bracketed lookup (a velocity) never interpolates across a gap in the
            # poses (tf dropped under load): over a turn in place or a stop, the
            # straight line between the two ends is a motion that never happened.
            near_end = not bracketed and min(stamp_ns - t0, t1 - stamp_ns) <= tol
            if t1 - t0 <= 2 * tol or near_end:
                return _interp(tr.poses[k - 1], tr.poses[k], (stamp_ns - t0) / (t1 - t0))
            return None
        if bracketed:
            return None
        nearest = 0 if k == 0 else len(tr.stamps) - 1
        if abs(tr.stamps[nearest] - stamp_ns) <= tol:
            return tr.poses[nearest]
        return None

    def _parent_of(self, child: str) -> str | None:
        for parent, c in (*self._static, *self._dynamic):
            if c == child:
                return parent
        return None

    def lookup(
        self, target: str, child: str, stamp_ns: int, *, bracketed: bool = False
    ) -> F64 | None:
        """``T_target_child`` at ``stamp_ns`` by chaining edges up to ``target``; None on a miss.

        bracketed: only an exact stamp or an interpolation between two poses
        around it at most ``2 tolerance_s`` apart, never the nearest pose within
        the tolerance nor a line across a gap (a velocity estimate from poses
        must not take a pose from another instant).
        """
        T = np.eye(4)
        frame = child
        for _ in range(8):
            if frame == target:
                self.hits += 1
                return T
            parent = self._parent_of(frame)
            if parent is None:
                break
            edge = self._edge(parent, frame, stamp_ns, bracketed=bracketed)
            if edge is None:
                break
            T = edge @ T
            frame = parent
        self.misses += 1
        return None
