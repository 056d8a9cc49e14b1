"""workers.terrain_map.step_lethal: the physical truth's step rule, measured on the map.

A cell is lethal where the surface changes height by more than the step
limit inside it or across its edge to a neighbour, beyond what its slope
explains (docs/DESIGN.md, "Two ground truths"). Built on the map's own
layers from real LiDAR-like point clouds.
"""

from __future__ import annotations

import math

import numpy as np

from workers.grid import Window
from workers.terrain_map import MapParams, TerrainMap, step_lethal
from workers.traversability import TravParams


def _map(z_of_x: object, *, step_lethal_m: float | None = 0.15) -> TerrainMap:
    rng = np.random.default_rng(0)
    xy = rng.uniform(-4.0, 4.0, (60000, 2))
    z = np.vectorize(z_of_x)(xy[:, 0]) + rng.normal(0, 0.005, len(xy))  # type: ignore[call-overload]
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
