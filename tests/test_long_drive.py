"""A 2 km drive through the real map code in bounded memory (issue 11 §2).

Short scans (16 beams x 64 columns) on 1 m cells and 16 m tiles, so the
whole drive runs in seconds; the map's resident window is bounded to 1 MB
and far tiles go to a real DiskTileStore in a temporary folder.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from service.store.tiles import DiskTileStore
from workers.sim.drive import DriveParams, drive, path_xy
from workers.terrain_map import MapParams, TerrainMap
from workers.traversability import TravParams

BOUND_MB = 1.0
STORED = ("moments", "zmin", "zmax", "alpha", "step", "rough", "trav", "interp")


def test_a_2km_drive_maps_the_far_end_in_bounded_memory_and_the_start_comes_back(
    tmp_path: Path,
) -> None:
    # LiDAR only: traversability from the slope with an assumed friction.
    params = MapParams(
        resolution=1.0,
        tile_cells=16,
        max_extent_m=math.inf,
        max_resident_mb=BOUND_MB,
        trav=TravParams(mu_default=0.6),
    )
    store = DiskTileStore(tmp_path / "tiles", resolution=1.0, tile_cells=16)
    m = TerrainMap(params, store=store)
    dp = DriveParams(distance_m=2000.0, speed_mps=20.0, rate_hz=10.0, beams=16, columns=64)
    start: dict[str, np.ndarray] | None = None
    peak = 0
    for sc in drive(dp):
        m.integrate_scan(sc.points_s, sc.T_w_s, sc.stamp_s, min_range=0.5, max_range=20.0)
        m.update_traversability(m.take_dirty())
        peak = max(peak, m.grid.resident_bytes)
        if start is None and sc.distance_m >= 100.0:
            # The start is out of the LiDAR's range from here on: its cells are final.
            start = {
                k: v.copy()
                for k, v in m.local_window((0.0, 0.0), 12.0, list(STORED)).layers.items()
            }
    assert start is not None
    assert np.isfinite(start["alpha"]).mean() > 0.5  # the start was mapped

    # Resident memory stayed under the bound; the rest went to disk.
    assert peak <= BOUND_MB * 2**20
    st = m.tile_stats()
    assert st.resident_bytes <= BOUND_MB * 2**20
    assert st.stored_tiles >= 100  # 2 km of 16 m tiles, two or three across
    assert st.load_errors == 0

    # The far end is mapped (no extent cap drops it).
    x, y, _ = path_xy(2000.0)
    end = m.local_window((x, y), 8.0, ["alpha", "trav"])
    assert np.isfinite(end.layers["alpha"]).mean() > 0.5
    assert np.isfinite(end.layers["trav"]).mean() > 0.5

    # The start, read from the store without moving the window ...
    far = m.local_window((0.0, 0.0), 12.0, list(STORED))
    # ... and after the window comes back (what a revisit does first): equal to before.
    loads = st.loads
    m.grid.ensure((-12.0, -12.0), (12.0, 12.0))
    assert m.tile_stats().loads > loads
    back = m.local_window((0.0, 0.0), 12.0, list(STORED))
    for name, before in start.items():
        np.testing.assert_array_equal(far.layers[name], before, err_msg=name)
        np.testing.assert_array_equal(back.layers[name], before, err_msg=name)
    assert m.grid.resident_bytes <= BOUND_MB * 2**20
