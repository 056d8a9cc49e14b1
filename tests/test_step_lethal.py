"""workers.terrain_map.step_lethal: the physical truth's step rule, measured on the map.

A cell is lethal where the surface changes height by more than the step
limit inside it or across its edge to a neighbour, beyond what its slope
explains (docs/DESIGN.md, "Two ground truths"). Built on the map's own
layers from real LiDAR-like point clouds.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from workers.grid import Window
from workers.terrain_map import MapParams, TerrainMap, step_lethal
from workers.traversability import TravParams


def _map(z_of_x: Callable[[float], float], *, step_lethal_m: float | None = 0.15) -> TerrainMap:
    rng = np.random.default_rng(0)
    xy = rng.uniform(-4.0, 4.0, (60000, 2))
    z = np.vectorize(z_of_x)(xy[:, 0]) + rng.normal(0, 0.005, len(xy))
    m = TerrainMap(MapParams(trav=TravParams(mu_default=0.6, step_lethal_m=step_lethal_m)))
    m.integrate_scan(np.column_stack([xy, z]).astype(np.float32), np.eye(4), 0.0)
    m.update_traversability(m.take_dirty())
    return m


def _lethal_columns(m: TerrainMap) -> set[float]:
    spec = m.grid.spec
    assert spec is not None
    L = m.grid.layers
    w = Window.full(spec.shape)
    hit = step_lethal(L, w, spec.resolution, 0.15)
    gx, _ = spec.cell_centers()
    return {round(float(x), 3) for x in gx[hit]}


def test_a_kerb_over_the_limit_is_lethal_on_both_sides_and_one_below_is_not() -> None:
    high = _map(lambda x: 0.3 if x > 0.0 else 0.0)
    cols = _lethal_columns(high)
    assert {-0.125, 0.125} <= cols  # the two cells beside the face
    assert all(abs(x) < 0.5 for x in cols)  # and only there
    low = _map(lambda x: 0.1 if x > 0.0 else 0.0)
    assert not _lethal_columns(low)


def test_a_steep_ramp_is_no_step() -> None:
    steep = math.tan(math.radians(28.0))
    ramp = _map(lambda x: steep * x)
    assert not _lethal_columns(ramp)


def test_the_map_makes_step_cells_lethal_only_when_asked() -> None:
    on = _map(lambda x: 0.3 if x > 0.0 else 0.0)
    off = _map(lambda x: 0.3 if x > 0.0 else 0.0, step_lethal_m=None)
    spec = on.grid.spec
    assert spec is not None
    gx, gy = spec.cell_centers()
    beside = (np.abs(gx) < 0.2) & (np.abs(gy) < 3.0)
    assert (on.grid.layers["trav"][beside] == 100).all()
    assert not on.grid.layers["assumed"][beside].any()  # lethal by geometry, not assumed
    assert (off.grid.layers["trav"][beside] < 100).mean() > 0.5  # the paper: eq. 11 only


def _layers(z: npt.NDArray[np.float64], alpha_deg: npt.NDArray[np.float64]) -> dict[str, Any]:
    """Map layers of a surface given per cell: mean height z (m), fitted slope (deg), and
    a point range of a flat cell (0.02 m)."""
    return {
        "zmean": z.astype(np.float32),
        "zmin": (z - 0.01).astype(np.float32),
        "zmax": (z + 0.01).astype(np.float32),
        "alpha": np.radians(alpha_deg).astype(np.float32),
    }


def test_a_slope_fitted_across_the_face_does_not_explain_the_face_away() -> None:
    # The paper arena, measured: a ramp's side face 0.24 m high, the ground cell beside
    # it fitted 26 deg (its plane straddles the face), the ramp cell 9 deg. The rise
    # allowance is the lesser slope's (9 deg: 0.04 m over 0.25 m), so 0.24 m is a step.
    z = np.zeros((5, 5))
    z[3:, :] = 0.24
    alpha = np.full((5, 5), 9.0)
    alpha[:3, :] = 0.0
    alpha[2, :] = 26.0
    hit = step_lethal(_layers(z, alpha), Window.full(z.shape), 0.25, 0.15)
    assert hit[2].all()
    assert hit[3].all()
    assert not hit[:2].any()
    assert not hit[4].any()


def test_a_cell_whose_own_fit_straddles_a_face_is_a_step() -> None:
    # A face inside a cell: its points range over 0.30 m and its fitted slope is steep
    # (50 deg: rise over the diagonal 0.42 m, which would excuse it); the flat ground
    # around it shows the range is a step.
    z = np.zeros((5, 5))
    alpha = np.zeros((5, 5))
    L = _layers(z, alpha)
    L["zmax"][2, 2] = 0.30
    L["alpha"][2, 2] = math.radians(50.0)
    hit = step_lethal(L, Window.full(z.shape), 0.25, 0.15)
    assert hit[2, 2]
    assert hit.sum() == 1


def test_a_face_inside_one_cell_marks_that_cell_not_its_clean_neighbour() -> None:
    # A ramp 0.3 m high over columns 3-4 whose side face bulges into cell (2, 2): its
    # points range from the ground to the top, its mean is the top's. The clean ground
    # cell (2, 1) beside it is 0.3 m lower, but the face is inside (2, 2), not on their
    # edge; elsewhere the face runs on the edge between columns 2 and 3.
    z = np.zeros((5, 5))
    z[:, 3:] = 0.3
    z[2, 2] = 0.3
    L = _layers(z, np.zeros((5, 5)))
    L["zmin"][2, 2] = 0.0
    hit = step_lethal(L, Window.full(z.shape), 0.25, 0.15)
    assert hit[2, 2]
    assert not hit[2, 1]
    assert hit[[0, 1, 3, 4], 2].all()
    assert hit[[0, 1, 3, 4], 3].all()
    assert not hit[:, [0, 1, 4]].any()


def test_a_steep_ramp_onto_flat_ground_is_no_step() -> None:
    # A 28 deg ramp's low end on flat ground (continuous: no face) sampled by points.
    steep = math.tan(math.radians(28.0))
    ramp = _map(lambda x: steep * x if x > 0.0 else 0.0)
    assert not _lethal_columns(ramp)


def _kerb_with_holes(beside_lethal: bool) -> TerrainMap:
    """A 0.3 m kerb along x = 0 (its two cells lethal), flat ground either side, and no
    point in two cells: one beside the kerb, one 2 m from it."""
    rng = np.random.default_rng(1)
    xy = rng.uniform(-4.0, 4.0, (80000, 2))
    holes = ((-0.25, 0.0, 1.0, 1.25), (-2.0, -1.75, 1.0, 1.25))  # x0, x1, y0, y1
    for x0, x1, y0, y1 in holes:
        xy = xy[~((xy[:, 0] >= x0) & (xy[:, 0] < x1) & (xy[:, 1] >= y0) & (xy[:, 1] < y1))]
    z = np.where(xy[:, 0] > 0.0, 0.3, 0.0) + rng.normal(0, 0.005, len(xy))
    m = TerrainMap(
        MapParams(
            trav=TravParams(mu_default=0.6, step_lethal_m=0.15), interp_beside_lethal=beside_lethal
        )
    )
    m.integrate_scan(np.column_stack([xy, z]).astype(np.float32), np.eye(4), 0.0)
    m.update_traversability(m.take_dirty())
    return m


def _at(m: TerrainMap, name: str, x: float, y: float) -> Any:
    spec = m.grid.spec
    assert spec is not None
    i, j = spec.world_to_cell(np.array([x, y]))
    return m.grid.layers[name][int(i), int(j)]


def test_no_guess_beside_a_lethal_cell_but_the_paper_fills_it() -> None:
    guarded, filled = _kerb_with_holes(False), _kerb_with_holes(True)
    for m in (guarded, filled):
        assert _at(m, "trav", -0.125, 0.875) == 100.0  # the kerb's ground-side cell, lethal
        assert _at(m, "trav", 0.125, 0.875) == 100.0  # and its top-side one
        assert _at(m, "zmax", -0.125, 1.125) == -np.inf  # the hole beside them: no point
        # The far hole: its neighbours are flat ground, filled either way.
        assert _at(m, "interp", -1.875, 1.125)
        assert 0.0 <= _at(m, "trav", -1.875, 1.125) < 60.0
    # Beside the kerb the mean of eqs. 16-18 would call the hole drivable ...
    assert _at(filled, "interp", -0.125, 1.125)
    assert _at(filled, "trav", -0.125, 1.125) < 100.0
    # ... where the guarded map says it does not know.
    assert not _at(guarded, "interp", -0.125, 1.125)
    assert np.isnan(_at(guarded, "trav", -0.125, 1.125))


def test_improved_mode_leaves_cells_beside_lethal_ones_unknown_and_paper_mode_fills_them() -> None:
    from service.pipelines.context import map_params_from_config
    from service.runtime.config import ServiceConfig

    def params(mode: str, **trav: object) -> MapParams:
        cfg = ServiceConfig().replace(service={"mode": mode}, trav=trav)
        return map_params_from_config(cfg)

    assert not params("improved").interp_beside_lethal
    assert params("improved", interp_beside_lethal=True).interp_beside_lethal
    assert params("paper").interp_beside_lethal  # the paper's eqs. 16-18, always
    assert params("paper", interp_beside_lethal=False).interp_beside_lethal
