"""workers/grid.py (Window, window_of, TiledGrid) and schemas/grid.py (GridSpec)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.grid import GridSpec
from workers.grid import FREE, LETHAL, UNKNOWN, TiledGrid, Window, window_of

SPEC = GridSpec(origin_x=-2.0, origin_y=3.0, resolution=0.25, width=8, height=4, frame="odom")


# ---------------------------------------------------------------- GridSpec


def test_special_values() -> None:
    assert (UNKNOWN, FREE, LETHAL) == (-1, 0, 100)


def test_cell_centres_follow_the_convention() -> None:
    x, y = SPEC.cell_center(1, 2)  # row i along +y, column j along +x
    assert (float(x), float(y)) == (-2.0 + 2.5 * 0.25, 3.0 + 1.5 * 0.25)
    cx, cy = SPEC.cell_centers()
    assert cx.shape == cy.shape == SPEC.shape == (4, 8)
    assert cx[0, 7] == pytest.approx(-2.0 + 7.5 * 0.25)
    assert cy[3, 0] == pytest.approx(3.0 + 3.5 * 0.25)
    i, j = SPEC.world_to_cell(np.stack([cx, cy], axis=-1))
    np.testing.assert_array_equal(i, np.arange(4)[:, None] * np.ones((1, 8)))
    np.testing.assert_array_equal(j, np.ones((4, 1)) * np.arange(8)[None, :])


@settings(max_examples=200, deadline=None)
@given(
    x=st.floats(-1e4, 1e4, allow_nan=False),
    y=st.floats(-1e4, 1e4, allow_nan=False),
    res=st.sampled_from([0.05, 0.1, 0.25, 1.0, 2.5]),
)
def test_world_to_cell_puts_a_point_inside_its_cell(x: float, y: float, res: float) -> None:
    spec = GridSpec(origin_x=-37.5, origin_y=12.25, resolution=res, width=1, height=1)
    i, j = spec.world_to_cell(np.array([x, y]))
    cx, cy = spec.cell_center(i, j)
    assert abs(float(cx) - x) <= res / 2 * (1 + 1e-9) + 1e-9
    assert abs(float(cy) - y) <= res / 2 * (1 + 1e-9) + 1e-9


def test_contains_and_offset_of() -> None:
    assert SPEC.contains([0, 3, 4, -1], [0, 7, 0, 0]).tolist() == [True, True, False, False]
    other = GridSpec(origin_x=-1.0, origin_y=2.5, resolution=0.25, width=2, height=2)
    di, dj = SPEC.offset_of(other)
    assert (di, dj) == (-2, 4)  # other's (0, 0) is our (-2, 4)
    ox, oy = other.cell_center(0, 0)
    assert SPEC.cell_center(di, dj) == (pytest.approx(ox), pytest.approx(oy))


def test_from_bounds_is_on_the_lattice_and_covers_the_box() -> None:
    g = GridSpec.from_bounds((-1.1, 0.3), (2.0, 1.9), 0.5)
    assert (g.origin_x, g.origin_y) == (-1.5, 0.0)
    assert (g.width, g.height) == (7, 4)  # [-1.5, 2.0) x [0.0, 2.0)
    assert g.frame == "map"
    with pytest.raises(ValueError, match="empty or inverted"):
        GridSpec.from_bounds((1.0, 0.0), (1.0, 2.0), 0.5)


def test_to_dict_round_trip_and_missing_fields() -> None:
    d = SPEC.to_dict()
    assert d == {
        "origin_x": -2.0, "origin_y": 3.0, "resolution": 0.25, "width": 8, "height": 4,
        "frame": "odom",
    }  # fmt: skip
    assert GridSpec.from_dict(d) == SPEC
    assert GridSpec.from_dict({k: v for k, v in d.items() if k != "frame"}).frame == "map"
    with pytest.raises(ValueError, match="missing field 'width'"):
        GridSpec.from_dict({k: v for k, v in d.items() if k != "width"})


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"resolution": 0.0}, "resolution must be > 0"),
        ({"origin_x": math.nan}, "origin_x must be finite"),
        ({"width": -1}, "width/height"),
        ({"frame": ""}, "frame"),
    ],
)
def test_grid_spec_rejects_bad_values(kw: dict[str, object], match: str) -> None:
    base: dict[str, object] = {
        "origin_x": 0.0, "origin_y": 0.0, "resolution": 1.0, "width": 1, "height": 1,
    }  # fmt: skip
    with pytest.raises(ValueError, match=match):
        GridSpec(**{**base, **kw})  # type: ignore[arg-type]


# ---------------------------------------------------------------- Window


def test_window_shape_slices_union_grow_shift() -> None:
    w = Window(1, 3, 2, 6)
    assert w.shape == (2, 4)
    arr = np.arange(40).reshape(5, 8)
    assert arr[w.slices].shape == (2, 4)
    assert w.union(Window.none()) == w
    assert Window.none().union(w) == w
    assert w.union(Window(0, 2, 5, 8)) == Window(0, 3, 2, 8)
    assert w.grow(2, (5, 8)) == Window(0, 5, 0, 8)
    assert Window.none().grow(3, (5, 8)).empty
    assert w.shifted(2, -1) == Window(3, 5, 1, 5)
    assert Window.full((5, 8)) == Window(0, 5, 0, 8)
    with pytest.raises(ValueError, match="inverted"):
        Window(3, 1, 0, 1)


def test_window_of_clips_to_the_grid() -> None:
    assert window_of(SPEC, (-1.9, 3.1), (-1.6, 3.3)) == Window(0, 2, 0, 2)
    assert window_of(SPEC, (-100.0, -100.0), (100.0, 100.0)) == Window.full(SPEC.shape)
    assert window_of(SPEC, (50.0, 50.0), (60.0, 60.0)).empty


# ---------------------------------------------------------------- TiledGrid


def tiled(**kw: float) -> TiledGrid:
    g = TiledGrid(resolution=0.25, tile_cells=4, max_extent_m=kw.pop("cap", 8.0), **kw)  # type: ignore[arg-type]
    g.add_layer("alpha", np.float32, np.nan)
    g.add_layer("moments", np.float64, 0.0, (10,))
    return g


def value_at(g: TiledGrid, name: str, x: float, y: float) -> float:
    assert g.spec is not None
    i, j = g.spec.world_to_cell(np.array([x, y]))
    return float(g[name][i, j])


def test_first_ensure_allocates_whole_tiles_around_the_box() -> None:
    g = tiled()
    assert g.spec is None
    assert g.ensure((0.1, 0.1), (1.4, 0.6)) == (0, 0)
    assert g.spec is not None
    assert (g.spec.origin_x, g.spec.origin_y, g.spec.width, g.spec.height) == (0.0, 0.0, 8, 4)
    assert g["alpha"].shape == (4, 8)
    assert np.isnan(g["alpha"]).all()
    assert g["moments"].shape == (4, 8, 10)
    assert g.ensure((0.2, 0.2), (0.9, 0.9)) == (0, 0)  # already covered: nothing moves


def test_growth_keeps_every_cell_at_its_world_position() -> None:
    g = tiled()
    g.ensure((0.1, 0.1), (0.9, 0.9))
    rng = np.random.default_rng(0)
    probes = rng.uniform(0.0, 0.99, (20, 2))
    for k, (x, y) in enumerate(probes):
        i, j = g.spec.world_to_cell(np.array([x, y]))  # type: ignore[union-attr]
        g["alpha"][i, j] = k
        g["moments"][i, j, 3] = 100 + k
    before = {(float(x), float(y)): value_at(g, "alpha", x, y) for x, y in probes}
    di, dj = g.ensure((-2.5, -1.2), (0.5, 0.5))  # grows down and left
    assert (di, dj) == (8, 12)  # old (0, 0) is now (8, 12): 2 and 3 tiles of 4 cells
    assert g.spec is not None
    assert (g.spec.origin_x, g.spec.origin_y) == (-3.0, -2.0)
    for (x, y), v in before.items():
        assert value_at(g, "alpha", x, y) == v
    i, j = g.spec.world_to_cell(probes)
    np.testing.assert_array_equal(g["moments"][i, j, 3], g["alpha"][i, j] + 100)
    assert np.isnan(value_at(g, "alpha", -2.9, -1.9))  # new cells are filled
    assert g.ensure((0.0, 0.0), (3.5, 2.5)) == (0, 0)  # growing up/right moves nothing
    assert (g.spec.width, g.spec.height) == (28, 20)  # x in [-3, 4), y in [-2, 3) m


def test_past_the_cap_the_window_slides_and_far_tiles_come_back_from_the_store() -> None:
    g = tiled(cap=4.0)  # 4 tiles of 1 m per axis resident at most
    g.ensure((0.1, 0.1), (0.9, 0.9))
    i, j = g.spec.world_to_cell(np.array([0.5, 0.5]))  # type: ignore[union-attr]
    g["alpha"][i, j] = 7.0
    g["moments"][i, j] = np.arange(10)
    g.ensure((-100.0, -100.0), (100.0, 100.0))  # wider than the window: around its centre
    assert g.spec is not None
    assert g.spec.size_m == (4.0, 4.0)
    assert (g.spec.origin_x, g.spec.origin_y) == (-2.0, -2.0)
    assert value_at(g, "alpha", 0.5, 0.5) == 7.0  # still inside
    assert g.clipped == 1  # counted: health reports it (map_at_extent_cap)
    # A box beyond the window: the window follows it (no cap, nothing dropped) ...
    di, dj = g.ensure((50.0, 50.0), (51.0, 51.0))
    assert g.spec.size_m == (4.0, 4.0)
    assert g.spec.contains(*g.spec.world_to_cell(np.array([50.5, 50.5]))).all()
    # Centred on the need: tiles [49, 53) per axis; old cell (0, 0) at -2 m is now -204.
    assert (g.spec.origin_x, g.spec.origin_y) == (49.0, 49.0)
    assert (di, dj) == (-204, -204)
    assert g.stats().resident_tiles == 16
    # ... the tile with data went to the store (empty tiles are not stored) ...
    assert (0, 0) in g.store
    assert len(g.store) == 1
    assert g.evictions == 1
    g["alpha"][:] = 1.0  # the far place holds other data
    # ... and comes back unchanged when the window returns.
    g.ensure((0.1, 0.1), (0.9, 0.9))
    assert value_at(g, "alpha", 0.5, 0.5) == 7.0
    i, j = g.spec.world_to_cell(np.array([0.5, 0.5]))
    np.testing.assert_array_equal(g["moments"][i, j], np.arange(10))
    assert np.isnan(value_at(g, "alpha", 0.2, 0.2))  # a cell never written
    assert g.loads == 1
    assert len(g.store) == 1 + 16  # and now the far window's 16 tiles, all written
    st = g.stats()
    assert (st.stored_tiles, st.resident_tiles, st.max_resident_tiles) == (17, 16, 16)
    assert st.resident_bytes == 16 * (4 * 4) * (4 + 80)  # 16 tiles of 4 x 4 cells


def test_a_layer_added_later_is_allocated_and_names_are_unique() -> None:
    g = tiled()
    g.ensure((0.0, 0.0), (1.0, 1.0))
    g.add_layer("interp", np.bool_, False)
    assert g["interp"].shape == g.spec.shape  # type: ignore[union-attr]
    assert not g["interp"].any()
    assert set(g) == {"alpha", "moments", "interp"}
    with pytest.raises(ValueError, match="already exists"):
        g.add_layer("alpha", np.float32, 0.0)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"resolution": 0.0}, "resolution"),
        ({"resolution": 0.25, "tile_cells": 0}, "tile_cells"),
        ({"resolution": 0.25, "max_extent_m": 0.0}, "max_extent_m must be > 0"),
        ({"resolution": 0.25, "max_extent_m": 10.0}, "smaller than one tile"),  # 64 x 0.25 = 16 m
    ],
)
def test_tiled_grid_rejects_bad_parameters(kw: dict[str, float], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        TiledGrid(**kw)  # type: ignore[arg-type]


def test_ensure_rejects_a_non_finite_box() -> None:
    with pytest.raises(ValueError, match="finite box"):
        tiled().ensure((0.0, math.nan), (1.0, 1.0))
