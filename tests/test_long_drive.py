"""Long drives through the real map code in bounded memory (issue 11 §2, issue 19 §1).

Short scans (16 beams x 64 columns) on 1 m cells and 16 m tiles, so the
whole drive runs in seconds; the map's resident window is bounded to 1 MB
and far tiles go to a real DiskTileStore in a temporary folder. Then
``travmap map`` over a rosbags-written long bag: every output covers the
whole drive, the tiles in the store included, in bounded memory.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.store.tiles import DiskTileStore
from workers.sim.drive import DriveParams, drive, path_xy
from workers.terrain_map import MapParams, TerrainMap
from workers.traversability import TravParams

# One xdist worker runs the whole module: its module fixtures (the long bag and its map)
# are built once, not once per worker that gets one of its tests.
pytestmark = pytest.mark.xdist_group("test_long_drive")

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


# -- `travmap map` over a long drive: every output covers the whole drive (issue 19 §1) ----------
# A rosbags-written bag driven at 15 m/s for 4 s (x = -2 .. 58 m) with a 10 m range gate,
# on 8 m tiles: the resident window (24 m, or a memory bound) slides many times, and the
# ramp at x = 3 .. 9 m ends in the tile store long before the bag ends.


def _long_bag(tmp_path: Path) -> Path:
    from service.ros2.synthetic import write_ramp_bag

    bag = write_ramp_bag(
        tmp_path / "long.mcap", duration_s=4.0, speed=15.0, beams=16, columns=128, camera=False
    )
    return bag.path


def _config(tmp_path: Path, name: str, grid: str) -> Path:
    p = tmp_path / f"{name}.toml"
    p.write_text(
        f"[grid]\nresolution = 0.5\ntile_cells = 16\n{grid}\n[geometry]\nmax_range_m = 10.0\n"
    )
    return p


def _map(
    capsys: Any, bag: Path, out: Path, cfg: Path, *argv: str
) -> tuple[int, dict[str, Any], str]:
    from service.cli import main as cli

    rc = cli(["map", str(bag), "--out", str(out), "--config", str(cfg), "--json", *argv])
    stdout, stderr = capsys.readouterr()
    return rc, json.loads(stdout.strip().splitlines()[-1]), stderr


def _slopes_inside_ramp(out: Path) -> np.ndarray:
    from service.ros2.synthetic import RampScene
    from tests.ros2_bags import ramp_and_flat

    ramp, _ = ramp_and_flat(out, RampScene())
    return ramp


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The long bag and its map with a window that holds the whole drive (no eviction)."""
    from service.cli import main as cli

    tmp = tmp_path_factory.mktemp("reference")
    bag = _long_bag(tmp)
    cfg = _config(tmp, "big", "max_extent_m = 400.0")
    out = tmp / "out"
    assert cli(["map", str(bag), "--out", str(out), "--config", str(cfg)]) == 0
    return bag, out


def _assert_same_map(got: dict[str, np.ndarray], spec: dict[str, Any], ref: Path) -> None:
    """Equal to the reference over its extent; a slope refit beside a tile seam (its
    neighbour had left for the store) may differ by a fraction of a degree."""
    g = json.loads((ref / "grid.json").read_text())
    dj = round((g["origin_x"] - spec["origin_x"]) / spec["resolution"])
    di = round((g["origin_y"] - spec["origin_y"]) / spec["resolution"])
    for name in ("slope_deg", "traversability", "assumed"):
        want = np.load(ref / f"{name}.npy")
        have = got[name][di : di + want.shape[0], dj : dj + want.shape[1]]
        assert have.shape == want.shape, name
        if name == "slope_deg":
            np.testing.assert_array_equal(np.isnan(have), np.isnan(want))
            np.testing.assert_allclose(have, want, atol=0.5, equal_nan=True)
        else:
            np.testing.assert_array_equal(have, want, err_msg=name)
    # Outside the reference's extent nothing is known.
    outside = np.ones(got["slope_deg"].shape, bool)
    outside[di : di + g["height"], dj : dj + g["width"]] = False
    assert not np.isfinite(got["slope_deg"][outside]).any()


def test_map_writes_the_whole_drive_with_the_start_from_the_tile_store(
    tmp_path: Path, capsys: Any, reference: tuple[Path, Path]
) -> None:
    bag, ref = reference
    out = tmp_path / "out"
    rc, stats, stderr = _map(capsys, bag, out, _config(tmp_path, "small", "max_extent_m = 24.0"))
    assert rc == 0, stderr
    grid = json.loads((out / "grid.json").read_text())
    # The defect (issue 19 §1): x = 40 .. 64 m only, the resident window. Now from before
    # the start (x = -2 m, 10 m range) to past the end (x = 58 m).
    x0 = grid["origin_x"]
    x1 = x0 + grid["width"] * grid["resolution"]
    assert x0 <= -12.0
    assert x1 >= 64.0
    ex = stats["export"]
    assert ex["x_range_m"] == [x0, x1]
    assert ex["layout"] == "mosaic"
    assert ex["tiles_stored"] >= 10  # most of the drive had left the 24 m window
    assert stats["grid"] == {k: grid[k] for k in stats["grid"]}
    slope = np.load(out / "slope_deg.npy")
    assert (
        slope.shape
        == (grid["height"], grid["width"])
        == (ex["spec"]["height"], ex["spec"]["width"])
    )
    ramp = _slopes_inside_ramp(out)  # the ramp left the window after the first second
    assert ramp.size > 80  # of 117 cells well inside the ramp
    assert abs(float(np.median(ramp)) - 15.0) < 1.0
    got = {n: np.load(out / f"{n}.npy") for n in ("slope_deg", "traversability", "assumed")}
    _assert_same_map(got, grid, ref)
    assert stats["cells_known_slope"] == int(np.isfinite(slope).sum())
    assert stats["left_out"] == []
    assert "left out" not in stderr
    # The Nav2 map is the traversability, cell for cell, as map_server loads it.
    from tests.nav2_map_io import load_map_from_yaml

    loaded = load_map_from_yaml(out / "map.yaml")
    np.testing.assert_array_equal(loaded.data, got["traversability"])
    assert loaded.origin[:2] == (grid["origin_x"], grid["origin_y"])
    assert loaded.resolution == grid["resolution"]


def test_map_under_a_memory_bound_writes_tiles_with_an_index(
    tmp_path: Path, capsys: Any, reference: tuple[Path, Path]
) -> None:
    """Under 0.6 MB (16 tiles of the map's layers, 36 KB each) the far tiles go to disk;
    ``--layout tiles`` writes them as tiles with an index (auto picks tiles when the mosaic
    would not fit the bound: test_export_holds_the_memory_bound_while_writing)."""
    from service.store.map_export import OUTPUT_LAYERS, iter_tiles

    bag, ref = reference
    out = tmp_path / "out"
    (out).mkdir()
    np.save(out / "slope_deg.npy", np.zeros(3))  # an older run's mosaic must not stay
    rc, stats, stderr = _map(
        capsys, bag, out, _config(tmp_path, "mb", "max_resident_mb = 0.6"), "--layout", "tiles"
    )
    assert rc == 0, stderr
    ex = stats["export"]
    assert ex["layout"] == "tiles"
    assert ex["tiles_stored"] >= 10
    assert ex["bound_bytes"] == int(0.6 * 2**20)
    assert ex["peak_band_bytes"] <= ex["bound_bytes"]
    assert not (out / "slope_deg.npy").exists()
    assert not list(out.glob(".tiles-*"))  # the run's own tile store is gone
    grid = json.loads((out / "grid.json").read_text())
    assert grid["output"] == "tiles"
    assert grid["files"]["index"] == "tiles/index.json"
    # Put the tiles back together: the same map as the reference.
    H, W = grid["height"], grid["width"]
    got = {n: np.full((H, W), fill, dt) for n, (dt, fill) in OUTPUT_LAYERS.items()}
    n_tiles = 0
    for e, layers in iter_tiles(out):
        i = round((e["origin_y"] - grid["origin_y"]) / grid["resolution"])
        j = round((e["origin_x"] - grid["origin_x"]) / grid["resolution"])
        for n, a in layers.items():
            got[n][i : i + e["height"], j : j + e["width"]] = a
        n_tiles += 1
    assert n_tiles == ex["tiles_written"] >= 15
    _assert_same_map(got, grid, ref)
    # The Nav2 map fits (one int8 tile row) and is written whole.
    from tests.nav2_map_io import load_map_from_yaml

    np.testing.assert_array_equal(load_map_from_yaml(out / "map.yaml").data, got["traversability"])


def test_scans_wider_than_the_window_are_said_to_be_left_out(
    tmp_path: Path, capsys: Any, reference: tuple[Path, Path]
) -> None:
    bag, _ = reference
    rc, stats, stderr = _map(
        capsys, bag, tmp_path / "out", _config(tmp_path, "narrow", "max_extent_m = 8.0")
    )
    assert rc == 0
    assert len(stats["left_out"]) == 1
    assert "scans reached wider than the resident window" in stats["left_out"][0]
    assert "travmap map: warning: left out: " in stderr


def test_export_holds_the_memory_bound_while_writing(tmp_path: Path) -> None:
    """With a disk store, the resident window goes to disk first (release) and everything
    the writer allocates (numpy and Python, traced) stays under the bound: tiles (one at a
    time, the index streamed) when the mosaic would not fit. Previews are not drawn here
    (a drawing is up to 800 px, not counted; their samples are)."""
    import tracemalloc

    from service.store.map_export import export_map

    bound = int(0.2 * 2**20)
    params = MapParams(
        resolution=1.0, tile_cells=16, max_extent_m=math.inf, max_resident_mb=bound / 2**20,
        trav=TravParams(mu_default=0.6),
    )  # fmt: skip
    m = TerrainMap(params, store=DiskTileStore(tmp_path / "tiles", resolution=1.0, tile_cells=16))
    dp = DriveParams(distance_m=250.0, speed_mps=20.0, rate_hz=10.0, beams=16, columns=64)
    for sc in drive(dp):
        m.integrate_scan(sc.points_s, sc.T_w_s, sc.stamp_s, min_range=0.5, max_range=7.0)
        m.update_traversability(m.take_dirty())
    st = m.tile_stats()
    assert st.resident_bytes <= bound
    assert st.stored_tiles >= 30
    assert st.clipped == 0  # 2 x 2 tiles of 16 m (147 KB) hold every 14 m scan
    # Once unmeasured: the first run imports and caches (zip codecs, numpy's header parser).
    warm = export_map(m, tmp_path / "w", bound_bytes=bound, previews=False, release=True)
    assert m.grid.resident_bytes == 0  # the window went to the store
    assert warm.tiles_resident == 4
    tracemalloc.start()
    try:
        report = export_map(m, tmp_path / "a", bound_bytes=bound, previews=False, release=True)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert report.layout == "tiles"
    assert report.mosaic_bytes > bound  # 250 m of mosaic does not fit 0.2 MB
    assert peak <= bound, peak
    assert report.left_out == []
    assert report.tiles_written == warm.tiles_written >= 30
    assert report.cells_known_slope == warm.cells_known_slope > 3000
    assert "nav2_yaml" in report.files  # one int8 tile row fits
    # A corrupt stored tile is named, not silently dropped.
    victim = next((tmp_path / "tiles").glob("*.tile"))
    victim.write_bytes(victim.read_bytes()[:100])
    bad = export_map(m, tmp_path / "c", bound_bytes=bound, previews=False)
    assert len(bad.left_out) == 1
    assert f"tile {victim.stem}:" in bad.left_out[0]
    assert "cannot read it back" in bad.left_out[0]
    assert bad.tiles_written <= report.tiles_written


def test_cells_that_slide_out_before_fusion_go_to_the_store_with_their_traversability() -> None:
    """A caller that fuses at its own rate (serve's fusion cap, the bag mapper) may
    integrate scans that move the resident window before the next fusion pass. The
    cells that leave for the store then get their traversability first: before, the
    dirty window was clipped at the slide and the stored tiles kept it unknown."""
    params = MapParams(
        max_extent_m=40.0, trav=TravParams(mu_default=0.6), interpolation=False
    )  # fmt: skip
    m = TerrainMap(params)
    rng = np.random.default_rng(1)

    def scan_at(x: float) -> None:
        pts = np.column_stack([rng.uniform(-4, 4, (4000, 2)), rng.normal(0, 0.005, 4000) - 1.0])
        T = np.eye(4)
        T[0, 3], T[2, 3] = x, 1.0
        m.integrate_scan(pts, T, 0.0)

    scan_at(0.0)
    m.update_traversability(m.take_dirty())  # the first patch fused as usual
    scan_at(10.0)  # not fused yet ...
    scan_at(200.0)  # ... when this scan slides the window 190 m: both patches leave
    assert m.grid.evictions > 0
    back = m.local_window((10.0, 0.0), 2.0, ["trav", "alpha"]).layers
    assert np.isfinite(back["alpha"]).mean() > 0.9  # the geometry went to the store
    known = np.isfinite(back["trav"]).mean()
    assert known > 0.9, f"{known:.0%} of the unfused patch has a traversability"
