"""The robot's motion: straight drives between waypoints, turns in place at them.

The robot (a differential drive, like the paper's Carter) drives each leg at
``speed`` and, at each interior waypoint, turns on the spot at
``turn_rate_deg_s`` to the next leg's heading, the short way round. Its base
frame (x forward, y left, z up) rests on the surface under its origin: z is
the surface height and the base's z axis is the surface normal, so on a ramp
the pose takes the ramp's pitch and roll. Driving off a ramp's high edge is
a step down (the wedge's end is a vertical face).

With the spec's ``traction`` on, the path is driven instead under the
traction limit (:func:`workers.sim.slip_path.drive_path`, with the scene's
true friction per material, ``frictions``): the pose timeline is then the
driven one (slower on a spinning climb, faster on a slide, a given-up climb
backed off), and :meth:`Trajectory.odometry_at` gives the wheel odometry and
the command, which then differ from the true motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from workers.sim.scene import TrajectorySpec
from workers.sim.slip_path import PathDrive, drive_path
from workers.sim.terrain import Terrain

__all__ = ["Trajectory", "base_pose"]

F64 = npt.NDArray[np.float64]


def _wrap(a: float) -> float:
    """Angle in (-pi, pi]."""
    return math.pi - (math.pi - a) % (2 * math.pi)


def base_pose(x: float, y: float, yaw: float, normal: F64, z: float) -> F64:
    """``T_w_base`` of a base at ``(x, y, z)`` heading ``yaw`` (rad) on a surface
    with upward unit ``normal``: its x axis is the heading projected onto the surface."""
    n = np.asarray(normal, dtype=np.float64)
    h = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    xb = h - (h @ n) * n
    xb /= np.linalg.norm(xb)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = xb, np.cross(n, xb), n
    T[:3, 3] = [x, y, z]
    return T


@dataclass(frozen=True, slots=True)
class Trajectory:
    """A scene's path, timed. Times are seconds from the start, in ``[0, duration_s]``."""

    spec: TrajectorySpec
    terrain: Terrain
    #: True friction of each material id; needed when ``spec.traction`` is on.
    frictions: tuple[float, ...] | None = None
    #: Seed of the traction drive's noise (slip scatter, wheel odometry).
    seed: int = 0
    #: The traction-limited drive (``spec.traction``), else None.
    drive: PathDrive | None = field(init=False, repr=False, default=None)
    # Phase start times (P+1,) (last = duration); per phase (x, y, yaw) at start and end.
    _times: F64 = field(init=False, repr=False)
    _starts: F64 = field(init=False, repr=False)
    _ends: F64 = field(init=False, repr=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.spec.waypoints, dtype=np.float64)
        rate = math.radians(self.spec.turn_rate_deg_s)
        times = [0.0]
        starts: list[tuple[float, float, float]] = []
        ends: list[tuple[float, float, float]] = []
        yaw_prev: float | None = None
        for i in range(len(pts) - 1):
            (x0, y0), (x1, y1) = pts[i], pts[i + 1]
            yaw = math.atan2(y1 - y0, x1 - x0)
            if yaw_prev is not None:
                turn = _wrap(yaw - yaw_prev)
                if turn != 0.0:
                    starts.append((x0, y0, yaw_prev))
                    ends.append((x0, y0, yaw_prev + turn))
                    times.append(times[-1] + abs(turn) / rate)
            starts.append((x0, y0, yaw))
            ends.append((x1, y1, yaw))
            times.append(times[-1] + math.hypot(x1 - x0, y1 - y0) / self.spec.speed)
            yaw_prev = yaw
        object.__setattr__(self, "_times", np.array(times))
        object.__setattr__(self, "_starts", np.array(starts))
        object.__setattr__(self, "_ends", np.array(ends))
        if self.spec.traction:
            if self.frictions is None:
                msg = "a traction trajectory needs the materials' frictions (frictions=...)"
                raise ValueError(msg)
            d = drive_path(
                self.spec.waypoints, self.terrain, self.frictions, speed=self.spec.speed,
                turn_rate_deg_s=self.spec.turn_rate_deg_s, seed=self.seed,
            )  # fmt: skip
            object.__setattr__(self, "drive", d)

    @property
    def duration_s(self) -> float:
        if self.drive is not None:
            return self.drive.duration_s
        return float(self._times[-1])

    @property
    def length_m(self) -> float:
        """Distance driven, m (turns in place add none)."""
        pts = np.asarray(self.spec.waypoints, dtype=np.float64)
        return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())

    def planar_at(self, t: float) -> tuple[float, float, float]:
        """World ``(x, y)`` (m) and heading (rad, counter-clockwise from +x) at time ``t`` (s)."""
        if self.drive is not None:
            x, y, yaw = self.drive.planar_at(t)
            return x, y, _wrap(yaw)
        times, starts, ends = self._times, self._starts, self._ends
        if not -1e-9 <= t <= times[-1] + 1e-9:
            msg = f"t must be in [0, {times[-1]:.3f}] s (the trajectory), got {t!r}"
            raise ValueError(msg)
        p = int(np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(starts) - 1))
        span = times[p + 1] - times[p]
        s = float(np.clip((t - times[p]) / span, 0.0, 1.0)) if span > 0 else 1.0
        x, y, yaw = starts[p] + s * (ends[p] - starts[p])
        return float(x), float(y), _wrap(float(yaw))

    def odometry_at(self, t: float) -> tuple[float, float, float]:
        """``(v_wheel, v_cmd, w)`` at ``t`` s: the forward speed the wheel speeds imply
        (m/s, base x), the commanded forward speed (m/s) and the yaw rate (rad/s,
        commanded = true: turns are kinematic). Kinematic path: the wheels roll
        without slip, so ``v_wheel = v_cmd`` = the leg's speed."""
        if self.drive is not None:
            k = self.drive.sample_at(t)
            d = self.drive
            return float(d.v_wheel[k]), float(d.v_cmd[k]), float(d.w[k])
        times, starts, ends = self._times, self._starts, self._ends
        if not -1e-9 <= t <= times[-1] + 1e-9:
            msg = f"t must be in [0, {times[-1]:.3f}] s (the trajectory), got {t!r}"
            raise ValueError(msg)
        p = int(np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(starts) - 1))
        span = times[p + 1] - times[p]
        d_xy = float(np.hypot(*(ends[p][:2] - starts[p][:2])))
        if span <= 0:
            return 0.0, 0.0, 0.0
        if d_xy > 0:
            return self.spec.speed, self.spec.speed, 0.0
        return 0.0, 0.0, float(ends[p][2] - starts[p][2]) / span

    def pose_at(self, t: float) -> F64:
        """``T_w_base`` (4x4 float64) at time ``t`` (s): base frame -> world."""
        x, y, yaw = self.planar_at(t)
        surf = self.terrain.surface(np.array(x), np.array(y))
        return base_pose(x, y, yaw, surf.normal.reshape(3), float(surf.z))
