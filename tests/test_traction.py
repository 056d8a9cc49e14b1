"""workers.traction: friction from wheel slip, on drives with a known mu.

The drives come from workers.sim.slip (a traction-limited longitudinal
model, noisy pose and wheel odometry). Each test's bound is near what the
docs claim: mu within 0.03 of the truth where the wheels saturate or slip,
a bound only where they grip.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from workers.sim.slip import ProfileSegment, SlipDrive, SlipDriveParams, simulate_slip_drive
from workers.traction import (
    MU_GRID,
    Evidence,
    MaterialEvidence,
    TractionEstimator,
    TractionParams,
    evidence_loglik,
    posterior,
    slip_ratio,
    traction_used,
)
from workers.traversability import trav_occupancy

PRIOR_STD = 0.15


def _ramp(deg: float, mu: float, length: float = 6.0) -> list[ProfileSegment]:
    return [ProfileSegment(length_m=length, alpha_rad=math.radians(deg), material=1, mu=mu)]


def _feed(
    d: SlipDrive,
    est: TractionEstimator,
    *,
    alpha: np.ndarray | None = None,
    keep: np.ndarray | None = None,
) -> tuple[MaterialEvidence, list[Evidence]]:
    ev = MaterialEvidence()
    items: list[Evidence] = []
    al = d.alpha if alpha is None else alpha
    idx = np.arange(len(d.t_s)) if keep is None else np.flatnonzero(keep)
    for k in idx:
        e = est.observe(
            float(d.t_s[k]),
            d.position_w[k],
            d.forward_w[k],
            float(d.v_wheel[k]),
            float(al[k]),
            int(d.material[k]),
        )
        if e is not None:
            ev.add(e, est.params)
            items.append(e)
    return ev, items


def test_traction_used_is_the_incline_equation() -> None:
    # At rest on a slope the ground holds tan(alpha) (plus nothing: v = 0).
    assert traction_used(0.0, math.radians(20), 0.0, 0.02) == pytest.approx(
        math.tan(math.radians(20))
    )
    # Sliding down at a = g (mu cos a - sin a), no rolling resistance, read back as mu.
    mu, al = 0.2, math.radians(25)
    a = 9.80665 * (mu * math.cos(al) - math.sin(al))
    assert traction_used(a, al, -0.1, 0.0) == pytest.approx(mu)
    # Rolling resistance opposes motion: it adds to the traction needed going forward.
    assert traction_used(0.0, 0.0, 1.0, 0.02) == pytest.approx(0.02)
    assert traction_used(0.0, 0.0, -1.0, 0.02) == pytest.approx(-0.02)
    assert slip_ratio(1.0, 0.5) == pytest.approx(0.5)
    assert slip_ratio(0.5, 1.0) == pytest.approx(-0.5)
    assert slip_ratio(0.0, 0.0) == 0.0


def test_grip_only_bounds_mu_from_below() -> None:
    # Rubber (0.9) on a 10 deg climb: u ~ 0.2, the wheels grip.
    d = simulate_slip_drive(_ramp(10, 0.9), drive=SlipDriveParams(v0=0.6), seed=3)
    est = TractionEstimator()
    ev, items = _feed(d, est)
    assert len(items) >= 10
    assert sum(e.kind == "grip" for e in items) >= 0.7 * len(items)
    # Everything below the traction used is ruled out ...
    post = posterior(0.15, PRIOR_STD, ev, est.params)  # a VLM that said far too little
    assert post.mean > 0.2
    # ... but a bound is not a measurement: with a high prior, the posterior stays near it.
    post_hi = posterior(0.6, PRIOR_STD, ev, est.params)
    assert abs(post_hi.mean - 0.6) < 0.1


def test_a_slide_measures_mu_directly() -> None:
    # Snow (0.2) on a 15 deg descent: braking cannot hold it, the robot slides.
    d = simulate_slip_drive(_ramp(-15, 0.2), drive=SlipDriveParams(v0=0.3), seed=4)
    est = TractionEstimator()
    ev, items = _feed(d, est)
    assert any(e.kind == "saturated" and e.slide for e in items)
    post = posterior(0.5, PRIOR_STD, ev, est.params)
    assert post.mean == pytest.approx(0.2, abs=0.03)
    assert post.slid


def test_spinning_uphill_measures_mu_directly() -> None:
    # Snow (0.2) on 12 deg: tan 12 + c_rr = 0.23 > 0.2: the wheels spin.
    d = simulate_slip_drive(
        _ramp(12, 0.2, 10.0), drive=SlipDriveParams(v0=0.6, max_duration_s=20), seed=5
    )
    est = TractionEstimator()
    ev, items = _feed(d, est)
    assert items
    assert all(e.kind == "saturated" for e in items)
    assert posterior(0.5, PRIOR_STD, ev, est.params).mean == pytest.approx(0.2, abs=0.03)


def test_partial_slip_gives_the_slip_slope_estimate() -> None:
    # OSB (0.5) on 15 deg: u ~ 0.29 = 58 % of mu: slip below saturation.
    d = simulate_slip_drive(_ramp(15, 0.5), drive=SlipDriveParams(v0=0.6), seed=6)
    est = TractionEstimator()
    ev, items = _feed(d, est)
    assert sum(e.kind == "partial" for e in items) >= 0.7 * len(items)
    post = posterior(0.8, PRIOR_STD, ev, est.params)  # a VLM that said far too much
    assert post.mean == pytest.approx(0.5, abs=0.05)  # the MAE target
    assert post.std < 0.05


def test_the_force_balance_takes_the_poses_pitch_the_map_only_checks_it() -> None:
    # At a ramp's foot the map's pitch (a height difference over +-0.5 m) straddles
    # the kink and reads low: 1.5 deg here, inside the 4 deg check. The body is
    # pitched as the pose says, and u must come from that: with the map's pitch,
    # tan(10.5 deg) for tan(12 deg) read snow's 0.20 as ~0.17 (slip-ramps, before).
    d = simulate_slip_drive(
        _ramp(12, 0.2, 10.0), drive=SlipDriveParams(v0=0.6, max_duration_s=20), seed=5
    )
    est = TractionEstimator()
    ev, items = _feed(d, est, alpha=d.alpha - math.radians(1.5))
    assert items
    assert all(e.alpha == pytest.approx(math.radians(12), abs=math.radians(0.3)) for e in items)
    assert posterior(0.5, PRIOR_STD, ev, est.params).mean == pytest.approx(0.2, abs=0.02)


def test_slip_at_next_to_no_traction_is_a_bound_not_a_measurement() -> None:
    # Flat concrete (0.75) at cruise: u is rolling resistance, 0.02. Wheel odometry
    # 5 % fast (a worn tyre's radius, a turn) reads as 5 % slip, which the slip
    # curve would explain only by mu ~ u: ice. It must stay a bound (mu >= u).
    flat = [ProfileSegment(length_m=8.0, alpha_rad=0.0, material=1, mu=0.75)]
    d = simulate_slip_drive(flat, drive=SlipDriveParams(v0=0.6), seed=7)
    d = dataclasses.replace(d, v_wheel=d.v_wheel * 1.05)
    est = TractionEstimator()
    ev, items = _feed(d, est)
    assert len(items) >= 10
    assert all(e.kind == "grip" for e in items), {e.kind for e in items}
    assert est.counters.partial_at_no_traction >= 10
    post = posterior(0.66, 0.05, ev, est.params)
    assert post.used == pytest.approx(0.66, abs=0.01)


def test_a_wrong_slope_sign_is_refused_not_believed() -> None:
    # The map's pitch with the wrong sign (a slope without its direction):
    # the estimator sees it disagree with the pose's pitch and drops the window.
    d = simulate_slip_drive(_ramp(-15, 0.2), drive=SlipDriveParams(v0=0.3), seed=4)
    est = TractionEstimator()
    ev, items = _feed(d, est, alpha=-d.alpha)
    assert not items
    assert est.counters.dropped_alpha >= 5
    assert ev.n == 0


def test_odometry_dropouts_cost_windows_not_accuracy() -> None:
    d = simulate_slip_drive(_ramp(15, 0.5), drive=SlipDriveParams(v0=0.6), seed=7)
    keep = np.ones(len(d.t_s), dtype=bool)
    for start in range(40, len(keep), 120):  # 0.6 s gone every 2.4 s
        keep[start : start + 30] = False
    est = TractionEstimator()
    ev, _ = _feed(d, est, keep=keep)
    assert est.counters.dropped_gap >= 3
    assert posterior(0.8, PRIOR_STD, ev, est.params).mean == pytest.approx(0.5, abs=0.04)


def test_a_clock_jump_starts_a_new_window() -> None:
    d = simulate_slip_drive(_ramp(-15, 0.2), drive=SlipDriveParams(v0=0.3), seed=8)
    t = d.t_s.copy()
    t[len(t) // 2 :] -= 10.0  # time goes backwards half way
    jumped = dataclasses.replace(d, t_s=t)
    est = TractionEstimator()
    ev, items = _feed(jumped, est)
    assert est.counters.dropped_backwards == 1
    assert all(e.t_s <= t[len(t) // 2 - 1] or e.t_s >= t[len(t) // 2] for e in items)
    assert posterior(0.5, PRIOR_STD, ev, est.params).mean == pytest.approx(0.2, abs=0.03)


def test_bad_samples_are_counted_and_dropped() -> None:
    est = TractionEstimator()
    assert est.observe(0.0, [math.nan, 0, 0], [1, 0, 0], 0.5, 0.0, 1) is None
    assert est.observe(0.02, [0, 0, 0], [0, 0, 0], 0.5, 0.0, 1) is None
    assert est.counters.dropped_bad_input == 2
    with pytest.raises(ValueError, match="grip_slip"):
        TractionParams(grip_slip=0.5)


def _saturated(mu: float, t: float = 0.0) -> Evidence:
    return Evidence(material=1, kind="saturated", u=mu, slip=0.6, alpha=0.2, t_s=t)


def test_one_outlier_never_makes_a_surface_look_safer() -> None:
    p = TractionParams()
    ev = MaterialEvidence()
    ev.add(_saturated(1.2), p)  # one window claiming mu = 1.2 on a 0.4 prior
    post = posterior(0.4, 0.1, ev, p)
    assert post.mean > 0.5  # the posterior believes it ...
    assert post.used <= 0.4  # ... the map does not, yet
    for k in range(10):
        ev.add(_saturated(1.2, k), p)
    # Many consistent windows raise it, but never past the bound.
    assert posterior(0.4, 0.1, ev, p).used == pytest.approx(0.4 + p.max_raise)


def test_a_raise_goes_no_higher_than_the_posteriors_lower_tail() -> None:
    # Partial slip on rubber says ~0.8 where the VLM said 0.55. Three scattered
    # windows move the mean up; the map takes only the posterior's 5 % quantile,
    # which many consistent windows move up too (never past max_raise).
    p = TractionParams()

    def partial(mu: float, t: float) -> Evidence:
        u = 0.38
        return Evidence(material=1, kind="partial", u=u, slip=p.slip_s0 * math.atanh(u / mu),
                        alpha=0.35, t_s=t, sigma_slip=0.008)  # fmt: skip

    few = MaterialEvidence()
    for k, mu in enumerate((0.7, 0.95, 0.8)):
        few.add(partial(mu, k), p)
    post_few = posterior(0.55, 0.1, few, p)
    assert post_few.mean > 0.7
    assert 0.55 <= post_few.used < post_few.mean - 0.05
    many = MaterialEvidence()
    for k in range(30):
        many.add(partial(0.8 + 0.05 * math.sin(k), k), p)
    post_many = posterior(0.55, 0.1, many, p)
    assert post_many.used > post_few.used
    assert post_many.used == pytest.approx(0.8, abs=0.06)
    assert post_many.used <= 0.55 + p.max_raise + 1e-9


def test_lowering_is_immediate_and_a_slide_is_lethal_on_its_slope() -> None:
    p = TractionParams()
    ev = MaterialEvidence()
    alpha = math.radians(15)
    ev.add(
        Evidence(material=1, kind="saturated", u=0.2, slip=0.6, alpha=-alpha, t_s=0.0, slide=True),
        p,
    )
    post = posterior(0.6, 0.1, ev, p)  # the VLM said 0.6: T = 0.32 on 15 deg, drivable
    assert post.slid
    assert post.used <= 0.2
    assert float(trav_occupancy(0.6, alpha)) < 100
    assert float(trav_occupancy(post.used, alpha)) == 100  # lethal in the next grid
    assert "SLID" in post.explain()


def test_merging_two_robots_adds_their_evidence_once() -> None:
    p = TractionParams()
    a, b = MaterialEvidence(), MaterialEvidence()
    a.add(_saturated(0.21), p)
    b.add(_saturated(0.19), p)
    b.add(_saturated(0.2, 1.0), p)
    ab, ba = a.merged(b), b.merged(a)
    np.testing.assert_allclose(ab.loglik, ba.loglik)
    assert ab.n == 3
    both = MaterialEvidence()
    for e in (_saturated(0.21), _saturated(0.19), _saturated(0.2, 1.0)):
        both.add(e, p)
    np.testing.assert_allclose(ab.loglik, both.loglik)
    assert posterior(0.5, 0.15, ab, p).std < posterior(0.5, 0.15, a, p).std


def test_grip_likelihood_is_a_bound_partial_is_a_peak() -> None:
    p = TractionParams()
    grip = evidence_loglik(Evidence(material=1, kind="grip", u=0.3, slip=0.0, alpha=0.2, t_s=0), p)
    assert grip[MU_GRID < 0.15].max() < grip.max() - 10  # 5 sigma below u: ruled out
    assert grip[MU_GRID > 0.6].min() > grip.max() - 1  # far above u: all alike
    part = evidence_loglik(
        Evidence(material=1, kind="partial", u=0.3, slip=0.08, alpha=0.2, t_s=0), p
    )
    mu_hat = 0.3 / math.tanh(1.0)  # slip = s0: u = mu tanh(1)
    assert MU_GRID[int(np.argmax(part))] == pytest.approx(mu_hat, abs=0.01)
