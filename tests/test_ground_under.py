"""TerrainMap.ground_under and materials_along: what the slip pipeline reads under the robot."""

from __future__ import annotations

import math

import numpy as np
import pytest

from workers.terrain_map import MapParams, TerrainMap


def _map() -> TerrainMap:
    """Flat ground over x, y in [-4, 4] m; material 0 for x < 1 m, 2 beyond (0.25 m cells)."""
    rng = np.random.default_rng(0)
    xy = rng.uniform(-4.0, 4.0, (40000, 2))
    pts = np.column_stack([xy, np.zeros(len(xy))]).astype(np.float32)
    m = TerrainMap(MapParams())
    m.integrate_scan(pts, np.eye(4), 0.0)
    spec = m.grid.spec
    assert spec is not None
    gx, _ = spec.cell_centers()
    m.grid.layers["material"][...] = np.where(gx < 1.0, 0, 2)
    return m


def test_the_wheels_ahead_and_behind_read_the_material_they_stand_on() -> None:
    m = _map()
    # 0.3 m either side of the base: at x = 0.8 the front wheels are on material 2.
    assert m.materials_along(0.8, 0.0, (1.0, 0.0), (-0.3, 0.3)) == [0, 2]
    assert m.materials_along(0.8, 0.0, (-1.0, 0.0), (-0.3, 0.3)) == [2, 0]
    assert m.materials_along(0.0, 0.0, (1.0, 0.0), (-0.3, 0.3)) == [0, 0]
    assert m.materials_along(2.0, 0.0, (0.0, 5.0), (-0.3, 0.3)) == [2, 2]  # any length
    assert m.materials_along(3.9, 0.0, (1.0, 0.0), (0.0, 500.0)) == [2, -1]  # off the map
    assert m.materials_along(0.0, 0.0, (0.0, 0.0), (-0.3, 0.3)) == [-1, -1]
    material, pitch = m.ground_under(0.8, 0.0, (1.0, 0.0))
    assert material == 0
    assert pitch == pytest.approx(0.0, abs=math.radians(0.5))
