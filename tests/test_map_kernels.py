"""The compiled per-scan bookkeeping (workers.map_kernels) against the numpy it replaced.

Bit for bit: the map's layers after ``travmap map`` must not change. The
numpy expressions are the ones TerrainMap used before (zmean, slope stamp),
and ``step_lethal`` itself for the step rule; the layers are random with the
map's fills (+inf/-inf heights, NaN means and slopes) and windows that touch
the grid's edges. Also the branch-light ``sensor_to_world`` against
``transform_points`` and a plain range gate.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from workers.geometry import sensor_to_world, transform_points
from workers.grid import Window
from workers.map_kernels import finish_refit, step_lethal_fast
from workers.terrain_map import step_lethal

WINDOWS = [Window(0, 40, 0, 30), Window(5, 17, 3, 29), Window(39, 40, 0, 1), Window(10, 11, 4, 25)]


def _layers(seed: int, h: int = 40, w: int = 30) -> dict[str, npt.NDArray[Any]]:
    rng = np.random.default_rng(seed)
    zmin = rng.normal(0, 0.2, (h, w)).astype(np.float32)
    zmax = zmin + rng.exponential(0.1, (h, w)).astype(np.float32)
    zmean = ((zmin + zmax) / 2 + rng.normal(0, 0.3, (h, w))).astype(np.float32)
    alpha = rng.uniform(0, 1.2, (h, w)).astype(np.float32)
    empty = rng.random((h, w)) < 0.2
    zmin[empty], zmax[empty], zmean[empty] = np.inf, -np.inf, np.nan
    alpha[empty | (rng.random((h, w)) < 0.1)] = np.nan
    return {"zmin": zmin, "zmax": zmax, "zmean": zmean, "alpha": alpha}


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("limit", [0.05, 0.3])
def test_the_compiled_step_rule_marks_the_cells_step_lethal_marks(seed: int, limit: float) -> None:
    L = _layers(seed)
    for w in WINDOWS:
        ref = step_lethal(L, w, 0.25, limit)
        fast = step_lethal_fast(L, w, 0.25, limit)
        assert fast.shape == ref.shape == w.shape
        assert np.array_equal(fast, ref), f"window {w}"
    assert step_lethal(L, WINDOWS[0], 0.25, limit).any()  # the test has steps to find


def test_a_lone_kerb_is_found_whichever_way_it_runs_and_wherever_the_window_cuts() -> None:
    """Few candidates, so the box is small: a kerb along rows and one along columns,
    and an odd slope, on the window's border, just outside it and inside."""
    for k in (3, 9, 10, 11, 16):
        for axis in (0, 1):
            L = _layers(5, 20, 20)
            L["alpha"][:] = 0.1
            L["zmin"][:], L["zmax"][:], L["zmean"][:] = 0.0, 0.01, 0.0
            if axis == 0:
                L["zmean"][k:] = 0.2  # rows k and on are up 0.2 m
            else:
                L["zmean"][:, k:] = 0.2
            L["alpha"][k, 19 - k] = -0.5  # a tangent that widens its neighbours' steps
            L["zmax"][19 - k, k] = 0.12
            for w in (Window(10, 20, 10, 20), Window(0, 10, 0, 10), Window(4, 16, 9, 11)):
                ref = step_lethal(L, w, 0.25, 0.1)
                assert np.array_equal(step_lethal_fast(L, w, 0.25, 0.1), ref), (k, axis, w)


def test_a_lone_odd_slope_widens_its_neighbours_steps_wherever_it_lies() -> None:
    """A single negative tangent (a restored map could hold one) on flat ground with
    8 cm ranges: its 3 x 3 become steps; at every place in and around the window."""
    w = Window(3, 9, 3, 9)
    for i in range(12):
        for j in range(12):
            L = _layers(5, 12, 12)
            L["alpha"][:] = 0.1
            L["zmin"][:], L["zmax"][:], L["zmean"][:] = 0.0, 0.08, 0.0
            L["alpha"][i, j] = -0.5
            ref = step_lethal(L, w, 0.25, 0.1)
            assert np.array_equal(step_lethal_fast(L, w, 0.25, 0.1), ref), (i, j)
            assert ref.any() == (2 <= i <= 9 and 2 <= j <= 9)


def test_the_step_rule_at_its_threshold_falls_the_same_side() -> None:
    """Heights built so that range - rise is within an ulp of the limit: the compiled
    rule must round as numpy does (float32 range, float64 tangent terms)."""
    L = _layers(7, 6, 6)
    L["alpha"][:] = 0.0
    L["zmin"][:] = 0.0
    L["zmax"][:] = np.float32(0.3)
    L["zmean"][:] = 0.0
    L["zmean"][:, 3:] = np.nextafter(np.float32(0.3), np.float32(1))  # an edge just over
    w = Window(0, 6, 0, 6)
    for limit in (float(np.float32(0.3)), 0.3, 0.29999999, 0.30000001):
        assert np.array_equal(step_lethal_fast(L, w, 0.25, limit), step_lethal(L, w, 0.25, limit))


def test_finish_refit_writes_zmean_and_the_stamp_of_a_fitted_slope() -> None:
    rng = np.random.default_rng(3)
    h, w = 30, 20
    moments = rng.normal(0, 5, (h, w, 10))
    moments[..., 0] = rng.integers(0, 4, (h, w)).astype(np.float64)  # counts, 0 = empty
    zmean = np.full((h, w), 7.0, np.float32)
    slope_t = np.full((h, w), -1.0)
    ref_z, ref_t = zmean.copy(), slope_t.copy()
    win = Window(3, 25, 0, 20)
    alpha = rng.uniform(0, 1, win.shape).astype(np.float32)
    alpha[rng.random(win.shape) < 0.3] = np.nan
    finish_refit(moments, alpha, zmean, slope_t, win, stamp_s=12.5)
    # What TerrainMap.integrate_scan did before (numpy):
    s = win.slices
    mom = moments[s]
    with np.errstate(invalid="ignore", divide="ignore"):
        ref_z[s] = np.where(mom[..., 0] > 0, mom[..., 3] / mom[..., 0], np.nan)
    ref_t[s] = np.where(np.isfinite(alpha), 12.5, np.nan)  # no slope: no stamp
    assert np.array_equal(zmean.view(np.uint32), ref_z.view(np.uint32))  # NaNs too
    assert np.array_equal(slope_t, ref_t, equal_nan=True)
    assert slope_t[0, 0] == -1.0  # outside the window: untouched
    with pytest.raises(ValueError, match="window's shape"):
        finish_refit(moments, alpha[1:], zmean, slope_t, win, stamp_s=0.0)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_sensor_to_world_moves_and_gates_as_the_reference(dtype: type) -> None:
    rng = np.random.default_rng(5)
    pts: npt.NDArray[Any] = rng.uniform(-30, 30, (5000, 3)).astype(dtype)
    c, s = np.cos(0.7), np.sin(0.7)
    T = np.array([[c, -s, 0, 3.0], [s, c, 0, -2.0], [0, 0, 1, 0.4], [0, 0, 0, 1]])
    out, box = sensor_to_world(pts, T, min_range=1.0, max_range=25.0)
    r2 = np.einsum("ij,ij->i", pts.astype(np.float64), pts.astype(np.float64))
    keep = (r2 >= 1.0) & (r2 <= 625.0)
    # The kernel's arithmetic, elementwise in numpy: R p + t summed left to right
    # (the old per-point loop's order; a matmul sums in its own order).
    x, y, z = (pts[keep, k].astype(np.float64) for k in range(3))
    R, t = T[:3, :3], T[:3, 3]
    ref = np.stack([R[k, 0] * x + R[k, 1] * y + R[k, 2] * z + t[k] for k in range(3)], axis=1)
    assert np.array_equal(out, ref)
    assert np.allclose(out, transform_points(pts[keep], T), rtol=0, atol=1e-9)
    assert box == (ref[:, 0].min(), ref[:, 1].min(), ref[:, 0].max(), ref[:, 1].max())
    none, nobox = sensor_to_world(pts, T, min_range=100.0, max_range=200.0)
    assert none.shape == (0, 3)
    assert nobox is None
    pts[7, 1] = np.nan
    with pytest.raises(ValueError, match="1 of 5000 points are NaN"):
        sensor_to_world(pts, T)


def _ramp_with_a_kerb(h: int, w: int) -> dict[str, npt.NDArray[Any]]:
    """A mapped surface as a drive sees it: a gentle ramp, 2 cm of noise, one 15 cm
    kerb across it, a fifth of the cells unseen."""
    rng = np.random.default_rng(2)
    jj = np.arange(w)[None, :].repeat(h, 0)
    zmean = (0.25 * jj * np.tan(0.1) + rng.normal(0, 0.005, (h, w))).astype(np.float32)
    zmean[:, w // 2 :] += 0.15
    zmin = (zmean - rng.uniform(0, 0.03, (h, w))).astype(np.float32)
    zmax = (zmean + rng.uniform(0, 0.03, (h, w))).astype(np.float32)
    alpha = np.full((h, w), 0.1, np.float32) + rng.normal(0, 0.02, (h, w)).astype(np.float32)
    unseen = rng.random((h, w)) < 0.2
    zmin[unseen], zmax[unseen], zmean[unseen], alpha[unseen] = np.inf, -np.inf, np.nan, np.nan
    return {"zmin": zmin, "zmax": zmax, "zmean": zmean, "alpha": alpha}


def test_where_few_cells_step_their_tangents_still_decide() -> None:
    """The sparse path (a tangent only near a step): cells whose height range is over
    the limit but explained by their slope (not steps), and some it does not explain
    (steps), on ground with no edge over the limit; plus negative and > pi/2 slopes."""
    L = _ramp_with_a_kerb(60, 40)
    L["zmean"][:, 20:] -= 0.15  # no kerb: no edge over the limit
    rng = np.random.default_rng(9)
    cells = rng.choice(60 * 40, 40, replace=False)
    ii, jj = np.unravel_index(cells, (60, 40))
    L["zmin"][ii, jj] = 0.0
    L["zmax"][ii, jj] = 0.2  # over 0.1 m; 0.6 rad explains 0.24 m of it, 0.1 rad 0.04 m
    # on a 0.6 rad slope (0.21 m over a diagonal explained), bar ten 0.1 rad cells
    # (0.04 m): the rule takes the least slope of a 3 x 3, so those are steps
    L["alpha"][np.isfinite(L["alpha"])] = 0.6
    L["alpha"][ii[:20], jj[:20]] = 0.6
    L["alpha"][ii[20:30], jj[20:30]] = 0.1
    # Slopes a fit never gives (a restored map could): a negative tangent makes a
    # range under the limit a step, so these need theirs too.
    L["zmax"][ii[30:], jj[30:]] = 0.08
    L["alpha"][ii[30:35], jj[30:35]] = -0.6
    L["alpha"][ii[35:], jj[35:]] = 2.0
    w = Window(0, 60, 0, 40)
    ref = step_lethal(L, w, 0.25, 0.1)
    # some explained, some not (a negative tangent makes its neighbours steps too:
    # the rule takes the least slope nearby)
    assert 10 <= ref.sum() < 200
    assert not ref[ii[:20], jj[:20]].all()
    assert ref[ii[20:30], jj[20:30]].all()
    assert ref[ii[30:], jj[30:]].all()  # the negative tangents
    assert np.array_equal(step_lethal_fast(L, w, 0.25, 0.1), ref)


def test_the_compiled_step_rule_is_faster_than_the_numpy() -> None:
    """Measured 2.6x on a 200 x 150 window of a ramp with one kerb (0.57 vs 1.5 ms a
    call on the idle machine: one compiled pass finds the candidates' box, the numpy
    rule decides there); asserted >= 2x, thread CPU time, best of interleaved
    rounds (a busy machine slows both alike)."""
    L = _ramp_with_a_kerb(200, 150)
    w = Window(1, 199, 1, 149)
    assert np.array_equal(step_lethal_fast(L, w, 0.25, 0.1), step_lethal(L, w, 0.25, 0.1))
    assert step_lethal(L, w, 0.25, 0.1).sum() > 100  # the kerb is found
    best = {"fast": np.inf, "numpy": np.inf}
    for _ in range(15):
        for name, fn in (("fast", step_lethal_fast), ("numpy", step_lethal)):
            t0 = time.thread_time()
            for _ in range(5):
                fn(L, w, 0.25, 0.1)
            best[name] = min(best[name], time.thread_time() - t0)
    ratio = best["numpy"] / best["fast"]
    assert ratio >= 2.0, f"the compiled step rule is only {ratio:.2f}x numpy ({best})"
