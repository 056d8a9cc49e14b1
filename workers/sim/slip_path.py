"""The scene's path driven under the traction limit: a robot that slips on its own route.

:class:`~workers.sim.trajectory.Trajectory` is kinematic: the robot goes
where and when the path says. With the scene's ``trajectory.traction`` on,
it is driven instead by :func:`drive_path`, which steps the longitudinal
model of :mod:`workers.sim.slip` (:func:`~workers.sim.slip.drive_step`)
along each leg, with the true mu of the material under the wheels and the
surface's pitch along the heading (docs/DESIGN.md, "The simulated robot
slips"):

* a leg's speed command is the cruise speed, capped so the robot can stop
  at the leg's end at ``a_max / 2``: ``v_cmd = min(v_cruise, sqrt(a_max d'))``
  with ``d' = d - v tau`` the distance left less the controller's lag (so
  braking happens, on whatever the robot is on);
* the traction the controller asks for is limited to ``mu m g cos(alpha)``
  (``alpha`` the pitch along the heading, + nose-up); beyond it the wheels
  spin going up (the robot slows, stalls and slides back) or skid going
  down (it slides on, faster than commanded, and overshoots);
* a robot that makes no progress for ``stall_s`` while commanded forward
  gives the leg up: it backs down (commanded ``-v_cruise / 2``) to where the
  climb began, and heads from there for the next waypoint (the skipped one
  is counted in ``stalls``); a stall on the last leg ends the drive there;
* a robot that overruns a leg's end by sliding stops where it stops and
  turns for the next waypoint from there: no teleport, ever;
* turns in place at each waypoint at the spec's turn rate are kinematic
  (the wheels turn opposite ways; no longitudinal traction is used).

Lateral forces (crossing a slope, turning on one) are not modelled: the
traction limit is the longitudinal one, with the normal force ``m g cos``
of the pitch along the heading.

The result is a :class:`PathDrive`: the true planar state (the tf pose's
``x, y, yaw``), the true forward speed, the wheel odometry's speed (the
wheels' speed plus noise) and the commanded speed at ``rate_hz``, so the
tf timeline is time-warped by traction and the odometry and command differ
from the true motion as on a real robot. Pure numpy, deterministic for a
given seed. SI units; world frame x, y (m), yaw counter-clockwise from +x.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from workers.sim.slip import SlipDriveParams, drive_step
from workers.sim.terrain import Terrain
from workers.traction import TractionParams

__all__ = ["PathDrive", "PathDriveParams", "drive_path", "pitch_along"]

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, kw_only=True, slots=True)
class PathDriveParams:
    """The path drive. rate_hz: physics, odometry and command rate.

    stall_s: no forward progress (``stall_progress_m``) for this long while
    commanded forward gives the leg up. max_leg_factor: a leg may take at
    most this many times its nominal time plus ``max_leg_extra_s``.
    tau_s, a_max: the speed controller (:class:`~workers.sim.slip.SlipDriveParams`).
    wheel_noise_m_s: wheel odometry noise (m/s, standard deviation).
    slip_noise: noise on the slip the curve needs.
    """

    rate_hz: float = 50.0
    tau_s: float = 0.5
    a_max: float = 0.6
    wheel_noise_m_s: float = 0.005
    slip_noise: float = 0.003
    spin_slip: float = 0.6
    stall_s: float = 3.0
    stall_progress_m: float = 0.05
    max_leg_factor: float = 6.0
    max_leg_extra_s: float = 30.0

    def __post_init__(self) -> None:
        for name in ("rate_hz", "tau_s", "a_max", "stall_s", "max_leg_factor"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                msg = f"PathDriveParams.{name} must be a finite number > 0, got {v!r}"
                raise ValueError(msg)


@dataclass(frozen=True, slots=True)
class PathDrive:
    """The driven path, sampled at ``rate_hz`` (all arrays ``(N,)``).

    t_s: s from the start. x, y: true position, m, world. yaw: true heading,
    rad (unwrapped: interpolate freely). v_true: true forward speed, m/s.
    v_wheel: the forward speed the wheel speeds imply (odometry, with noise),
    m/s. v_cmd: commanded forward speed, m/s. w: yaw rate (true = commanded:
    turns are kinematic), rad/s. alpha: pitch along the heading, rad (+
    nose-up). material, mu_true: the ground under the robot. slipping: the
    wheels saturated. stalls: legs given up. legs: legs driven.
    """

    t_s: F64
    x: F64
    y: F64
    yaw: F64
    v_true: F64
    v_wheel: F64
    v_cmd: F64
    w: F64
    alpha: F64
    material: npt.NDArray[np.int16]
    mu_true: F64
    slipping: npt.NDArray[np.bool_]
    stalls: int
    legs: int

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    def planar_at(self, t: float) -> tuple[float, float, float]:
        """True ``(x, y, yaw)`` at ``t`` s, linearly between samples (yaw unwrapped)."""
        if not -1e-9 <= t <= self.duration_s + 1e-9:
            msg = f"t must be in [0, {self.duration_s:.3f}] s (the driven path), got {t!r}"
            raise ValueError(msg)
        ts = self.t_s
        return (
            float(np.interp(t, ts, self.x)),
            float(np.interp(t, ts, self.y)),
            float(np.interp(t, ts, self.yaw)),
        )

    def sample_at(self, t: float) -> int:
        """Index of the last sample at or before ``t`` s."""
        return int(
            np.clip(np.searchsorted(self.t_s, t + 1e-9, side="right") - 1, 0, self.t_s.size - 1)
        )


def pitch_along(terrain: Terrain, x: F64, y: F64, yaw: float) -> tuple[F64, npt.NDArray[np.int16]]:
    """Pitch (rad, + nose-up) of a base heading ``yaw`` at world ``(x, y)``, and the material.

    On a ramp the surface's gradient is ``tan(slope)`` along the ramp's ascent
    axis, so a heading ``h`` climbs at ``atan(tan(slope) (axis . h))``; on the
    ground the pitch is 0.
    """
    surf = terrain.surface(x, y)
    ramp = surf.ramp
    out = np.zeros(np.shape(x))
    on = ramp >= 0
    if terrain.n_ramps and on.any():
        k = ramp[on]
        h = np.array([math.cos(yaw), math.sin(yaw)])
        out[on] = np.arctan(terrain.tan_slope[k] * (terrain.axis[k] @ h))
    return out, surf.material


def drive_path(
    waypoints: Sequence[tuple[float, float]],
    terrain: Terrain,
    mu_of: Sequence[float],
    *,
    speed: float,
    turn_rate_deg_s: float,
    params: PathDriveParams | None = None,
    traction: TractionParams | None = None,
    seed: int = 0,
) -> PathDrive:
    """Drive ``waypoints`` (world xy, m) over ``terrain`` at cruise ``speed`` (m/s).

    mu_of: the true friction of each material id. Turns in place at
    ``turn_rate_deg_s``. See the module docstring for the behaviour.
    """
    pp = params or PathDriveParams()
    tp = traction or TractionParams()
    if len(waypoints) < 2:
        msg = f"drive_path needs at least 2 waypoints, got {len(waypoints)}"
        raise ValueError(msg)
    if not (math.isfinite(speed) and speed > 0):
        msg = f"speed must be > 0 m/s, got {speed!r}"
        raise ValueError(msg)
    mus = np.asarray(mu_of, dtype=np.float64)
    dp = SlipDriveParams(
        v_cmd=speed, tau_s=pp.tau_s, a_max=pp.a_max, rate_hz=pp.rate_hz,
        slip_noise=pp.slip_noise, spin_slip=pp.spin_slip,
    )  # fmt: skip
    rng = np.random.default_rng(seed)
    dt = 1.0 / pp.rate_hz
    rate = math.radians(turn_rate_deg_s)
    cols: dict[str, list[float]] = {
        k: [] for k in ("x", "y", "yaw", "v", "vw", "vc", "w", "al", "mu", "sl", "mat")
    }

    def record(  # noqa: PLR0917
        x: float, y: float, yaw: float, v: float, vw: float, vc: float, w: float,
        al: float, mat: int, sl: bool,
    ) -> None:  # fmt: skip
        for k, val in (("x", x), ("y", y), ("yaw", yaw), ("v", v), ("vc", vc), ("w", w),
                       ("al", al), ("mat", mat), ("sl", float(sl)), ("vw", vw)):  # fmt: skip
            cols[k].append(val)

    px, py = waypoints[0]
    yaw = math.atan2(waypoints[1][1] - py, waypoints[1][0] - px)
    v = 0.0
    stalls = legs = 0
    j = 1
    while j < len(waypoints):
        tx, ty = waypoints[j]
        length = math.hypot(tx - px, ty - py)
        if length < 0.02:
            j += 1
            continue
        heading = math.atan2(ty - py, tx - px)
        # Turn in place, the short way round, at the turn rate (kinematic).
        turn = math.pi - (math.pi - (heading - yaw)) % (2 * math.pi)
        n_turn = int(abs(turn) / (rate * dt))
        _, mat0 = pitch_along(terrain, np.array([px]), np.array([py]), yaw)
        for _k in range(n_turn):
            yaw += math.copysign(rate * dt, turn)
            record(px, py, yaw, 0.0, 0.0, 0.0, math.copysign(rate, turn), 0.0, int(mat0[0]), False)
        yaw += turn - math.copysign(rate * dt, turn) * n_turn
        # The leg's profile: pitch and material every 1 cm, 2 m behind to 2 m beyond.
        ds = 0.01
        s_grid = np.arange(-2.0, length + 2.0 + ds, ds)
        ch, sh = math.cos(yaw), math.sin(yaw)
        prof_al, prof_mat = pitch_along(terrain, px + s_grid * ch, py + s_grid * sh, yaw)
        prof_al_l, prof_mat_l = prof_al.tolist(), prof_mat.tolist()  # scalar reads, fast
        mu_l = mus.tolist()
        n_grid = s_grid.size
        s, best, t_best, t_leg = 0.0, 0.0, 0.0, 0.0
        backing, foot = False, 0.0
        max_t = pp.max_leg_factor * length / speed + pp.max_leg_extra_s
        legs += 1
        gave_up = False
        while t_leg < max_t:
            i = min(max(round((s + 2.0) / ds), 0), n_grid - 1)
            al, mat = prof_al_l[i], prof_mat_l[i]
            rem = length - s
            if backing:
                v_c = -0.5 * speed
                if s <= foot:
                    v_c = 0.0
                    if abs(v) < 0.02:
                        gave_up = True
                        break
            else:
                # Brake to stop at the end: aim at where the speed controller's lag
                # (v tau) would carry the robot, at a_max / 2.
                v_c = min(speed, math.sqrt(pp.a_max * max(rem - max(v, 0.0) * pp.tau_s, 0.0)))
                if rem <= 0.01 and abs(v) < 0.02:
                    break
            a, v_w, spin = drive_step(v, v_c, al, mu_l[mat], dp, tp, rng)
            record(px + s * ch, py + s * sh, yaw, v, v_w, v_c, 0.0, al, mat, spin)
            v += a * dt
            # s is horizontal (the path is planar); the body moves v along the surface.
            s += v * math.cos(al) * dt
            t_leg += dt
            if s > best + pp.stall_progress_m:
                best, t_best = s, t_leg
            if not backing and v_c > 0.05 and t_leg - t_best > pp.stall_s:
                # Stalled on a climb: back down to where it began (the last flat
                # ground behind the robot on this leg, or the leg's start).
                backing = True
                flat = np.nonzero((s_grid < s) & (s_grid >= 0.0) & (np.abs(prof_al) < 0.01))[0]
                foot = float(s_grid[flat[-1]]) if flat.size else 0.0
            if s < -1.9 or s > length + 1.9:
                break  # slid off the leg's profile: stop where the robot is
        # Bring the robot to rest where it is (one sample), and go on from there.
        px, py = px + s * ch, py + s * sh
        v = 0.0
        if gave_up or backing:
            stalls += 1
        j += 1
    t: F64 = np.arange(len(cols["x"]), dtype=np.float64) * dt
    if t.size == 0:
        msg = "drive_path produced no samples (waypoints too close together)"
        raise ValueError(msg)
    return PathDrive(
        t_s=t,
        x=np.array(cols["x"]),
        y=np.array(cols["y"]),
        yaw=np.array(cols["yaw"]),
        v_true=np.array(cols["v"]),
        # Wheel odometry's noise, drawn once for all samples (after the drive's own draws).
        v_wheel=np.array(cols["vw"]) + rng.normal(0.0, pp.wheel_noise_m_s, t.size),
        v_cmd=np.array(cols["vc"]),
        w=np.array(cols["w"]),
        alpha=np.array(cols["al"]),
        material=np.array(cols["mat"], dtype=np.int16),
        mu_true=mus[np.array(cols["mat"], dtype=np.int64)],
        slipping=np.array(cols["sl"], dtype=bool),
        stalls=stalls,
        legs=legs,
    )
