"""Deferred slope fits (``TerrainMap(defer_fits=True)``, the bag mapper's) read the same.

The bag mapper refits the slope of the cells scans touched only when a layer is
next read, in one pass over the union of their windows, instead of after every
scan (``travmap bench bag``: geometry 7.1 -> 4.7 CPU ms a scan). That is only
worth having if nothing can tell: the map must hold the same layers, bit for bit,
wherever it is read, a window slide in the middle included.
"""

from __future__ import annotations

import numpy as np
import pytest

from workers.grid import Window
from workers.map_kernels import finish_refits, rows_without
from workers.sim.scene import load_scene
from workers.sim.sensors import LidarConfig
from workers.sim.simulator import Simulator
from workers.terrain_map import MapParams, TerrainMap
from workers.traversability import TravParams

# Every layer a scan or a fit writes (the friction layers stay empty: no camera).
# Short enough that each scan's window is a part of the arena, and the windows differ.
RANGE_M = 5.0
LAYERS = ("moments", "zmin", "zmax", "zmean", "alpha", "step", "rough", "slope_t", "trav", "trav_c")


def _scans(n: int, every: int = 3) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """``n`` scans of the paper arena (ramps, side faces: the vertical filter and the
    step rule both fire), one every ``every`` of the 10 Hz stream: overlapping views."""
    sim = Simulator(
        load_scene(None), seed=1, camera_rate_hz=None, lidar=LidarConfig(beams=32, columns=256)
    )
    out = []
    for k in range(n):
        sc = sim.lidar_scan(60 + every * k)  # from t = 6 s: the first ramps in view
        out.append((sc.points_sensor.astype(np.float64), sc.T_w_l, sc.t))
    return out


def _same(a: TerrainMap, b: TerrainMap, where: str) -> None:
    assert a.spec == b.spec, where
    la, lb = a.layers, b.layers
    for name in LAYERS:
        np.testing.assert_array_equal(la[name], lb[name], err_msg=f"{name} {where}")


@pytest.mark.parametrize("extent_m", [400.0, 12.0])  # 12 m: the window slides on the way
def test_deferred_fits_leave_every_layer_as_fitting_every_scan(extent_m: float) -> None:
    params = MapParams(
        max_extent_m=extent_m, tile_cells=16, trav=TravParams(mu_default=0.6, step_lethal_m=0.15)
    )
    now, later = TerrainMap(params), TerrainMap(params, defer_fits=True)
    moved = 0
    windows = set()
    taken = Window.none()
    for k, (pts, T, t) in enumerate(_scans(40)):
        spec = later.spec
        if extent_m < 100:
            # A caller that takes the changed window before each scan and fuses later:
            # no cell is dirty at a slide, so the fits must go first on their own.
            w = now.take_dirty()
            assert later.take_dirty() == w
            taken = taken.union(w)
        for m in (now, later):
            m.integrate_scan(pts, T, t, min_range=0.5, max_range=RANGE_M)
        moved += spec is not None and later.grid.spec != spec
        windows.add(later._pending_fits[-1][0] if later.fits_pending else None)
        if k % 7 == 6:  # a fusion pass every few scans, as the bag mapper's
            w = now.take_dirty()
            assert later.take_dirty() == w
            w, taken = w.union(taken), Window.none()
            assert later.fits_pending > 0
            now.update_traversability(w)
            later.update_traversability(w)
            assert later.fits_pending == 0
            _same(now, later, f"after scan {k}")
    assert later.fits_pending > 0  # the last scans wait ...
    _same(now, later, "at the end")  # ... and a read fits them first
    assert later.fits_pending == 0
    assert len(windows) > 20  # the scans refit different cells
    if extent_m < 100:
        assert moved > 0  # the slide happened with fits waiting, and lost none


def test_every_read_of_the_slope_fits_first() -> None:
    params = MapParams(trav=TravParams(mu_default=0.6))
    [(pts, T, t)] = _scans(1)
    m = TerrainMap(params, defer_fits=True)
    reads = (
        lambda: m.ground_under(float(T[0, 3]), float(T[1, 3]), (1.0, 0.0)),
        lambda: m.local_window((float(T[0, 3]), float(T[1, 3])), 2.0, ["alpha"]),
        lambda: m.explain(float(T[0, 3]) + 2.0, float(T[1, 3]), t, {}),
        lambda: m.begin_friction(T),
        lambda: m.update_traversability(Window(0, 1, 0, 1)),
        lambda: m.layers,
    )
    for read in reads:
        m.integrate_scan(pts, T, t, min_range=0.5, max_range=30.0)
        assert m.fits_pending == 1
        read()
        assert m.fits_pending == 0
        assert np.isfinite(m.grid.layers["alpha"]).sum() > 100


def test_each_cell_keeps_the_stamp_of_the_last_scan_that_refitted_it() -> None:
    # Three scans' windows inside one union: the stamps as three single refits give.
    h, w = 6, 8
    moments = np.zeros((h, w, 10))
    moments[..., 0] = 2.0
    moments[..., 3] = np.arange(h * w, dtype=np.float64).reshape(h, w)
    moments[0, 0, 0] = 0.0  # no points: zmean NaN
    alpha = np.full((h, w), 0.1, np.float32)
    alpha[1, 1] = np.nan  # no slope: no stamp
    zmean = np.zeros((h, w), np.float32)
    slope_t = np.full((h, w), -1.0)
    scans = [(Window(0, 3, 0, 4), 1.0), (Window(2, 5, 2, 6), 2.0), (Window(1, 2, 0, 2), 3.0)]
    finish_refits(moments, alpha, zmean, slope_t, Window(0, h, 0, w), scans)
    want = np.full((h, w), -1.0)
    for win, s in scans:
        sl = win.slices
        want[sl] = np.where(np.isfinite(alpha[sl]), s, np.nan)
    np.testing.assert_array_equal(slope_t, want)
    assert slope_t[1, 0] == 3.0
    assert slope_t[2, 3] == 2.0
    assert slope_t[5, 7] == -1.0  # in no scan's window: untouched
    assert np.isnan(slope_t[1, 1])
    assert np.isnan(zmean[0, 0])
    assert zmean[2, 3] == np.float32((2 * w + 3) / 2.0)
    with pytest.raises(ValueError, match="inside"):
        finish_refits(moments, alpha[:3], zmean, slope_t, Window(0, 3, 0, w), scans)


def test_rows_without_is_the_boolean_index() -> None:
    rng = np.random.default_rng(0)
    p = rng.normal(size=(1000, 3))
    mask = rng.random(1000) < 0.1
    np.testing.assert_array_equal(rows_without(p, mask), p[~mask])
    assert rows_without(p, np.ones(1000, bool)).shape == (0, 3)
    with pytest.raises(ValueError, match="float64"):
        rows_without(p.astype(np.float32), mask)
    with pytest.raises(ValueError, match="mask"):
        rows_without(p, mask[:10])
