"""Friction from what the wheels feel: traction evidence and a posterior on mu.

Physics (docs/DESIGN.md, "Friction from wheel slip"). One body of mass ``m``
on a plane, moving along its base x axis (forward), whose pitch along that
axis is ``alpha`` (rad, **positive nose-up**: climbing when moving forward).
Along base x, with ``a`` the achieved acceleration (m/s^2) and ``v`` the
speed (m/s, + forward):

    m a = F_t - m g sin(alpha) - sign(v) c_rr m g cos(alpha)

``F_t`` is the traction the ground gives the wheels and ``c_rr`` the rolling
resistance coefficient (it always opposes motion). The traction used, as a
share of the normal force, is therefore

    u = F_t / (m g cos alpha) = (a + g sin alpha) / (g cos alpha) + sign(v) c_rr

and Coulomb's law bounds it: ``|u| <= mu``. Three regimes tell three things:

* **grip** (longitudinal slip ``|s|`` below ``grip_slip``): the ground held
  ``|u|``, so ``mu >= |u|``: a *lower bound* (a soft one, ``sigma_u`` wide);
* **saturated** (``|s|`` above ``saturated_slip``: spinning uphill, skidding
  or sliding downhill): the wheels used all there was, ``|u| = mu``, i.e.
  the achieved acceleration gives mu at once, ``a = g (+-mu cos a - sin a) - ...``;
* **partial slip** in between: the slip curve ``u = mu tanh(s / s0)`` (a
  brush-like curve saturating at mu; ``s0`` the slip at which 76 % of mu is
  used) gives ``mu = |u| / tanh(|s| / s0)`` (Gustafsson's slip slope, 1997).

Slip is ``s = (v_w - v) / max(|v_w|, |v|)`` with ``v_w`` the speed the wheel
odometry implies: ``s > 0`` when the wheels turn faster than the ground goes
(driving), ``s < 0`` when slower (braking); ``u`` and ``s`` share a sign.

Every evidence item is a log-likelihood over a fixed grid of mu values
(:data:`MU_GRID`), so a material's evidence is a vector that adds up and
merges exactly (the fleet sums the robots' vectors, each robot's own only
once). The prior is the VLM's: a normal with the VLM's mean and the spread
of its answers. :func:`used_mu` turns the posterior into the value the map
uses, with the safety rules: evidence lowers mu freely, but raises it above
the prior only after ``min_obs_to_raise`` observations and by at most
``max_raise``; a slide pins it at once to what the slide measured.

Pure: numpy only, no clocks or I/O; times are the caller's seconds.
"""

from __future__ import annotations

import base64
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

__all__ = [
    "EVIDENCE_FORMAT",
    "MU_GRID",
    "EstimatorCounters",
    "Evidence",
    "G",
    "MaterialEvidence",
    "Posterior",
    "TractionEstimator",
    "TractionParams",
    "evidence_from_dict",
    "evidence_loglik",
    "evidence_to_dict",
    "posterior",
    "prior_loglik",
    "slip_curve",
    "slip_ratio",
    "traction_used",
    "used_mu",
]

F64 = npt.NDArray[np.float64]

G = 9.80665
"""Standard gravity, m/s^2."""

MU_GRID: F64 = np.linspace(0.0, 1.5, 301)
"""The mu values (dimensionless, 0.005 apart) every likelihood is held on."""

EvidenceKind = Literal["grip", "partial", "saturated"]


@dataclass(frozen=True, kw_only=True, slots=True)
class TractionParams:
    """Model and estimator parameters (SI units, dimensionless ratios).

    rolling_resistance: c_rr, rolling resistance over normal force (0.02:
        pneumatic/rubber wheels on firm ground).
    slip_s0: the slip curve's scale ``s0`` (dimensionless slip).
    grip_slip: ``|s|`` below this is grip (a lower bound on mu).
    saturated_slip: ``|s|`` above this is saturation (mu measured directly).
    sigma_u: standard deviation of the traction used ``u`` (dimensionless),
        from the acceleration's noise over a window (~0.03 g).
    sigma_slip: standard deviation of a window's mean slip (wheel odometry
        noise and the slip's own scatter), dimensionless.
    max_fit_residual_m: a window whose positions leave the quadratic fit by
        more than this (RMS, m) changed regime inside it (a slide starting,
        a bump) and is dropped.
    window_s: evidence is taken once per window of this length (s); windows
        do not overlap, so no sample is counted twice.
    min_samples: fewest odometry samples a window needs.
    max_gap_s: a longer gap between samples (odometry dropout) or time going
        backwards ends the window without evidence.
    min_speed_m_s: below this speed slip is undefined and no evidence is
        taken, unless the wheels turn (spinning in place is saturation).
    max_alpha_mismatch_rad: the map's pitch and the pose's pitch further
        apart than this (a wrong slope sign, a map not yet there) drop the window.
    prior_std_floor: the prior's standard deviation never goes below this,
        however much the VLM's answers agree (their agreement is not accuracy).
    min_obs_to_raise: observations a material needs before evidence may make
        it look safer (higher mu) than the VLM said.
    max_raise: the most evidence may raise mu above the prior mean. Raising
        leans on the partial-slip regime, and so on ``slip_s0``: this cap is
        what a wrong ``s0`` can cost at most.
    raise_quantile: above the prior mean, mu goes no higher than this quantile
        of the posterior (its lower tail): a few scattered windows move the
        mean but not the tail, many consistent ones move both.
    quantile: the posterior quantile the map uses (e.g. 0.1: conservative,
        the value 90 % of the posterior lies above); None (default) uses the
        posterior mean, which with no evidence is the VLM's answer unchanged.
    """

    rolling_resistance: float = 0.02
    slip_s0: float = 0.08
    grip_slip: float = 0.03
    saturated_slip: float = 0.35
    sigma_u: float = 0.03
    sigma_slip: float = 0.008
    window_s: float = 0.5
    max_fit_residual_m: float = 0.015
    min_samples: int = 5
    max_gap_s: float = 0.25
    min_speed_m_s: float = 0.05
    max_alpha_mismatch_rad: float = math.radians(4.0)
    prior_std_floor: float = 0.05
    min_obs_to_raise: int = 3
    max_raise: float = 0.25
    raise_quantile: float = 0.05
    quantile: float | None = None

    def __post_init__(self) -> None:
        checks = {
            "rolling_resistance": 0.0 <= self.rolling_resistance < 0.5,
            "slip_s0": self.slip_s0 > 0.0,
            "grip_slip": 0.0 < self.grip_slip < self.saturated_slip,
            "saturated_slip": self.saturated_slip < 1.0,
            "sigma_u": self.sigma_u > 0.0,
            "sigma_slip": self.sigma_slip > 0.0,
            "window_s": self.window_s > 0.0,
            "min_samples": self.min_samples >= 3,
            "max_fit_residual_m": self.max_fit_residual_m > 0.0,
            "max_gap_s": self.max_gap_s > 0.0,
            "min_speed_m_s": self.min_speed_m_s >= 0.0,
            "max_alpha_mismatch_rad": self.max_alpha_mismatch_rad > 0.0,
            "prior_std_floor": self.prior_std_floor > 0.0,
            "min_obs_to_raise": self.min_obs_to_raise >= 1,
            "max_raise": self.max_raise >= 0.0,
            "raise_quantile": 0.0 < self.raise_quantile < 0.5,
            "quantile": self.quantile is None or 0.0 < self.quantile < 1.0,
        }
        for name, ok in checks.items():
            if not ok:
                msg = f"TractionParams.{name} out of range: {getattr(self, name)!r}"
                raise ValueError(msg)


def traction_used(a: float, alpha: float, v: float, c_rr: float) -> float:
    """The traction used ``u`` (dimensionless) for acceleration ``a`` (m/s^2,
    along base x), pitch ``alpha`` (rad, + nose-up) and speed ``v`` (m/s)."""
    ca = math.cos(alpha)
    return (a + G * math.sin(alpha)) / (G * ca) + math.copysign(c_rr, v) * (v != 0.0)


def slip_ratio(v_wheel: float, v: float) -> float:
    """Longitudinal slip ``(v_w - v) / max(|v_w|, |v|)`` in [-2, 2]; 0 when both stop."""
    den = max(abs(v_wheel), abs(v))
    return 0.0 if den == 0.0 else (v_wheel - v) / den


def slip_curve(s: float | F64, mu: float | F64, s0: float) -> float | F64:
    """The traction ``u`` a wheel with slip ``s`` gets from ground of friction ``mu``."""
    return mu * np.tanh(np.asarray(s) / s0)  # type: ignore[no-any-return]


@dataclass(frozen=True, slots=True)
class Evidence:
    """One window's traction evidence on the material under the robot.

    kind: grip (mu >= u), partial (mu = u / tanh(s / s0)) or saturated (mu = u).
    u: |traction used|, dimensionless. slip: |s|. t_s: the window's end time (s).
    slide: saturated while braking or moving against the wheels (the robot
        could not hold itself on the slope).
    sigma_u, sigma_slip: this window's standard errors of u and slip (None:
        the parameters' floors), from the fit and the wheel speed's scatter.
    """

    material: int
    kind: EvidenceKind
    u: float
    slip: float
    alpha: float
    t_s: float
    slide: bool = False
    sigma_u: float | None = None
    sigma_slip: float | None = None

    @property
    def mu_point(self) -> float | None:
        """The mu this item measures (None for a grip bound)."""
        return None if self.kind == "grip" else self.u


def _log_ndtr(x: F64) -> F64:
    """log Phi(x), stable for very negative x (asymptotic tail below -5)."""
    out = np.empty_like(x)
    lo = x < -5.0
    xl = x[lo]
    out[lo] = -0.5 * xl * xl - np.log(-xl) - 0.5 * math.log(2 * math.pi)
    xh = x[~lo]
    out[~lo] = np.log(0.5 * (1.0 + _erf(xh / math.sqrt(2.0))))
    return out


def _erf(x: F64) -> F64:
    """erf to 1.5e-7 (Abramowitz and Stegun 7.1.26), vectorised."""
    s = np.sign(x)
    ax = np.abs(x)
    t = 1.0 / (1.0 + 0.3275911 * ax)
    poly = t * (
        0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429)))
    )
    return s * (1.0 - poly * np.exp(-ax * ax))  # type: ignore[no-any-return]


def evidence_loglik(ev: Evidence, params: TractionParams, grid: F64 = MU_GRID) -> F64:
    """log p(evidence | mu) on ``grid`` (up to a constant)."""
    sig = params.sigma_u if ev.sigma_u is None else max(ev.sigma_u, params.sigma_u)
    sig_s = params.sigma_slip if ev.sigma_slip is None else max(ev.sigma_slip, params.sigma_slip)
    # The ground held u, so mu >= u: a soft bound (u is measured with sigma_u).
    bound = _log_ndtr((grid - ev.u) / sig)
    if ev.kind == "grip":
        # No slip to speak of: only the bound. The slip curve would say more
        # (mu well above u), but that leans on s0, and a wrong s0 must never
        # make ground look safer; partial slip is where the curve is used.
        return bound
    if ev.kind == "saturated":
        # All the traction there was: u = mu, within the noise on u.
        r = (ev.u - grid) / sig
        return -0.5 * r * r  # type: ignore[no-any-return]
    # Partial slip: the slip is the measurement, and the curve predicts
    # s(mu) = s0 atanh(u / mu); a normal in s (not in mu = u / tanh(s / s0))
    # keeps the estimate unbiased where the curve is flat.
    ratio = np.minimum(ev.u / np.maximum(grid, 1e-9), 0.999)
    s_pred = params.slip_s0 * np.arctanh(ratio)
    r = (ev.slip - s_pred) / sig_s
    return bound - 0.5 * r * r  # type: ignore[no-any-return]


def prior_loglik(mean: float, std: float, params: TractionParams, grid: F64 = MU_GRID) -> F64:
    """The VLM's prior on ``grid``: normal(mean, max(std, floor)), log density up to a constant."""
    sd = max(std, params.prior_std_floor)
    r = (grid - mean) / sd
    return -0.5 * r * r  # type: ignore[no-any-return]


@dataclass(slots=True)
class MaterialEvidence:
    """A material's accumulated evidence: the sufficient statistics of its posterior.

    loglik: sum of :func:`evidence_loglik` over the observations, on MU_GRID.
    n: observations by kind. slide_mu: the lowest mu a slide measured (None:
    never slid). Adding two of these is merging two robots' evidence.
    """

    loglik: F64 = field(default_factory=lambda: np.zeros_like(MU_GRID))
    n_grip: int = 0
    n_partial: int = 0
    n_saturated: int = 0
    slide_mu: float | None = None

    @property
    def n(self) -> int:
        return self.n_grip + self.n_partial + self.n_saturated

    def add(self, ev: Evidence, params: TractionParams) -> None:
        self.loglik = self.loglik + evidence_loglik(ev, params)
        if ev.kind == "grip":
            self.n_grip += 1
        elif ev.kind == "partial":
            self.n_partial += 1
        else:
            self.n_saturated += 1
        if ev.slide:
            self.slide_mu = ev.u if self.slide_mu is None else min(self.slide_mu, ev.u)

    def merged(self, other: MaterialEvidence) -> MaterialEvidence:
        """The evidence of both (disjoint observations: each robot's own)."""
        slide = [m for m in (self.slide_mu, other.slide_mu) if m is not None]
        return MaterialEvidence(
            loglik=self.loglik + other.loglik,
            n_grip=self.n_grip + other.n_grip,
            n_partial=self.n_partial + other.n_partial,
            n_saturated=self.n_saturated + other.n_saturated,
            slide_mu=min(slide) if slide else None,
        )


@dataclass(frozen=True, slots=True)
class Posterior:
    """A material's posterior on mu: mean, std and the value the map uses."""

    prior_mean: float
    mean: float
    std: float
    used: float
    n: int
    slid: bool

    def explain(self) -> str:
        """One line for a cell's explanation.

        E.g. 'VLM 0.50; 14 slip observations: 0.21 +- 0.03'.
        """
        if self.n == 0:
            return f"VLM {self.prior_mean:.2f}; no slip observations"
        text = (
            f"VLM {self.prior_mean:.2f}; {self.n} slip observations: "
            f"{self.mean:.2f} +- {self.std:.2f}"
        )
        if self.slid:
            text += f"; SLID (mu {self.used:.2f})"
        elif abs(self.used - self.mean) > 0.005:
            text += f"; used {self.used:.2f}"
        return text


def posterior(
    prior_mean: float, prior_std: float, ev: MaterialEvidence, params: TractionParams
) -> Posterior:
    """The posterior on mu from the VLM's prior and the evidence, and its used value."""
    logp = prior_loglik(prior_mean, prior_std, params) + ev.loglik
    p = np.exp(logp - logp.max())
    p /= p.sum()
    mean = float(p @ MU_GRID)
    std = float(math.sqrt(max(float(p @ (MU_GRID - mean) ** 2), 0.0)))
    return Posterior(
        prior_mean=prior_mean,
        mean=mean,
        std=std,
        used=used_mu(prior_mean, p, ev, params),
        n=ev.n,
        slid=ev.slide_mu is not None,
    )


def used_mu(prior_mean: float, p: F64, ev: MaterialEvidence, params: TractionParams) -> float:
    """The mu the map uses: the posterior's quantile (or mean), with the safety rules.

    * never above the prior mean with fewer than ``min_obs_to_raise``
      observations; above it, never past the posterior's ``raise_quantile``
      nor more than ``max_raise`` (a noisy or wrong observation must not make
      a surface look safer);
    * lowering is free: evidence that the ground is worse is acted on at once;
    * a slide pins mu at or below what the slide measured.
    """
    cdf = np.cumsum(p)
    if params.quantile is None:
        value = float(p @ MU_GRID)
    else:
        value = float(np.interp(params.quantile, cdf, MU_GRID))
    if value > prior_mean:
        if ev.n < params.min_obs_to_raise:
            value = prior_mean
        else:
            tail = float(np.interp(params.raise_quantile, cdf, MU_GRID))
            value = min(value, max(tail, prior_mean), prior_mean + params.max_raise)
    if ev.slide_mu is not None:
        value = min(value, ev.slide_mu)
    return value


@dataclass(slots=True)
class EstimatorCounters:
    """What the estimator took and what it dropped, and why."""

    samples: int = 0
    windows: int = 0
    evidence: int = 0
    dropped_gap: int = 0
    dropped_backwards: int = 0
    dropped_mixed: int = 0
    dropped_slow: int = 0
    dropped_alpha: int = 0
    dropped_inconsistent: int = 0
    dropped_unsteady: int = 0
    dropped_bad_input: int = 0
    #: Partial-slip windows taken as a bound only: |u| under 2 sigma_u.
    partial_at_no_traction: int = 0


@dataclass(slots=True)
class _Sample:
    t: float
    pos: F64  # (3,) m, world
    fwd: F64  # (3,) unit base x axis, world
    v_wheel: float
    alpha: float
    alpha_pose: float
    material: int


class TractionEstimator:
    """Traction evidence from the localised pose and wheel odometry.

    Feed it one :meth:`observe` per odometry message; it returns an
    :class:`Evidence` when a window of ``window_s`` closes with usable data.
    Inside a window the pose's position is fitted by a quadratic in time (least
    squares), giving the speed and acceleration along base x at the window's
    middle without differentiating noise twice; the wheel speed is the
    window's mean. A window is dropped (and counted) when the material under
    the robot changes inside it, a gap or time going backwards breaks it, the
    robot is too slow for slip to mean anything, or the map's pitch and the
    pose's disagree.
    """

    def __init__(self, params: TractionParams | None = None) -> None:
        self.params = params or TractionParams()
        self.counters = EstimatorCounters()
        self._win: deque[_Sample] = deque()

    def reset(self) -> None:
        self._win.clear()

    def observe(  # noqa: PLR0917 - one odometry message's fields, in order
        self,
        t_s: float,
        position_w: npt.ArrayLike,
        forward_w: npt.ArrayLike,
        v_wheel: float,
        alpha: float,
        material: int,
    ) -> Evidence | None:
        """One odometry message.

        t_s: its stamp (s). position_w: the localised base position (3,), m,
        world frame. forward_w: the base x axis (3,), world frame (its z is
        the pose's pitch). v_wheel: the forward speed the wheel speeds imply
        (m/s, odometry twist linear.x). alpha: the pitch along base x (rad, +
        nose-up) from the map's slope under the robot. material: the friction
        layer's material id under the robot (< 0: none; no evidence).
        """
        c = self.counters
        c.samples += 1
        pos = np.asarray(position_w, dtype=np.float64).reshape(3)
        fwd = np.asarray(forward_w, dtype=np.float64).reshape(3)
        # Checks on Python floats: numpy's per-call overhead on 3-vectors was most of
        # this method's cost (travmap bench traction: ~35 -> ~10 us per message).
        fx, fy, fz = fwd.tolist()
        if not all(map(math.isfinite, (*pos.tolist(), fx, fy, fz, t_s, v_wheel, alpha))):
            c.dropped_bad_input += 1
            self.reset()
            return None
        norm = math.hypot(fx, fy, fz)
        if norm < 1e-6:
            c.dropped_bad_input += 1
            return None
        fwd = fwd / norm
        sample = _Sample(
            t_s, pos, fwd, v_wheel, alpha, math.asin(max(-1.0, min(1.0, fz / norm))), material
        )
        if self._win:
            last = self._win[-1].t
            if t_s <= last:
                c.dropped_backwards += 1
                self.reset()
            elif t_s - last > self.params.max_gap_s:
                c.dropped_gap += 1
                self.reset()
        self._win.append(sample)
        if self._win[-1].t - self._win[0].t < self.params.window_s:
            return None
        window = list(self._win)
        self._win.clear()
        self._win.append(sample)  # the boundary sample starts the next window too
        return self._close(window)

    def _close(self, w: list[_Sample]) -> Evidence | None:
        p, c = self.params, self.counters
        c.windows += 1
        if len(w) < p.min_samples:
            c.dropped_gap += 1
            return None
        mats = {s.material for s in w}
        if len(mats) != 1 or next(iter(mats)) < 0:
            c.dropped_mixed += 1
            return None
        t = np.array([s.t for s in w])
        tm = 0.5 * (t[0] + t[-1])
        fwd = w[len(w) // 2].fwd
        along = np.array([s.pos @ fwd for s in w])
        # along(t) = c0 + v (t - tm) + a/2 (t - tm)^2
        A = np.stack([np.ones_like(t), t - tm, 0.5 * (t - tm) ** 2], axis=1)
        coef, *_ = np.linalg.lstsq(A, along, rcond=None)
        v, a = float(coef[1]), float(coef[2])
        resid = along - A @ coef
        v_wk = np.array([s.v_wheel for s in w])
        v_k = coef[1] + coef[2] * (t - tm)
        # The wheels must keep one regime through the window: their speed
        # follows the body's (fitted) speed with a steady offset, else the
        # window straddles a spin starting or ending.
        off = v_wk - v_k
        if float(np.sqrt(np.mean(resid**2))) > p.max_fit_residual_m or float(np.std(off)) > max(
            0.25 * float(np.mean(np.abs(v_k))), 0.03
        ):
            c.dropped_unsteady += 1
            return None
        v_w = float(np.mean(v_wk))
        # Standard errors from the window itself: the fit's (residual variance
        # times the normal matrix's inverse) and the wheel speed's mean.
        dof = max(len(w) - 3, 1)
        cov = float(resid @ resid) / dof * np.linalg.inv(A.T @ A)
        se_v = math.sqrt(max(cov[1, 1], 0.0))
        se_a = math.sqrt(max(cov[2, 2], 0.0))
        se_vw = float(np.std(off)) / math.sqrt(len(w))
        alpha_map = float(np.mean([s.alpha for s in w]))
        alpha_pose = float(np.mean([s.alpha_pose for s in w]))
        if abs(alpha_map - alpha_pose) > p.max_alpha_mismatch_rad:
            c.dropped_alpha += 1
            return None
        # The force balance takes the body's own pitch, the localised pose's: gravity
        # pulls the body as it is tilted. The map's pitch is its check (a wrong slope
        # sign, a map not there yet). At a ramp's foot, where a climb on snow stalls,
        # the map's height difference over +-0.5 m straddles the kink and reads 1-2 deg
        # low, which made u, and so the snow's mu, read 20 % low (0.16 for 0.20).
        alpha = alpha_pose
        if max(abs(v), abs(v_w)) < p.min_speed_m_s:
            c.dropped_slow += 1
            return None
        u = traction_used(a, alpha, v if v != 0.0 else v_w, p.rolling_resistance)
        s = slip_ratio(v_w, v)
        speed = max(abs(v), abs(v_w))
        sig_u = math.hypot(p.sigma_u, se_a / (G * math.cos(alpha)))
        sig_s = math.hypot(p.sigma_slip, math.hypot(se_v, se_vw) / speed)
        au, aslip = abs(u), abs(s)
        if aslip < p.grip_slip:
            kind: EvidenceKind = "grip"
        elif aslip > p.saturated_slip:
            kind = "saturated"
        else:
            kind = "partial"
        if kind == "partial" and au < 2 * sig_u:
            # Slip at next to no traction says nothing of mu: the curve is flat at
            # u = 0, so a few % of slip there (a wheel radius a little off, a turn's
            # odometry) would read as mu ~ u, ice on dry concrete. A bound only.
            kind = "grip"
            c.partial_at_no_traction += 1
        if kind != "grip" and au > 2 * p.sigma_u and (u > 0) != (s > 0):
            # Slip against the traction's sign: the odometry or pose is wrong.
            c.dropped_inconsistent += 1
            return None
        # Sliding: saturated while braking, or the body moving against the wheels.
        slide = kind == "saturated" and (u < 0 or (v * v_w < 0))
        c.evidence += 1
        return Evidence(
            material=next(iter(mats)),
            kind=kind,
            u=au,
            slip=aslip,
            alpha=alpha,
            t_s=float(t[-1]),
            slide=slide,
            sigma_u=sig_u,
            sigma_slip=sig_s,
        )


EVIDENCE_FORMAT = 1
"""Version of :func:`evidence_to_dict`'s layout (the cache file, the fleet's wire and table)."""


def evidence_to_dict(ev: MaterialEvidence) -> dict[str, object]:
    """A JSON-ready form: the log-likelihood as base64 little-endian float32 on MU_GRID."""
    ll = np.asarray(ev.loglik, dtype="<f4")
    return {
        "grid": [float(MU_GRID[0]), float(MU_GRID[-1]), len(MU_GRID)],
        "loglik_f32": base64.b64encode(ll.tobytes()).decode("ascii"),
        "n_grip": ev.n_grip,
        "n_partial": ev.n_partial,
        "n_saturated": ev.n_saturated,
        "slide_mu": ev.slide_mu,
    }


def evidence_from_dict(d: object, where: str = "evidence") -> MaterialEvidence:
    """Inverse of :func:`evidence_to_dict`, checked.

    Raises ``ValueError`` naming ``where`` and the field.
    """
    if not isinstance(d, dict):
        msg = f"{where}: expected an object, got {type(d).__name__}"
        raise ValueError(msg)
    grid = d.get("grid")
    want = [float(MU_GRID[0]), float(MU_GRID[-1]), len(MU_GRID)]
    if grid != want:
        msg = f"{where}.grid: {grid!r} is not this build's mu grid {want}"
        raise ValueError(msg)
    raw = d.get("loglik_f32")
    try:
        buf = base64.b64decode(raw, validate=True) if isinstance(raw, str) else b""
    except ValueError:
        buf = b""
    if len(buf) != 4 * len(MU_GRID):
        msg = f"{where}.loglik_f32: not {len(MU_GRID)} base64 float32 values"
        raise ValueError(msg)
    ll = np.frombuffer(buf, dtype="<f4").astype(np.float64)
    if not np.all(np.isfinite(ll)) or ll.max() > 1e-3:
        # A log-likelihood is <= 0 here (every term is).
        msg = f"{where}.loglik_f32: must be finite and <= 0"
        raise ValueError(msg)
    counts = {}
    for key in ("n_grip", "n_partial", "n_saturated"):
        v = d.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            msg = f"{where}.{key}: must be an integer >= 0, got {v!r}"
            raise ValueError(msg)
        counts[key] = v
    slide = d.get("slide_mu")
    bad_number = isinstance(slide, bool) or not isinstance(slide, int | float)
    if slide is not None and (bad_number or not 0 <= slide <= MU_GRID[-1]):
        msg = f"{where}.slide_mu: must be null or a mu in [0, {MU_GRID[-1]}], got {slide!r}"
        raise ValueError(msg)
    return MaterialEvidence(
        loglik=ll,
        n_grip=counts["n_grip"],
        n_partial=counts["n_partial"],
        n_saturated=counts["n_saturated"],
        slide_mu=None if slide is None else float(slide),
    )
