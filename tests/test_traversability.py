"""Traversability (eqs. 11-15), the int8 edge and cell explanations."""

from __future__ import annotations

import json
import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from schemas.grid import GridSpec
from workers.friction import friction_occupancy
from workers.grid import UNKNOWN, Window
from workers.traversability import (
    TravParams,
    compute_traversability,
    compute_traversability_reference,
    explain_cell,
    to_occupancy_int8,
    trav_occupancy,
    traversability_t,
)

Compute = Callable[..., tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]]
mus = st.floats(0.0, 1.5)
alphas = st.floats(0.0, math.pi / 2)


# ---------------------------------------------------------------- worked values (METHOD.md §4)


@pytest.mark.parametrize(
    ("mu", "alpha_deg", "expected"),
    [
        # T = 0.2 cos(20.74) - sin(20.74) = 0.18704 - 0.35416 = -0.16712 -> 116.7, clamped.
        (0.2, 20.74, 100.0),
        # T = 0.5 * 0.96054 - 0.27815 = 0.20212 -> 79.8
        (0.5, 16.15, 79.8),
        # T = 0.8 * 0.98807 - 0.15401 = 0.63644 -> 36.4
        (0.8, 8.86, 36.4),
        # T = 0.75 -> 25.0
        (0.75, 0.0, 25.0),
    ],
)
def test_worked_values(mu: float, alpha_deg: float, expected: float) -> None:
    assert float(trav_occupancy(mu, math.radians(alpha_deg))) == pytest.approx(expected, abs=0.05)


def test_unclamped_value_of_the_first_worked_case() -> None:
    t = float(traversability_t(0.2, math.radians(20.74)))
    assert 100 * (1 - t) == pytest.approx(116.7, abs=0.05)


def test_clamps_and_nan() -> None:
    # mu > 1 on flat ground: T = 1.4 > 1 -> 100 (1 - 1.4) = -40 -> 0 (FREE).
    assert float(trav_occupancy(1.4, 0.0)) == 0.0
    out = trav_occupancy(np.array([np.nan, 0.5]), np.array([0.1, np.nan]))
    assert np.isnan(out).all()


# ---------------------------------------------------------------- properties


@given(
    hnp.arrays(np.float64, 20, elements=st.one_of(mus, st.just(math.nan))),
    hnp.arrays(np.float64, 20, elements=st.one_of(alphas, st.just(math.nan))),
)
def test_occupancy_range_and_int8_edge(
    mu: npt.NDArray[np.float64], alpha: npt.NDArray[np.float64]
) -> None:
    o = trav_occupancy(mu, alpha)
    known = ~np.isnan(o)
    assert np.array_equal(known, ~np.isnan(mu) & ~np.isnan(alpha))
    assert ((o[known] >= 0) & (o[known] <= 100)).all()
    q = to_occupancy_int8(o)
    assert q.dtype == np.int8
    assert (q[~known] == UNKNOWN).all()
    assert ((q[known] >= 0) & (q[known] <= 100)).all()
    assert (np.abs(q[known] - o[known]) <= 0.5).all()


# Tolerance 1e-9: cos and sin are correctly rounded only to an ulp, so exact
# monotonicity between two nearly equal angles is not guaranteed in floats.
@given(mus, mus, alphas)
def test_non_increasing_in_mu(mu1: float, mu2: float, alpha: float) -> None:
    lo, hi = sorted((mu1, mu2))
    assert float(trav_occupancy(hi, alpha)) <= float(trav_occupancy(lo, alpha)) + 1e-9


@given(mus, alphas, alphas)
def test_non_decreasing_in_alpha(mu: float, a1: float, a2: float) -> None:
    lo, hi = sorted((a1, a2))
    assert float(trav_occupancy(mu, hi)) >= float(trav_occupancy(mu, lo)) - 1e-9


def test_int8_rounding_and_bad_values() -> None:
    q = to_occupancy_int8(np.array([[79.8, 36.4, np.nan], [0.0, 100.0, 25.5]], np.float32))
    assert q.tolist() == [[80, 36, -1], [0, 100, 26]]
    with pytest.raises(ValueError, match=r"\[0, 100\]"):
        to_occupancy_int8(np.array([101.0]))
    with pytest.raises(ValueError, match=r"\[0, 100\]"):
        to_occupancy_int8(np.array([np.inf]))


# ---------------------------------------------------------------- the layer kernel


def layers() -> tuple[npt.NDArray[np.float32], ...]:
    alpha = np.full((3, 4), np.nan, np.float32)
    fric_o = np.full((3, 4), np.nan, np.float32)
    fric_c = np.full((3, 4), np.nan, np.float32)
    # (0, 0): both known -> measured. (0, 1): slope only. (0, 2): friction only.
    alpha[0, 0], fric_o[0, 0], fric_c[0, 0] = math.radians(16.15), friction_occupancy(0.5), 0.7
    alpha[0, 1] = math.radians(8.86)
    fric_o[0, 2], fric_c[0, 2] = friction_occupancy(0.8), 0.9
    alpha[2, 3], fric_o[2, 3], fric_c[2, 3] = 0.0, friction_occupancy(0.75), 0.4
    return alpha, fric_o, fric_c


@pytest.mark.parametrize("compute", [compute_traversability, compute_traversability_reference])
def test_compute_traversability_skips_cells_without_friction(compute: Compute) -> None:
    alpha, fo, fc = layers()
    trav, conf = compute(alpha, fo, fc, Window.full((3, 4)), TravParams())
    assert trav.dtype == conf.dtype == np.float32
    assert trav[0, 0] == pytest.approx(79.8, abs=0.05)
    assert conf[0, 0] == pytest.approx(0.7)
    assert trav[2, 3] == pytest.approx(25.0, abs=1e-3)
    known = ~np.isnan(trav)
    assert known.sum() == 2  # the paper skips (0, 1); (0, 2) has no slope
    assert np.array_equal(known, ~np.isnan(conf))


@pytest.mark.parametrize("compute", [compute_traversability, compute_traversability_reference])
def test_mu_default_fills_slope_cells_with_low_confidence(compute: Compute) -> None:
    alpha, fo, fc = layers()
    params = TravParams(mu_default=0.8, mu_default_confidence=0.1)
    trav, conf = compute(alpha, fo, fc, Window.full((3, 4)), params)
    # (0, 1): alpha 8.86 deg with mu 0.8 -> 36.4 (worked value), confidence 0.1.
    assert trav[0, 1] == pytest.approx(36.4, abs=0.05)
    assert conf[0, 1] == pytest.approx(0.1)
    assert np.isnan(trav[0, 2])  # still no slope


def test_window_result_is_window_shaped() -> None:
    alpha, fo, fc = layers()
    trav, _ = compute_traversability(alpha, fo, fc, Window(2, 3, 2, 4))
    assert trav.shape == (1, 2)
    assert np.isnan(trav[0, 0])
    assert trav[0, 1] == pytest.approx(25.0, abs=1e-3)
    with pytest.raises(ValueError, match="window"):
        compute_traversability(alpha, fo, fc, Window(0, 4, 0, 4))
    with pytest.raises(ValueError, match="fric_c"):
        compute_traversability(alpha, fo, fc[:2], Window(0, 1, 0, 1))


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**32 - 1), st.one_of(st.none(), mus))
def test_fast_agrees_with_reference(seed: int, mu_default: float | None) -> None:
    """Tolerance: 1e-3 occupancy (float32 against float64 math), confidences exact."""
    rng = np.random.default_rng(seed)
    alpha = rng.uniform(0, 1.5, (12, 9)).astype(np.float32)
    alpha[rng.random((12, 9)) < 0.3] = np.nan
    fo = rng.uniform(1, 100, (12, 9)).astype(np.float32)
    fo[rng.random((12, 9)) < 0.3] = np.nan
    fc = rng.uniform(0, 1, (12, 9)).astype(np.float32)
    window = Window(1, 11, 2, 9)
    params = TravParams(mu_default=mu_default)
    t1, c1 = compute_traversability(alpha, fo, fc, window, params)
    t2, c2 = compute_traversability_reference(alpha, fo, fc, window, params)
    np.testing.assert_allclose(t1, t2, atol=1e-3)
    np.testing.assert_array_equal(c1, c2)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"mu_max": -1.0}, "mu_max"),
        ({"alpha_max_rad": 2.0}, "alpha_max_rad"),
        ({"mu_default": 2.0}, "mu_default"),
        ({"mu_default_confidence": 0.0}, "mu_default_confidence"),
    ],
)
def test_trav_params_name_the_bad_field(kwargs: dict[str, float], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        TravParams(**kwargs)  # type: ignore[arg-type]


# ---------------------------------------------------------------- explanations


SPEC = GridSpec(origin_x=10.0, origin_y=-2.0, resolution=0.25, width=4, height=3)


def map_layers() -> dict[str, npt.NDArray[np.generic]]:
    alpha, fo, fc = layers()
    trav, conf = compute_traversability(alpha, fo, fc, Window.full((3, 4)))
    interp = np.zeros((3, 4), bool)
    trav[1, 1], conf[1, 1], interp[1, 1] = 50.0, 0.6, True
    material = np.full((3, 4), -1, np.int16)
    material[0, 0] = 2
    slope_t = np.full((3, 4), np.nan)
    fric_t = np.full((3, 4), np.nan)
    slope_t[0, 0], fric_t[0, 0] = 4.0, 7.5
    return {
        "alpha": alpha,
        "fric_o": fo,
        "fric_c": fc,
        "trav": trav,
        "trav_c": conf,
        "interp": interp,
        "material": material,
        "slope_t": slope_t,
        "fric_t": fric_t,
    }


def test_explain_measured_cell() -> None:
    # Cell (0, 0) spans x in [10, 10.25), y in [-2, -1.75).
    e = explain_cell(map_layers(), SPEC, 10.1, -1.9, 10.0, {2: "osb"})
    assert (e.i, e.j, e.x, e.y) == (0, 0, 10.125, -1.875)
    assert e.source == "measured"
    assert e.alpha_deg == pytest.approx(16.15, abs=1e-4)
    assert e.mu == pytest.approx(0.5, abs=1e-6)
    assert e.material == "osb"
    assert e.confidence == pytest.approx(0.7)
    assert e.age_s == pytest.approx(2.5)  # since the newer input, friction at 7.5 s
    assert e.o_trav == pytest.approx(79.8, abs=0.05)
    # Eq. 3: 100 * 0.28187 / 1.22 = 23.1
    assert e.o_slope == pytest.approx(100 * math.radians(16.15) / 1.22, abs=1e-4)
    assert e.o_friction == pytest.approx(1 + 99 * 0.5 / 1.5, abs=1e-4)
    d = e.to_dict()
    assert json.loads(json.dumps(d)) == d


def test_explain_interpolated_and_unknown_cells() -> None:
    L = map_layers()
    e = explain_cell(L, SPEC, 10.3, -1.7, 0.0, {})
    assert (e.i, e.j, e.source, e.o_trav) == (1, 1, "interpolated", 50.0)
    assert e.alpha_deg is None
    assert e.material is None
    assert e.age_s is None
    u = explain_cell(L, SPEC, 10.9, -1.6, 0.0, {})
    assert (u.source, u.o_trav, u.confidence) == ("unknown", None, None)
    # A slope-only cell is unknown, but still explains its slope.
    s = explain_cell(L, SPEC, 10.3, -1.9, 0.0, {})
    assert s.source == "unknown"
    assert s.alpha_deg == pytest.approx(8.86, abs=1e-4)
    assert s.mu is None


def test_explain_rejects_points_outside_and_bad_layers() -> None:
    with pytest.raises(ValueError, match="outside"):
        explain_cell(map_layers(), SPEC, 9.99, -1.9, 0.0, {})
    with pytest.raises(ValueError, match="outside"):
        explain_cell(map_layers(), SPEC, 10.1, -1.0, 0.0, {})
    with pytest.raises(ValueError, match="finite"):
        explain_cell(map_layers(), SPEC, math.nan, 0.0, 0.0, {})
    bad = map_layers()
    bad["trav"] = np.zeros((2, 2), np.float32)
    with pytest.raises(ValueError, match="'trav'"):
        explain_cell(bad, SPEC, 10.1, -1.9, 0.0, {})
