"""Interpolation of unknown cells (eqs. 16-18): fast path and per-cell reference."""

from __future__ import annotations

import itertools
import random
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from workers.grid import Window
from workers.interpolation import (
    InterpResult,
    fold_confidence,
    interpolate,
    interpolate_reference,
)

Interp = Callable[..., InterpResult]
IMPLS: list[Interp] = [interpolate, interpolate_reference]
IDS = ["fast", "reference"]


def empty(n: int = 5) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    return np.full((n, n), np.nan, np.float32), np.full((n, n), np.nan, np.float32)


@pytest.mark.parametrize("interp", IMPLS, ids=IDS)
def test_eq16_to_18_hand_case(interp: Interp) -> None:
    trav, conf = empty()
    # Around the centre (2, 2): a neighbour at Chebyshev distance 1 (d = 2)
    # and one at distance 2 (d = 1).
    trav[1, 2], conf[1, 2] = 40.0, 0.8
    trav[0, 4], conf[0, 4] = 80.0, 0.5
    measured = ~np.isnan(trav)
    res = interp(trav, conf, measured, Window.full((5, 5)))
    # Eq. 16: (0.8 * 2 * 40 + 0.5 * 1 * 80) / (0.8 * 2 + 0.5 * 1) = 104 / 2.1
    assert res.values[2, 2] == pytest.approx(104 / 2.1, abs=1e-4)
    # Eq. 18 from the first c_i: 0.8, then with 0.5: 0.4 / (0.4 + 0.1) = 0.8
    assert res.confidence[2, 2] == pytest.approx(0.8, abs=1e-6)
    assert res.interp_mask[2, 2]
    # Cell (4, 0) reaches neither (Chebyshev 3 and 4): stays unknown.
    assert np.isnan(res.values[4, 0])
    assert not res.interp_mask[4, 0]
    # Measured cells keep their values and are not marked.
    assert res.values[1, 2] == 40.0
    assert res.confidence[0, 4] == 0.5
    assert not res.interp_mask[measured].any()


@pytest.mark.parametrize("interp", IMPLS, ids=IDS)
def test_three_contributors(interp: Interp) -> None:
    trav, conf = empty()
    trav[2, 1], conf[2, 1] = 10.0, 0.6  # d = 2
    trav[3, 3], conf[3, 3] = 20.0, 0.8  # d = 2
    trav[4, 4], conf[4, 4] = 90.0, 0.3  # d = 1
    res = interp(trav, conf, ~np.isnan(trav), Window(2, 3, 2, 3))
    # (0.6*2*10 + 0.8*2*20 + 0.3*1*90) / (1.2 + 1.6 + 0.3) = (12 + 32 + 27) / 3.1
    assert res.values[0, 0] == pytest.approx(71 / 3.1, abs=1e-4)
    # 0.6 (+) 0.8 = 0.48 / 0.56 = 0.857143; (+) 0.3:
    # 0.257143 / (0.257143 + 0.142857 * 0.7) = 0.257143 / 0.357143 = 0.72
    assert res.confidence[0, 0] == pytest.approx(0.72, abs=1e-5)


@pytest.mark.parametrize("interp", IMPLS, ids=IDS)
def test_never_chains_from_interpolated_cells(interp: Interp) -> None:
    trav, conf = empty(7)
    trav[0, 0], conf[0, 0] = 50.0, 0.9
    res = interp(trav, conf, ~np.isnan(trav), Window.full((7, 7)))
    filled = res.interp_mask
    # Exactly the 5x5 reach of (0, 0), less itself: rows/cols 0..2.
    expected = np.zeros((7, 7), bool)
    expected[:3, :3] = True
    expected[0, 0] = False
    assert np.array_equal(filled, expected)
    # Filling the result in and running again still fills nothing farther.
    again = interp(res.values, res.confidence, ~np.isnan(trav), Window.full((7, 7)))
    assert np.array_equal(again.interp_mask, expected)


@pytest.mark.parametrize("interp", IMPLS, ids=IDS)
def test_radius_one_and_three(interp: Interp) -> None:
    trav, conf = empty(9)
    trav[4, 4], conf[4, 4] = 30.0, 0.7
    for radius, reach in ((1, 3), (3, 7)):
        res = interp(trav, conf, ~np.isnan(trav), Window.full((9, 9)), radius=radius)
        assert int(res.interp_mask.sum()) == reach * reach - 1
        assert np.nanmax(res.values) == pytest.approx(30.0)


@pytest.mark.parametrize("interp", IMPLS, ids=IDS)
def test_reads_only_the_window_grown_by_the_radius(interp: Interp) -> None:
    # A "measured" NaN far away is invalid input, but outside the window's
    # reach it is never read, which shows the cost is the window's.
    trav, conf = empty(20)
    trav[10, 10], conf[10, 10] = 40.0, 0.5
    measured = ~np.isnan(trav)
    measured[0, 0] = True
    res = interp(trav, conf, measured, Window(9, 12, 9, 12))
    assert res.values.shape == (3, 3)
    with pytest.raises(ValueError, match="measured cell"):
        interp(trav, conf, measured, Window(0, 3, 0, 3))


@pytest.mark.parametrize("interp", IMPLS, ids=IDS)
def test_bad_input_raises(interp: Interp) -> None:
    trav, conf = empty()
    m = np.zeros((5, 5), bool)
    full = Window.full((5, 5))
    with pytest.raises(ValueError, match="radius"):
        interp(trav, conf, m, full, radius=0)
    with pytest.raises(ValueError, match="same 2-D shape"):
        interp(trav, conf[:4], m, full)
    with pytest.raises(ValueError, match="bool"):
        interp(trav, conf, m.astype(np.uint8), full)
    with pytest.raises(ValueError, match="outside"):
        interp(trav, conf, m, Window(0, 6, 0, 5))
    trav[0, 0], conf[0, 0] = 150.0, 0.5
    m[0, 0] = True
    with pytest.raises(ValueError, match=r"\[0, 100\]"):
        interp(trav, conf, m, full)


# ---------------------------------------------------------------- eq. 18 is order-free


@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=24), st.randoms())
def test_fold_confidence_is_order_independent(cs: list[float], rnd: random.Random) -> None:
    shuffled = cs[:]
    rnd.shuffle(shuffled)
    assert fold_confidence(shuffled) == pytest.approx(fold_confidence(cs), abs=1e-12)


def test_fold_confidence_survives_saturation() -> None:
    # Twelve confident neighbours then twelve doubtful ones: the odds cancel,
    # 49^12 * (1/49)^12 = 1, so c = 0.5 in every order. A naive float64 fold
    # of c alone reaches exactly 1.0 after the first twelve and stays there.
    cs = [0.98] * 12 + [0.02] * 12
    for order in (cs, cs[::-1], [c for pair in zip(cs[:12], cs[12:], strict=True) for c in pair]):
        assert fold_confidence(order) == pytest.approx(0.5, abs=1e-9)
    naive = cs[0]
    for c in cs[1:]:
        naive = naive * c / (naive * c + (1 - naive) * (1 - c))
    assert naive != pytest.approx(0.5)  # why fold_confidence carries 1 - c


def test_fold_confidence_hand_case_and_permutations() -> None:
    # 0.6, 0.8, 0.3 -> 0.72 (see test_three_contributors), in all 6 orders.
    for perm in itertools.permutations([0.6, 0.8, 0.3]):
        assert fold_confidence(list(perm)) == pytest.approx(0.72, abs=1e-12)
    with pytest.raises(ValueError, match="at least one"):
        fold_confidence([])


# ---------------------------------------------------------------- fast vs reference


def random_layers(
    seed: int, shape: tuple[int, int], frac: float
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
    rng = np.random.default_rng(seed)
    trav = rng.uniform(0, 100, shape).astype(np.float32)
    conf = rng.uniform(0, 1, shape).astype(np.float32)
    measured = rng.random(shape) < frac
    # Unmeasured cells hold junk (NaN, or stale values) that must be ignored.
    trav[~measured & (rng.random(shape) < 0.5)] = np.nan
    conf[~measured & (rng.random(shape) < 0.5)] = np.nan
    return trav, conf, measured


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    h=st.integers(1, 16),
    w=st.integers(1, 16),
    frac=st.floats(0.0, 1.0),
    radius=st.integers(1, 3),
    data=st.data(),
)
def test_fast_agrees_with_reference(
    *, seed: int, h: int, w: int, frac: float, radius: int, data: st.DataObject
) -> None:
    """Tolerance: values 1e-3 (float32 sums of up to 48 terms of <= 200),
    confidence 1e-5; the same cells filled."""
    trav, conf, measured = random_layers(seed, (h, w), frac)
    i0 = data.draw(st.integers(0, h))
    i1 = data.draw(st.integers(i0, h))
    j0 = data.draw(st.integers(0, w))
    j1 = data.draw(st.integers(j0, w))
    window = Window(i0, i1, j0, j1)
    a = interpolate(trav, conf, measured, window, radius=radius)
    b = interpolate_reference(trav, conf, measured, window, radius=radius)
    assert a.values.shape == b.values.shape == window.shape
    assert np.array_equal(a.interp_mask, b.interp_mask)
    np.testing.assert_allclose(a.values, b.values, atol=1e-3)
    np.testing.assert_allclose(a.confidence, b.confidence, atol=1e-5)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), frac=st.floats(0.0, 1.0))
def test_never_overwrites_a_measured_cell(seed: int, frac: float) -> None:
    trav, conf, measured = random_layers(seed, (14, 11), frac)
    window = Window(2, 13, 0, 9)
    res = interpolate(trav, conf, measured, window)
    own = measured[window.slices]
    assert not (res.interp_mask & own).any()
    assert np.array_equal(res.values[own], trav[window.slices][own])
    assert np.array_equal(res.confidence[own], conf[window.slices][own])
    # Filled values are convex combinations: inside the measured range.
    if res.interp_mask.any():
        vals = res.values[res.interp_mask]
        lo, hi = float(trav[measured].min()), float(trav[measured].max())
        assert (vals >= lo - 1e-3).all()
        assert (vals <= hi + 1e-3).all()
        c = res.confidence[res.interp_mask]
        assert ((c >= 0.02 - 1e-7) & (c <= 0.98 + 1e-7)).all()
    unknown = ~own & ~res.interp_mask
    assert np.isnan(res.values[unknown]).all()
