"""workers/geometry.py: moments, the neighbour-fused plane fit, slope (eqs. 1-3).

Most tests run against both the fast (numba) kernels and the numpy
references; the two are also compared directly.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.grid import GridSpec
from workers.dem import horn_slope, idw_dem
from workers.geometry import (
    MOMENT_FIELDS,
    N_MOMENTS,
    SlopeFit,
    SlopeParams,
    accumulate_moments,
    accumulate_moments_reference,
    fit_slope,
    fit_slope_reference,
    fusion_tolerance,
    refit_window,
    slope_occupancy,
    transform_points,
)
from workers.grid import Window

RES = 0.25
DENSITY = 40 / RES**2  # points per m^2: ~40 per 0.25 m cell, an OS1-128 at ~5-10 m
Accumulate = Callable[..., Window]
Fit = Callable[..., SlopeFit]
ACCUMULATE = pytest.mark.parametrize(
    "accumulate", [accumulate_moments, accumulate_moments_reference], ids=["fast", "reference"]
)
IMPLS = pytest.mark.parametrize(
    ("accumulate", "fit"),
    [(accumulate_moments, fit_slope), (accumulate_moments_reference, fit_slope_reference)],
    ids=["fast", "reference"],
)


def data_dir() -> Path:
    env = os.environ.get("TRAVMAP_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


class Layers:
    """The map's three geometry layers for one grid."""

    def __init__(self, spec: GridSpec) -> None:
        self.spec = spec
        self.moments = np.zeros((*spec.shape, N_MOMENTS))
        self.zmin = np.full(spec.shape, np.inf, dtype=np.float32)
        self.zmax = np.full(spec.shape, -np.inf, dtype=np.float32)

    def add(self, accumulate: Accumulate, pts: npt.ArrayLike, **kw: Any) -> Window:
        return accumulate(self.moments, self.zmin, self.zmax, self.spec, pts, **kw)

    def fit(self, fit: Fit, params: SlopeParams, window: Window | None = None) -> SlopeFit:
        w = Window.full(self.spec.shape) if window is None else window
        return fit(self.moments, self.zmin, self.zmax, w, params, resolution=self.spec.resolution)


def rect(
    rng: np.random.Generator,
    x: tuple[float, float],
    y: tuple[float, float],
    height: Callable[[npt.NDArray[np.float64]], npt.NDArray[np.float64]],
) -> npt.NDArray[np.float64]:
    """Points uniformly over a rectangle at DENSITY, z = height(xy)."""
    n = round((x[1] - x[0]) * (y[1] - y[0]) * DENSITY)
    xy = np.column_stack([rng.uniform(*x, n), rng.uniform(*y, n)])
    return np.column_stack([xy, height(xy)])


def ramp(
    rng: np.random.Generator, alpha_deg: float, yaw: float, size: float = 4.0
) -> npt.NDArray[np.float64]:
    """A plane of slope alpha rising along yaw over [0, size]^2, 1 cm isotropic noise."""
    t = math.tan(math.radians(alpha_deg))
    g = (math.cos(yaw), math.sin(yaw))
    p = rect(rng, (0, size), (0, size), lambda xy: t * (xy[:, 0] * g[0] + xy[:, 1] * g[1]))
    return p + rng.normal(0.0, 0.01, p.shape)


def grid_over(lo: tuple[float, float], hi: tuple[float, float]) -> GridSpec:
    return GridSpec.from_bounds(lo, hi, RES)


def interior(spec: GridSpec, lo: float, hi: float, margin: float = 0.5) -> npt.NDArray[np.bool_]:
    """Cells whose centre is at least ``margin`` inside the square [lo, hi]^2 (world)."""
    x, y = spec.cell_centers()
    a, b = lo + margin, hi - margin
    return (x > a) & (x < b) & (y > a) & (y < b)


# ---------------------------------------------------------------- parameters


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("alpha_max_rad", 0.0),
        ("alpha_max_rad", 2.0),
        ("neighbour_radius", -1),
        ("neighbour_radius", 1.5),
        ("min_points", 2),
        ("max_weight", 0.0),
        ("max_weight", math.inf),
        ("fusion_max_dz", 0.0),
        ("fusion_max_dz", math.nan),
        ("min_spread_cells", -0.1),
    ],
)
def test_slope_params_reject_bad_values_naming_the_field(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=f"SlopeParams.{field}"):
        SlopeParams(**{field: value})


def test_slope_params_defaults_are_the_papers() -> None:
    p = SlopeParams()
    assert p.alpha_max_rad == 1.22
    assert p.neighbour_radius == 1
    assert SlopeParams(fusion_max_dz=math.inf).fusion_max_dz == math.inf  # off is allowed
    assert MOMENT_FIELDS[0] == "n"
    assert len(MOMENT_FIELDS) == N_MOMENTS == 10


# ---------------------------------------------------------------- transform


def test_transform_points_rotates_then_translates() -> None:
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # yaw +90 deg
    T[:3, 3] = [10, 20, 1]
    out = transform_points(np.array([[1.0, 0.0, 0.0, 99.0], [0.0, 2.0, 3.0, 99.0]]), T)
    np.testing.assert_allclose(out, [[10, 21, 1], [8, 20, 4]])
    assert out.dtype == np.float64
    assert out.shape == (2, 3)


@pytest.mark.parametrize(
    ("T", "match"),
    [
        (np.full((4, 4), np.nan), "non-finite"),
        (np.eye(3), "4x4"),
        (np.ones((4, 4)), "bottom row"),
    ],
)
def test_transform_points_rejects_bad_pose(T: npt.NDArray[np.float64], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        transform_points(np.zeros((2, 3)), T)


# ---------------------------------------------------------------- slope accuracy


@pytest.mark.parametrize("alpha_deg", [20.74, 16.15, 8.86])
@IMPLS
def test_ramp_slope_within_half_a_degree(
    accumulate: Accumulate, fit: Fit, alpha_deg: float
) -> None:
    rng = np.random.default_rng(int(alpha_deg * 100))
    yaw = rng.uniform(0, 2 * np.pi)
    spec = grid_over((0.0, 0.0), (4.0, 4.0))
    layers = Layers(spec)
    layers.add(accumulate, ramp(rng, alpha_deg, yaw))
    f = layers.fit(fit, SlopeParams())
    inner = interior(spec, 0.0, 4.0)
    err = np.abs(np.degrees(f.alpha[inner]) - alpha_deg)
    assert np.isfinite(err).all()
    assert np.median(err) <= 0.5, f"median error {np.median(err):.3f} deg at yaw {yaw:.2f}"
    # The normal points up the slope's downhill side: its xy part is opposite to the gradient.
    n = f.normal[inner]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    assert (n[:, 2] > 0).all()
    downhill = -n[:, 0] * math.cos(yaw) - n[:, 1] * math.sin(yaw)
    assert np.median(downhill) == pytest.approx(math.sin(math.radians(alpha_deg)), abs=0.01)
    # A plane has no step and 1 cm of roughness.
    assert np.median(f.step[inner]) < 0.1
    assert np.median(f.rough[inner]) == pytest.approx(0.01, abs=0.003)


@IMPLS
def test_flat_ground_slope_below_one_degree(accumulate: Accumulate, fit: Fit) -> None:
    rng = np.random.default_rng(1)
    spec = grid_over((0.0, 0.0), (4.0, 4.0))
    layers = Layers(spec)
    layers.add(accumulate, ramp(rng, 0.0, 0.0))
    f = layers.fit(fit, SlopeParams())
    alpha = np.degrees(f.alpha[interior(spec, 0.0, 4.0)])
    assert np.median(alpha) <= 1.0
    assert np.nanmax(alpha) < 3.0


def test_fusion_is_needed_one_cell_alone_is_biased() -> None:
    """METHOD §1: a single cell's few noisy points bias the angle upward."""
    rng = np.random.default_rng(2)
    spec = grid_over((0.0, 0.0), (4.0, 4.0))
    layers = Layers(spec)
    pts = rect(rng, (0, 4), (0, 4), lambda xy: 0.1 * xy[:, 0])
    pts = pts[rng.random(len(pts)) < 4 / 40]  # ~4 points per cell
    layers.add(accumulate_moments, pts + rng.normal(0, 0.02, pts.shape))
    inner = interior(spec, 0.0, 4.0)
    true = math.atan(0.1)
    alone = layers.fit(fit_slope, SlopeParams(neighbour_radius=0, min_points=3)).alpha[inner]
    fused = layers.fit(fit_slope, SlopeParams()).alpha[inner]
    assert np.nanmedian(alone) > true + math.radians(3)  # biased upward
    assert abs(np.nanmedian(fused) - true) < math.radians(1)


def wall_scene(rng: np.random.Generator) -> npt.NDArray[np.float64]:
    """Flat ground (x < 0.05) beside a 16 deg ramp whose top starts 0.5 m up (x > 0.05),
    with the vertical side wall between them sampled too."""
    t = math.tan(math.radians(16.15))
    flat = rect(rng, (-3, 0.05), (0, 3), lambda xy: np.zeros(len(xy)))
    top = rect(rng, (0.05, 3), (0, 3), lambda xy: 0.5 + t * xy[:, 1])
    n = round(3 * 1.0 * DENSITY)
    wy = rng.uniform(0, 3, n)
    wall = np.column_stack([np.full(n, 0.05), wy, rng.uniform(0, 1, n) * (0.5 + t * wy)])
    p = np.vstack([flat, top, wall])
    return p + rng.normal(0.0, 0.01, p.shape)


@IMPLS
def test_step_aware_fusion_keeps_flat_cells_beside_a_wall_flat(
    accumulate: Accumulate, fit: Fit
) -> None:
    spec = grid_over((-3.0, 0.0), (3.0, 3.0))
    layers = Layers(spec)
    layers.add(accumulate, wall_scene(np.random.default_rng(3)))
    x, y = spec.cell_centers()
    beside = (np.abs(x + RES / 2) < 1e-9) & (y > 0.3) & (y < 2.7)  # the column x in [-0.25, 0)
    assert beside.sum() >= 8
    f = layers.fit(fit, SlopeParams())
    assert np.degrees(np.nanmax(f.alpha[beside])) < 3.0
    assert (f.step[beside] > 0.3).all()
    # The ramp itself is still measured right.
    on_ramp = (x > 0.5) & (x < 2.5) & (y > 0.5) & (y < 2.5)
    assert np.degrees(np.median(f.alpha[on_ramp])) == pytest.approx(16.15, abs=0.5)
    # The paper's plain fusion smears the wall onto the flat cells.
    plain = layers.fit(fit, SlopeParams(fusion_max_dz=math.inf))
    assert np.degrees(np.nanmin(plain.alpha[beside])) > 20.0


def test_same_ramp_far_from_the_origin_gives_the_same_slope() -> None:
    """x, y are kept relative to the cell centre: kilometres cost no precision."""
    rng = np.random.default_rng(4)
    pts = ramp(rng, 16.15, 0.7)
    shift = np.array([2000.0, -3000.0, 0.0])
    near, far = (
        Layers(grid_over((0.0, 0.0), (4.0, 4.0))),
        Layers(grid_over((2000.0, -3000.0), (2004.0, -2996.0))),
    )
    near.add(accumulate_moments, pts)
    far.add(accumulate_moments, pts + shift)
    assert far.spec.shape == near.spec.shape
    a, b = near.fit(fit_slope, SlopeParams()).alpha, far.fit(fit_slope, SlopeParams()).alpha
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    assert np.nanmax(np.abs(np.degrees(a - b))) <= 0.05


def test_a_line_of_points_is_unknown_not_a_random_slope() -> None:
    """One scan ring through a neighbourhood: any plane through the line fits it."""
    rng = np.random.default_rng(5)
    s = rng.uniform(0, 4, 400)
    line = np.column_stack([s, 0.3 * s + 0.6, 0.2 * s]) + rng.normal(0, 0.005, (400, 3))
    layers = Layers(grid_over((0.0, 0.0), (4.0, 4.0)))
    layers.add(accumulate_moments, line)
    for fit in (fit_slope, fit_slope_reference):
        f = layers.fit(fit, SlopeParams())
        assert np.isnan(f.alpha).all()
    assert np.isfinite(layers.fit(fit_slope, SlopeParams(min_spread_cells=0.0)).alpha).any()


@IMPLS
def test_unknown_cells_too_few_points_or_no_point_of_their_own(
    accumulate: Accumulate, fit: Fit
) -> None:
    layers = Layers(grid_over((0.0, 0.0), (1.0, 1.0)))  # 4 x 4 cells
    # Five points in cell (1, 1), spread: below min_points=6 in any neighbourhood.
    pts = np.array(
        [[0.3, 0.3, 0], [0.45, 0.3, 0], [0.3, 0.45, 0], [0.45, 0.45, 0.01], [0.4, 0.4, 0]]
    )
    layers.add(accumulate, pts)
    f = layers.fit(fit, SlopeParams())
    assert np.isnan(f.alpha).all()
    layers.add(accumulate, pts + np.array([0.25, 0.0, 0.0]))  # cell (1, 2) too: 10 points fused
    f = layers.fit(fit, SlopeParams())
    known = np.argwhere(np.isfinite(f.alpha)).tolist()
    assert known == [[1, 1], [1, 2]]  # the empty neighbours of those cells stay unknown
    assert np.isnan(f.step[0, 0])
    assert np.isnan(f.normal[0, 0]).all()


@IMPLS
def test_exactly_min_points_in_the_neighbourhood_is_enough(
    accumulate: Accumulate, fit: Fit
) -> None:
    """The boundary of the fast path's early exit (fewer than min_points in
    all nine cells): six points on a plane around an inner cell are fitted,
    five are not."""
    spec = GridSpec(origin_x=0.0, origin_y=0.0, resolution=RES, width=5, height=5)
    centre = [[0.55, 0.55], [0.70, 0.58], [0.60, 0.70]]  # cell (2, 2), not collinear
    around = [[0.40, 0.60], [0.85, 0.62], [0.62, 0.40]]  # cells (2, 1), (2, 3), (1, 2)
    xy = np.array(centre + around)
    pts = np.column_stack([xy, 0.1 * xy[:, 0]])  # a 5.7 degree plane
    for n, fitted in ((6, True), (5, False)):
        layers = Layers(spec)
        layers.add(accumulate, pts[:n])
        f = layers.fit(fit, SlopeParams())
        assert np.isfinite(f.alpha[2, 2]) == fitted, n
        if fitted:
            assert f.alpha[2, 2] == pytest.approx(math.atan(0.1), abs=1e-6)


def test_fitting_a_window_reads_neighbours_outside_it() -> None:
    rng = np.random.default_rng(6)
    layers = Layers(grid_over((0.0, 0.0), (4.0, 4.0)))
    layers.add(accumulate_moments, ramp(rng, 8.86, 2.0))
    full = layers.fit(fit_slope, SlopeParams())
    w = Window(3, 7, 5, 9)
    part = layers.fit(fit_slope, SlopeParams(), w)
    assert part.window == w
    assert part.alpha.shape == (4, 4)
    assert part.normal.shape == (4, 4, 3)
    np.testing.assert_array_equal(part.alpha, full.alpha[w.slices])
    np.testing.assert_array_equal(part.step, full.step[w.slices])


def test_refit_window_grows_the_touched_cells_by_the_radius() -> None:
    assert refit_window(Window(2, 4, 2, 4), (10, 10), SlopeParams()) == Window(1, 5, 1, 5)
    assert refit_window(Window(0, 1, 9, 10), (10, 10), SlopeParams(neighbour_radius=2)) == Window(
        0, 3, 7, 10
    )
    assert refit_window(Window.none(), (10, 10), SlopeParams()).empty


# ---------------------------------------------------------------- accumulation


@ACCUMULATE
def test_two_halves_equal_the_whole_scan(accumulate: Accumulate) -> None:
    rng = np.random.default_rng(7)
    pts = np.vstack([ramp(rng, 16.15, 1.0), rng.uniform(-2, 6, (500, 3))])  # some outside
    spec = grid_over((0.0, 0.0), (4.0, 4.0))
    once, twice = Layers(spec), Layers(spec)
    w = once.add(accumulate, pts)
    w1 = twice.add(accumulate, pts[::2])
    w2 = twice.add(accumulate, pts[1::2])
    assert w1.union(w2) == w == Window.full(spec.shape)
    np.testing.assert_allclose(twice.moments, once.moments, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(twice.zmin, once.zmin)
    np.testing.assert_array_equal(twice.zmax, once.zmax)
    inside = ((pts[:, :2] >= 0) & (pts[:, :2] < 4)).all(axis=1)
    assert once.moments[..., 0].sum() == inside.sum()


def cell_stats(
    m: npt.NDArray[np.float64],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Mean (3,) and covariance (3, 3) of one cell's moments."""
    n, sx, sy, sz, sxx, sxy, sxz, syy, syz, szz = m
    mean = np.array([sx, sy, sz]) / n
    second = np.array([[sxx, sxy, sxz], [sxy, syy, syz], [sxz, syz, szz]]) / n
    return mean, second - np.outer(mean, mean)


@ACCUMULATE
def test_weight_cap_keeps_mean_and_covariance_and_lets_a_scene_change_converge(
    accumulate: Accumulate,
) -> None:
    rng = np.random.default_rng(8)
    spec = grid_over((0.0, 0.0), (1.0, 1.0))
    pts = np.column_stack([rng.uniform(0.5, 0.75, (900, 2)), rng.normal(0.2, 0.05, 900)])
    capped, free = Layers(spec), Layers(spec)
    capped.add(accumulate, pts, max_weight=300.0)
    free.add(accumulate, pts, max_weight=1e9)
    assert capped.moments[2, 2, 0] == 300.0
    assert free.moments[2, 2, 0] == 900.0
    for a, b in zip(cell_stats(capped.moments[2, 2]), cell_stats(free.moments[2, 2]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-15)
    # The ground rises by 0.3 m (a new object): the capped cell follows faster.
    new = pts + np.array([0.0, 0.0, 0.3])
    capped.add(accumulate, new, max_weight=300.0)
    free.add(accumulate, new, max_weight=1e9)
    mz_capped = cell_stats(capped.moments[2, 2])[0][2]
    mz_free = cell_stats(free.moments[2, 2])[0][2]
    assert mz_free == pytest.approx(np.mean(pts[:, 2]) + 0.15, abs=1e-9)
    assert mz_capped == pytest.approx(np.mean(pts[:, 2]) + 0.3 * 900 / 1200, abs=1e-9)
    assert capped.moments[2, 2, 0] == 300.0


@pytest.mark.parametrize("limits", [(1.0, 5.0), (0.0, math.inf)], ids=["gated", "ungated"])
@pytest.mark.parametrize("res", [0.25, 0.2], ids=["power of two", "other"])
def test_pose_and_range_limits_inside_the_pass_match_doing_them_first(
    limits: tuple[float, float], res: float
) -> None:
    """Every specialisation of the pass (pose or not, gate or not, either cell
    edge) against moving and gating the points first."""
    rng = np.random.default_rng(9)
    local = rng.uniform(-6, 6, (5000, 3))
    T = np.eye(4)
    c, s = math.cos(0.4), math.sin(0.4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [101.0, -52.0, 3.0]
    spec = GridSpec.from_bounds((95.0, -58.0), (107.0, -46.0), res)
    fused, manual = Layers(spec), Layers(spec)
    lo, hi = limits
    w1 = fused.add(accumulate_moments, local, T_w_l=T, min_range=lo, max_range=hi)
    r = np.linalg.norm(local, axis=1)
    w2 = manual.add(accumulate_moments, transform_points(local[(r >= lo) & (r <= hi)], T))
    assert w1 == w2
    np.testing.assert_allclose(fused.moments, manual.moments, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(fused.zmin, manual.zmin)


def test_points_all_outside_the_grid_touch_nothing() -> None:
    layers = Layers(grid_over((0.0, 0.0), (1.0, 1.0)))
    far = np.array([[5.0, 5.0, 0.0], [-1.0, 0.5, 0.0], [1e20, 0.5, 0.0], [0.5, -1e300, 0.0]])
    for accumulate in (accumulate_moments, accumulate_moments_reference):
        assert layers.add(accumulate, far).empty
    assert not layers.moments.any()


def test_a_point_on_a_cell_edge_lands_in_the_same_cell_on_both_paths() -> None:
    spec = GridSpec(origin_x=0.0, origin_y=0.0, resolution=0.1, width=10, height=10)
    edges = np.array([[0.3, 0.7, 1.0], [0.1, 0.2, 0.0], [0.9999999999, 0.0, 0.5]])
    fast, ref = Layers(spec), Layers(spec)
    fast.add(accumulate_moments, edges)
    ref.add(accumulate_moments_reference, edges)
    np.testing.assert_array_equal(fast.moments[..., 0], ref.moments[..., 0])
    i, j = spec.world_to_cell(edges)
    assert fast.moments[i, j, 0].tolist() == [1.0, 1.0, 1.0]


# ---------------------------------------------------------------- fast vs reference

points_strategy = st.integers(1, 300).flatmap(
    lambda n: st.tuples(
        st.lists(st.floats(-1.0, 3.0), min_size=n, max_size=n),
        st.lists(st.floats(-1.0, 3.0), min_size=n, max_size=n),
        st.lists(st.floats(-0.5, 0.5), min_size=n, max_size=n),
    )
)


@settings(max_examples=60, deadline=None)
@given(cols=points_strategy, cap=st.sampled_from([3.0, 20.0, 500.0]))
def test_fast_accumulate_matches_the_reference(
    cols: tuple[list[float], list[float], list[float]], cap: float
) -> None:
    """Tolerance: 1e-9 relative on the moments; zmin/zmax and windows exactly."""
    pts = np.column_stack(cols)
    spec = grid_over((0.0, 0.0), (2.0, 2.0))
    fast, ref = Layers(spec), Layers(spec)
    for _ in range(2):  # a second scan on top exercises the cap on old weight
        assert fast.add(accumulate_moments, pts, max_weight=cap) == ref.add(
            accumulate_moments_reference, pts, max_weight=cap
        )
    np.testing.assert_allclose(fast.moments, ref.moments, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(fast.zmin, ref.zmin)
    np.testing.assert_array_equal(fast.zmax, ref.zmax)


@pytest.mark.parametrize("n", [1, 1023, 1024, 1025, 2500])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("res", [0.25, 0.2], ids=["power of two", "other"])
def test_chunked_accumulate_is_bit_identical_to_the_reference_at_chunk_edges(
    n: int, dtype: type[np.floating[Any]], res: float
) -> None:
    """The fast pass takes the points in chunks of 1024 (cells first, then the
    adds): any size, either dtype, range-gated, with points on cell edges and
    off the grid, gives the reference's layers bit for bit (same arithmetic,
    same order of the adds). A cell edge that is a power of two is divided
    by as a multiply by its inverse, any other by a division: both exact."""
    rng = np.random.default_rng(n)
    pts = rng.uniform(-3.0, 3.0, (n, 3)).astype(dtype)
    pts[::5, :2] = np.round(pts[::5, :2] / res) * res  # on cell edges
    pts[::11, 0] += 10.0  # off the grid
    side = round(4.0 / res)
    spec = GridSpec(origin_x=-2.0, origin_y=-2.0, resolution=res, width=side, height=side)
    fast, ref = Layers(spec), Layers(spec)
    # One scan onto empty layers: on top of old moments the reference adds
    # the scan's sum, the fast pass each point, which rounds otherwise.
    kw: dict[str, Any] = {"max_weight": 4.0, "min_range": 0.5, "max_range": 3.5}
    w = fast.add(accumulate_moments, pts, **kw)
    assert w == ref.add(accumulate_moments_reference, pts, **kw)
    assert n < 100 or (fast.moments[..., 0] == 4.0).any()  # the cap took effect
    np.testing.assert_array_equal(fast.moments, ref.moments)
    np.testing.assert_array_equal(fast.zmin, ref.zmin)
    np.testing.assert_array_equal(fast.zmax, ref.zmax)


def mixed_scene(rng: np.random.Generator) -> npt.NDArray[np.float64]:
    """Ramps, a wall, a sparse ring line and a cloud of clutter."""
    parts = [
        ramp(rng, 20.74, 0.3, 3.0),
        ramp(rng, 8.86, 2.5, 3.0) + np.array([3.0, 0.0, 0.2]),
        wall_scene(rng) + np.array([3.0, 3.0, 0.0]),
        rng.uniform(0, 6, (300, 3)),
    ]
    s = rng.uniform(0, 6, 200)
    parts.append(np.column_stack([s, np.full(200, 5.6), np.zeros(200)]))
    return np.vstack(parts)


def test_fast_fit_matches_the_reference() -> None:
    """Tolerance: alpha within 1e-5 rad, the same unknown cells, normals within 1e-4,
    step and roughness within 1e-5 m (float32 outputs; eigenvalues by different methods)."""
    rng = np.random.default_rng(10)
    layers = Layers(grid_over((0.0, 0.0), (6.0, 6.0)))
    layers.add(accumulate_moments, mixed_scene(rng))
    for params in (SlopeParams(), SlopeParams(neighbour_radius=2, min_points=10)):
        fast = layers.fit(fit_slope, params)
        ref = layers.fit(fit_slope_reference, params)
        np.testing.assert_array_equal(np.isnan(fast.alpha), np.isnan(ref.alpha))
        assert np.isfinite(fast.alpha).sum() > 300
        np.testing.assert_allclose(fast.alpha, ref.alpha, atol=1e-5, rtol=0)
        np.testing.assert_allclose(fast.normal, ref.normal, atol=1e-4, rtol=0)
        np.testing.assert_allclose(fast.step, ref.step, atol=1e-5, rtol=0)
        np.testing.assert_allclose(fast.rough, ref.rough, atol=1e-5, rtol=0)


# ---------------------------------------------------------------- bad input


@ACCUMULATE
@pytest.mark.parametrize(
    ("points", "match"),
    [
        (np.array([[0.1, 0.1, 0.0], [np.nan, 0.1, 0.0], [0.2, np.inf, 0.0]]), "2 non-finite"),
        (np.zeros((0, 3)), "empty"),
        (np.zeros((5, 2)), r"shape \(N, 3\+\)"),
        (np.zeros(6), r"shape \(N, 3\+\)"),
        (np.array([["a", "b", "c"]]), "real-valued"),
    ],
)
def test_bad_points_raise_naming_the_problem(
    accumulate: Accumulate, points: npt.NDArray[Any], match: str
) -> None:
    layers = Layers(grid_over((0.0, 0.0), (1.0, 1.0)))
    with pytest.raises(ValueError, match=match):
        layers.add(accumulate, points)
    assert not layers.moments.any()  # nothing was written
    assert np.isinf(layers.zmin).all()


@ACCUMULATE
def test_float32_nan_is_caught_too(accumulate: Accumulate) -> None:
    pts = np.zeros((1000, 3), dtype=np.float32)
    pts[999, 2] = np.nan
    with pytest.raises(ValueError, match="1 non-finite"):
        Layers(grid_over((0.0, 0.0), (1.0, 1.0))).add(accumulate, pts)


def test_fit_without_normals_is_the_same_fit() -> None:
    rng = np.random.default_rng(5)
    spec = grid_over((0.0, 0.0), (6.0, 6.0))
    layers = Layers(spec)
    xy = rng.uniform(0.0, 6.0, (4000, 2))
    z = 0.3 * xy[:, 0] + np.where(xy[:, 1] > 3.0, 0.5, 0.0) + rng.normal(0.0, 0.01, 4000)
    layers.add(accumulate_moments, np.column_stack([xy, z]))
    window = Window.full(spec.shape)
    args = (layers.moments, layers.zmin, layers.zmax, window, SlopeParams())
    full = fit_slope(*args, resolution=spec.resolution)
    lean = fit_slope(*args, resolution=spec.resolution, normals=False)
    assert lean.normal is None
    assert full.normal is not None
    assert np.isfinite(full.alpha).sum() > 100
    for name in ("alpha", "step", "rough"):
        np.testing.assert_array_equal(getattr(lean, name), getattr(full, name))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("posed", [False, True])
def test_assume_finite_skips_the_check_but_never_adds_a_non_finite_point(
    dtype: type, posed: bool
) -> None:
    rng = np.random.default_rng(11)
    pts = rng.uniform(-1.0, 5.0, (3000, 3)).astype(dtype)
    bad = rng.choice(3000, 300, replace=False)
    for k, q in enumerate(bad):  # NaN and +-inf, in x, y and z
        pts[q, k % 3] = (np.nan, np.inf, -np.inf)[k % 3]
    finite = np.isfinite(pts).all(axis=1)
    T = None
    if posed:
        T = np.eye(4)
        T[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
        T[:3, 3] = [4.0, 0.5, 1.0]
    # Range-gated with the pose (an infinite point fails the gate too), not
    # without it (there only the pass's own test drops an infinite z).
    gate = 6.0 if posed else math.inf
    spec = grid_over((-2.0, -2.0), (6.0, 6.0))
    got, want = Layers(spec), Layers(spec)
    w_got = accumulate_moments(
        got.moments, got.zmin, got.zmax, spec, pts, max_weight=1e9, T_w_l=T, max_range=gate,
        assume_finite=True,
    )  # fmt: skip
    w_want = accumulate_moments(
        want.moments, want.zmin, want.zmax, spec, pts[finite], max_weight=1e9, T_w_l=T,
        max_range=gate,
    )  # fmt: skip
    assert w_got == w_want
    np.testing.assert_array_equal(got.moments, want.moments)  # bit for bit, no NaN
    np.testing.assert_array_equal(got.zmin, want.zmin)
    np.testing.assert_array_equal(got.zmax, want.zmax)
    with pytest.raises(ValueError, match="300 non-finite"):  # the default still checks
        accumulate_moments(got.moments, got.zmin, got.zmax, spec, pts, T_w_l=T)


@ACCUMULATE
def test_non_finite_pose_raises(accumulate: Accumulate) -> None:
    T = np.eye(4)
    T[0, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        Layers(grid_over((0.0, 0.0), (1.0, 1.0))).add(accumulate, np.zeros((3, 3)), T_w_l=T)


@ACCUMULATE
def test_bad_layers_and_limits_raise(accumulate: Accumulate) -> None:
    spec = grid_over((0.0, 0.0), (1.0, 1.0))
    layers = Layers(spec)
    pts = np.zeros((3, 3))
    with pytest.raises(ValueError, match="moments must be float64"):
        accumulate(layers.moments.astype(np.float32), layers.zmin, layers.zmax, spec, pts)
    with pytest.raises(ValueError, match="does not match the grid spec"):
        accumulate(layers.moments[:2], layers.zmin[:2], layers.zmax[:2], spec, pts)
    with pytest.raises(ValueError, match="zmax must be float32"):
        accumulate(layers.moments, layers.zmin, layers.zmax.astype(np.float64), spec, pts)
    with pytest.raises(ValueError, match="max_weight"):
        layers.add(accumulate, pts, max_weight=0.0)
    with pytest.raises(ValueError, match="min_range"):
        layers.add(accumulate, pts, min_range=5.0, max_range=1.0)


def test_fit_rejects_a_window_outside_the_grid_and_bad_resolution() -> None:
    layers = Layers(grid_over((0.0, 0.0), (1.0, 1.0)))
    for fit in (fit_slope, fit_slope_reference):
        with pytest.raises(ValueError, match="outside the grid"):
            layers.fit(fit, SlopeParams(), Window(0, 5, 0, 2))
        with pytest.raises(ValueError, match="resolution"):
            fit(layers.moments, layers.zmin, layers.zmax, Window(0, 1, 0, 1), SlopeParams(),
                resolution=0.0)  # fmt: skip


# ---------------------------------------------------------------- eq. 3


def test_slope_occupancy_eq3_clamped_nan_kept() -> None:
    alpha = np.array([0.0, 0.61, 1.22, 1.5, np.nan], dtype=np.float32)
    o = slope_occupancy(alpha, 1.22)
    assert o.dtype == np.float32
    np.testing.assert_allclose(o[:4], [0.0, 50.0, 100.0, 100.0], rtol=1e-6)
    assert np.isnan(o[4])
    assert slope_occupancy(np.radians(20.74), 1.22) == pytest.approx(
        100 * math.radians(20.74) / 1.22
    )
    with pytest.raises(ValueError, match="alpha_max"):
        slope_occupancy(alpha, 0.0)


# ---------------------------------------------------------------- real data


def ground_plane(pts: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """z = a x + b y + c through the lowest point of each 2 m block, 5-25 m out,
    refitted without outliers: the street, found without our kernels."""
    r = np.hypot(pts[:, 0], pts[:, 1])
    p = pts[(r > 5) & (r < 25)]
    key = np.floor(p[:, 0] / 2) * 1000 + np.floor(p[:, 1] / 2)
    order = np.lexsort((p[:, 2], key))
    k, p = key[order], p[order]
    low = p[np.r_[0, np.flatnonzero(np.diff(k)) + 1]]
    A = np.column_stack([low[:, 0], low[:, 1], np.ones(len(low))])
    z = low[:, 2]
    for _ in range(5):
        coef, *_ = np.linalg.lstsq(A, z, rcond=None)
        keep = np.abs(z - A @ coef) < 0.3
        A, z = A[keep], z[keep]
    return coef


@pytest.mark.data
def test_real_os1_128_street_is_flat_where_the_ground_is_and_steep_where_walls_are() -> None:
    path = data_dir() / "ouster_os1_128" / "scan_000000.npz"
    if not path.is_file():
        pytest.skip(f"real data not found at {path} (set TRAVMAP_DATA)")
    pts = np.load(path)["xyz"]
    spec = GridSpec(origin_x=-40.0, origin_y=-40.0, resolution=RES, width=320, height=320)
    layers = Layers(spec)
    touched = layers.add(accumulate_moments, pts)
    params = SlopeParams()
    f = layers.fit(fit_slope, params, refit_window(touched, spec.shape, params))
    alpha = np.degrees(f.alpha)
    known = np.isfinite(alpha)
    assert known.sum() > 5000
    # Height of each cell's mean above the street plane.
    m = layers.moments[f.window.slices]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_z = m[..., 3] / m[..., 0]
    a, b, c = ground_plane(pts.astype(np.float64))
    assert math.degrees(math.atan(math.hypot(a, b))) < 3  # the street is nearly level
    x, y = (v[f.window.slices] for v in spec.cell_centers())
    height = mean_z - (a * x + b * y + c)
    street = known & (np.abs(height) < 0.15)
    tall = known & (height > 1.5)  # facades, trees, poles
    assert street.sum() > 2000
    assert tall.sum() > 1000
    # Step-aware fusion keeps wall feet off the street (measured 3.56; 4.99 when a
    # centre without its own plane could borrow the plane of a wall beside it).
    assert np.median(alpha[street]) < 4.0
    assert np.mean(alpha[tall] > 60.0) > 0.75  # measured 0.90


# ---------------------------------------------------------------- coarse cells (issue 11)


def gaussian_hill(
    rng: np.random.Generator, res: float, alpha_deg: float, density: float = 0.3
) -> tuple[npt.NDArray[np.float64], GridSpec, npt.NDArray[np.float64]]:
    """A Gaussian hill whose steepest flank is ``alpha_deg``, sampled at ``density``
    points per m^2 (airborne-like) with 1 cm noise; its size scales with the cell
    (sigma = 16 cells). Returns the points, the grid and the true slope (rad) at
    every cell centre."""
    sigma = 16 * res
    half = 2.5 * sigma
    height = math.tan(math.radians(alpha_deg)) * sigma * math.exp(0.5)
    n = int(rng.poisson((2 * half) ** 2 * density))
    xy = rng.uniform(-half, half, (n, 2))
    z = height * np.exp(-(xy**2).sum(axis=1) / (2 * sigma**2))
    pts = np.column_stack([xy, z]) + rng.normal(0.0, 0.01, (n, 3))
    spec = GridSpec.from_bounds((-half, -half), (half, half), res)
    cx, cy = spec.cell_centers()
    r2 = cx**2 + cy**2
    grad = height * np.exp(-r2 / (2 * sigma**2)) * np.sqrt(r2) / sigma**2
    return pts, spec, np.arctan(grad)


@pytest.mark.parametrize("res", [1.0, 5.0])
@pytest.mark.parametrize("alpha_deg", [10.0, 20.0, 30.0])
@IMPLS
def test_hills_on_coarse_cells_every_cell_fitted_within_a_degree(
    accumulate: Accumulate, fit: Fit, res: float, alpha_deg: float
) -> None:
    """Step-aware fusion tests the plane, not the mean height: on coarse cells a
    hill's neighbours (metres above and below) still join, so every cell that the
    paper's plain fusion can fit (its own points, enough around it) is fitted."""
    pts, spec, truth = gaussian_hill(np.random.default_rng(int(alpha_deg * res)), res, alpha_deg)
    layers = Layers(spec)
    layers.add(accumulate, pts)
    f = layers.fit(fit, SlopeParams())
    plain = layers.fit(fit, SlopeParams(fusion_max_dz=math.inf))
    fitted = np.isfinite(f.alpha)
    np.testing.assert_array_equal(fitted, np.isfinite(plain.alpha))
    own = layers.moments[..., 0] > 0
    assert (fitted <= own).all()
    if res == 5.0:  # ~7.5 points per cell: every cell with points of its own
        assert fitted.sum() == own.sum()
    else:  # ~0.3 per cell: those with 6 in their 3x3 (measured 150-241 of ~1700)
        assert fitted.sum() > 100
    err = np.degrees(np.abs(f.alpha - truth))[fitted]
    assert np.median(err) <= 1.0, f"median error {np.median(err):.3f} deg"


@pytest.mark.parametrize("res", [1.0, 5.0])
def test_a_step_on_coarse_cells_is_kept_out_of_a_flat_cell(res: float) -> None:
    """A cliff much taller than the tolerance (res tan 20 deg) still is not fused."""
    rng = np.random.default_rng(11)
    spec = GridSpec.from_bounds((-10 * res, 0.0), (10 * res, 6 * res), res)
    n = round(spec.size_m[0] * spec.size_m[1] * 4 / res**2)  # ~4 points per cell
    xy = np.column_stack([rng.uniform(-10 * res, 10 * res, n), rng.uniform(0, 6 * res, n)])
    z = np.where(xy[:, 0] < 0, 0.0, 4.0 * res)  # a cliff of 4 cells' height at x = 0
    layers = Layers(spec)
    layers.add(accumulate_moments, np.column_stack([xy, z]) + rng.normal(0, 0.01, (n, 3)))
    x, _ = spec.cell_centers()
    beside = (np.abs(x + res / 2) < 1e-9)[1:-1]
    for fit in (fit_slope, fit_slope_reference):
        f = layers.fit(fit, SlopeParams())
        assert np.degrees(np.nanmax(f.alpha[1:-1][beside])) < 3.0
        plain = layers.fit(fit, SlopeParams(fusion_max_dz=math.inf))
        assert np.degrees(np.nanmin(plain.alpha[1:-1][beside])) > 20.0


def test_fusion_tolerance_grows_with_the_cell_not_below_fusion_max_dz() -> None:
    p = SlopeParams()
    assert fusion_tolerance(p, 0.25) == p.fusion_max_dz
    assert fusion_tolerance(p, 5.0) == pytest.approx(5.0 * math.tan(math.radians(20.0)))
    assert fusion_tolerance(SlopeParams(fusion_max_dz=math.inf), 5.0) == math.inf


@pytest.mark.data
def test_real_airborne_tile_at_5m_agrees_with_horn_on_an_idw_dem() -> None:
    """Standard DEM practice on the same ground points: IDW (k=10, p=2) then Horn."""
    path = data_dir() / "airborne_topography" / "topography.npz"
    if not path.is_file():
        pytest.skip(f"real data not found at {path} (set TRAVMAP_DATA)")
    d = np.load(path)
    ground = d["xyz"][d["classification"] == 2]
    res = 5.0
    lo, hi = ground[:, :2].min(axis=0), ground[:, :2].max(axis=0) + 1e-3 * res
    spec = GridSpec.from_bounds((float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1])), res)
    layers = Layers(spec)
    layers.add(accumulate_moments, ground)
    f = layers.fit(fit_slope, SlopeParams())
    own = layers.moments[..., 0] > 0
    fitted = np.isfinite(f.alpha)
    # Before issue 11: 1,416 of 2,578 (the mean-height gate at 0.2 m); now 2,570.
    assert fitted.sum() >= 0.99 * own.sum()
    horn = horn_slope(idw_dem(ground, spec, max_dist=2 * res), res)
    both = fitted & np.isfinite(horn)
    err = np.degrees(np.median(np.abs(f.alpha[both] - horn[both])))
    assert err <= 1.0, f"median |slope - Horn| {err:.2f} deg"  # measured 0.84 (before: 2.48)


def _assert_fast_matches_reference(layers: Layers, params: SlopeParams, window: Window) -> int:
    fast = layers.fit(fit_slope, params, window)
    ref = layers.fit(fit_slope_reference, params, window)
    np.testing.assert_array_equal(np.isnan(fast.alpha), np.isnan(ref.alpha))
    np.testing.assert_allclose(fast.alpha, ref.alpha, atol=1e-5, rtol=0)
    np.testing.assert_allclose(fast.normal, ref.normal, atol=1e-4, rtol=0)
    np.testing.assert_allclose(fast.step, ref.step, atol=1e-5, rtol=0)
    np.testing.assert_allclose(fast.rough, ref.rough, atol=1e-5, rtol=0)
    return int(np.isfinite(fast.alpha).sum())


def test_near_cells_whose_height_range_is_within_tolerance_match_the_reference() -> None:
    """A cell with no plane of its own skips the height test when its 3x3
    height range is within the tolerance (every neighbour would pass): with
    ranges 0.1 mm either side of the tolerance, the fast fit still fuses the
    reference's neighbours. (Heights exactly a tolerance apart are left out:
    there the test is a tie that rounding decides, on either path.)"""
    rng = np.random.default_rng(21)
    spec = GridSpec(origin_x=0.0, origin_y=0.0, resolution=RES, width=40, height=40)
    tol = fusion_tolerance(SlopeParams(), RES)
    # Two points per cell (no plane of its own), heights in steps near tol.
    ii, jj = np.meshgrid(np.arange(40), np.arange(40), indexing="ij")
    level = rng.choice([0.0, tol - 1e-4, tol + 1e-4, 0.5 * tol], size=ii.shape)
    xy = np.column_stack([jj.ravel(), ii.ravel()]) * RES + RES / 2
    z = level.ravel()
    a = np.column_stack([xy + np.array([-0.05, 0.0]), z])
    b = np.column_stack([xy + np.array([0.05, 0.03]), z])
    pts = np.vstack([a, b])
    layers = Layers(spec)
    touched = layers.add(accumulate_moments, pts)
    assert _assert_fast_matches_reference(layers, SlopeParams(), touched) > 500


@pytest.mark.data
def test_fast_fit_matches_the_reference_on_real_scans() -> None:
    """Real clouds take every path of the fast fusion: inner cells with a plane of
    their own, without one (all neighbours near, some left out and re-read
    against a plane), coarse cells borrowing the plane of all, the grid's
    edge, other radii and the paper's plain fusion."""
    scan = data_dir() / "ouster_os1_128" / "scan_000000.npz"
    tile = data_dir() / "airborne_topography" / "topography.npz"
    if not (scan.is_file() and tile.is_file()):
        pytest.skip(f"real data not found under {data_dir()} (set TRAVMAP_DATA)")
    pts = np.load(scan)["xyz"]
    # 30 m square around the sensor: the scan runs off the grid's edges.
    spec = GridSpec(origin_x=-15.0, origin_y=-15.0, resolution=RES, width=120, height=120)
    layers = Layers(spec)
    touched = layers.add(accumulate_moments, pts)
    for params in (
        SlopeParams(),
        SlopeParams(fusion_max_dz=math.inf),
        SlopeParams(neighbour_radius=2, min_points=10),
    ):
        assert _assert_fast_matches_reference(layers, params, touched) > 2000
    d = np.load(tile)
    ground = d["xyz"][d["classification"] == 2]
    for res in (2.0, 5.0):
        lo, hi = ground[:, :2].min(axis=0), ground[:, :2].max(axis=0) + 1e-3 * res
        coarse = Layers(
            GridSpec.from_bounds((float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1])), res)
        )
        coarse.add(accumulate_moments, ground)
        full = Window.full(coarse.spec.shape)
        assert _assert_fast_matches_reference(coarse, SlopeParams(), full) > 2000
