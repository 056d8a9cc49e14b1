"""A robot that can slip: longitudinal traction-limited drive over a slope profile.

The simulator's kinematic trajectory moves the robot exactly as planned; a
real robot on snow does not. This model drives one straight line across a
profile of planar segments (each a pitch and a material with a true mu) and
obeys the traction limit of :mod:`workers.traction` (docs/DESIGN.md,
"Friction from wheel slip"):

* a speed controller asks for ``a_d = clip((v_cmd - v) / tau, +-a_max)``;
* the traction that takes is ``u_d = (a_d + g sin a) / (g cos a) + c_rr sign(v)``;
* while ``|u_d| < mu`` the ground gives it, with the slip the curve
  ``u = mu tanh(s / s0)`` needs (plus noise), and the robot accelerates as asked;
* beyond it the wheels get only ``+-mu``: the body accelerates as
  ``a = g (+-mu cos a - sin a) - c_rr g cos a sign(v)`` (spinning going up,
  sliding going down, sliding back once it stops on a slope too steep to
  hold), and the wheels spin or skid at ``spin_slip``.

Outputs are what the robot's own sensors give: the localised pose (true
position plus noise), the wheel odometry's forward speed (the wheels' speed
plus noise) and the commanded speed; the true mu per sample is kept for
scoring. Pure numpy, deterministic for a given seed. SI units.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from workers.traction import G, TractionParams, traction_used

__all__ = ["ProfileSegment", "SlipDrive", "SlipDriveParams", "drive_step", "simulate_slip_drive"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


@dataclass(frozen=True, kw_only=True, slots=True)
class ProfileSegment:
    """A planar stretch: ``length_m`` along the surface, pitch ``alpha_rad`` (+ climbing)."""

    length_m: float
    alpha_rad: float
    material: int
    mu: float


@dataclass(frozen=True, kw_only=True, slots=True)
class SlipDriveParams:
    """The drive. Speeds m/s, times s, distances m.

    v_cmd: cruise speed commanded. tau_s, a_max: the speed controller.
    rate_hz: odometry and pose rate. pose_noise_m: localisation noise per
    axis. wheel_noise_m_s: wheel odometry noise. slip_noise: noise on the
    slip the curve needs. alpha_noise_rad: the map's pitch error.
    spin_slip: |slip| of spinning or skidding wheels. max_duration_s: the
    drive ends then, wherever the robot is. v0: the speed at the start.
    """

    v_cmd: float = 0.6
    tau_s: float = 0.5
    a_max: float = 0.6
    rate_hz: float = 50.0
    pose_noise_m: float = 0.005
    wheel_noise_m_s: float = 0.005
    slip_noise: float = 0.003
    alpha_noise_rad: float = math.radians(0.5)
    spin_slip: float = 0.6
    max_duration_s: float = 120.0
    v0: float = 0.0


@dataclass(frozen=True, slots=True)
class SlipDrive:
    """One drive's samples, all (N,) or (N, 3).

    t_s; position_w: localised position (noisy), m, world (x along the line,
    z up); forward_w: base x axis; v_wheel, v_cmd, v_true: m/s; alpha: the
    map's pitch (noisy), rad; material, mu_true: the ground under the robot;
    slipping: the wheels saturated (spinning or sliding) at that sample.
    """

    t_s: F64
    position_w: F64
    forward_w: F64
    v_wheel: F64
    v_cmd: F64
    v_true: F64
    alpha: F64
    material: I64
    mu_true: F64
    slipping: npt.NDArray[np.bool_]


def _segment_at(starts: F64, s: float) -> int:
    return int(np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(starts) - 1))


def drive_step(  # noqa: PLR0917 - the state and the ground, in order
    v: float,
    v_c: float,
    alpha: float,
    mu: float,
    dp: SlipDriveParams,
    tp: TractionParams,
    rng: np.random.Generator,
) -> tuple[float, float, bool]:
    """One step of the traction-limited drive (module docstring).

    v: the body's speed along base x (m/s, + forward). v_c: the commanded
    speed (m/s). alpha: pitch along base x (rad, + nose-up). mu: the true
    friction under the wheels. Returns ``(a, v_wheel, saturated)``: the
    body's acceleration (m/s^2), the speed the wheels turn at (m/s, before
    odometry noise; the slip curve's slip plus ``slip_noise``) and whether
    the wheels spun or skidded (demand beyond ``mu``). Draws one normal from
    ``rng`` (the slip's noise).
    """
    a_d = max(-dp.a_max, min(dp.a_max, (v_c - v) / dp.tau_s))
    u_d = traction_used(a_d, alpha, v if v != 0.0 else v_c, tp.rolling_resistance)
    spin = abs(u_d) >= mu
    if not spin:
        a = a_d
        slip = tp.slip_s0 * math.atanh(min(abs(u_d) / max(mu, 1e-9), 0.999))
        slip = math.copysign(slip, u_d) + rng.normal(0.0, dp.slip_noise)
    else:
        u = math.copysign(mu, u_d)
        rr = tp.rolling_resistance * G * math.cos(alpha) * ((v > 0.0) - (v < 0.0))
        a = G * (u * math.cos(alpha) - math.sin(alpha)) - rr
        slip = math.copysign(dp.spin_slip, u_d) + rng.normal(0.0, 0.02)
    # Wheel speed from the slip definition (workers.traction.slip_ratio):
    # s = (v_w - v) / max(|v_w|, |v|).
    if abs(v) < 1e-6:
        v_w = v_c if spin else 0.0
    elif slip >= 0.0:
        v_w = v / (1.0 - min(slip, 0.95)) if v > 0 else v * (1.0 - slip)
    else:
        v_w = v * (1.0 + max(slip, -0.95)) if v > 0 else v / (1.0 + max(slip, -0.95))
    if spin and v < 0.0 < v_c:
        v_w = v_c  # sliding back while the wheels still drive forward
    return float(a), float(v_w), spin


def simulate_slip_drive(
    segments: Sequence[ProfileSegment],
    *,
    drive: SlipDriveParams | None = None,
    traction: TractionParams | None = None,
    seed: int = 0,
    v_cmd_profile: npt.ArrayLike | None = None,
) -> SlipDrive:
    """Drive forward across ``segments`` until their end or ``max_duration_s``.

    v_cmd_profile: optional (N,) commanded speeds per step (m/s), overriding
    the constant ``v_cmd`` (a braking test, a stop on a slope).
    """
    if not segments:
        msg = "simulate_slip_drive needs at least one segment"
        raise ValueError(msg)
    dp = drive or SlipDriveParams()
    tp = traction or TractionParams()
    rng = np.random.default_rng(seed)
    lengths = np.array([sg.length_m for sg in segments], dtype=np.float64)
    starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    total = float(lengths.sum())
    # Start point of each segment in the world (x horizontal, z up).
    dx = lengths * np.cos([sg.alpha_rad for sg in segments])
    dz = lengths * np.sin([sg.alpha_rad for sg in segments])
    x0 = np.concatenate([[0.0], np.cumsum(dx)[:-1]])
    z0 = np.concatenate([[0.0], np.cumsum(dz)[:-1]])
    dt = 1.0 / dp.rate_hz
    n_max = int(dp.max_duration_s * dp.rate_hz)
    prof = None if v_cmd_profile is None else np.asarray(v_cmd_profile, dtype=np.float64)
    out: dict[str, list[float]] = {k: [] for k in ("t", "v_w", "v_c", "v", "al", "mu", "sl")}
    pos: list[F64] = []
    fwd: list[F64] = []
    mats: list[int] = []
    s, v = 0.0, dp.v0
    for k in range(n_max):
        if s >= total or s < 0.0:
            break
        i = _segment_at(starts, max(s, 0.0))
        sg = segments[i]
        al = sg.alpha_rad
        v_c = dp.v_cmd if prof is None else float(prof[min(k, len(prof) - 1)])
        a, v_w, spin = drive_step(v, v_c, al, sg.mu, dp, tp, rng)
        # Record this instant, then integrate.
        frac = (max(s, 0.0) - starts[i]) / max(lengths[i], 1e-9)
        p = np.array([x0[i] + frac * dx[i], 0.0, z0[i] + frac * dz[i]])
        pos.append(p + rng.normal(0.0, dp.pose_noise_m, 3))
        fwd.append(np.array([math.cos(al), 0.0, math.sin(al)]))
        out["t"].append(k * dt)
        out["v_w"].append(v_w + rng.normal(0.0, dp.wheel_noise_m_s))
        out["v_c"].append(v_c)
        out["v"].append(v)
        out["al"].append(al + rng.normal(0.0, dp.alpha_noise_rad))
        out["mu"].append(sg.mu)
        out["sl"].append(float(spin))
        mats.append(sg.material)
        v += a * dt
        s += v * dt
    return SlipDrive(
        t_s=np.array(out["t"]),
        position_w=np.array(pos).reshape(-1, 3),
        forward_w=np.array(fwd).reshape(-1, 3),
        v_wheel=np.array(out["v_w"]),
        v_cmd=np.array(out["v_c"]),
        v_true=np.array(out["v"]),
        alpha=np.array(out["al"]),
        material=np.array(mats, dtype=np.int64),
        mu_true=np.array(out["mu"]),
        slipping=np.array(out["sl"], dtype=bool),
    )
