"""Tile stores: the in-memory one (workers/tile_store.py) and the disk one
(service/store/tiles.py), and a TiledGrid paging through them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from schemas.grid import GridSpec
from service.store.tiles import DiskTileStore
from workers.grid import TiledGrid
from workers.tile_store import MemoryTileStore, TileStore, TileStoreError


def tile(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "alpha": rng.random((4, 4)).astype(np.float32),
        "moments": rng.random((4, 4, 10)),
        "material": rng.integers(-1, 5, (4, 4)).astype(np.int16),
        "interp": rng.random((4, 4)) > 0.5,
    }


def disk(tmp_path: Path) -> DiskTileStore:
    return DiskTileStore(tmp_path / "tiles", resolution=0.25, tile_cells=4)


@pytest.mark.parametrize("kind", ["memory", "disk"])
def test_put_get_round_trip_is_exact_and_counted(kind: str, tmp_path: Path) -> None:
    store: TileStore = MemoryTileStore() if kind == "memory" else disk(tmp_path)
    assert isinstance(store, TileStore)
    assert store.get((0, 0)) is None
    assert len(store) == 0
    t = tile(1)
    store.put((3, -7), t)
    t["alpha"][:] = 0.0  # the store kept a copy, not a view
    back = store.get((3, -7))
    assert back is not None
    ref = tile(1)
    for name, a in ref.items():
        np.testing.assert_array_equal(back[name], a)
        assert back[name].dtype == a.dtype
    assert (3, -7) in store
    assert (7, 3) not in store
    assert len(store) == 1
    assert store.nbytes >= sum(a.nbytes for a in ref.values())
    store.put((3, -7), tile(2))  # replaces
    assert len(store) == 1
    again = store.get((3, -7))
    assert again is not None
    np.testing.assert_array_equal(again["moments"], tile(2)["moments"])


def test_disk_store_writes_atomically_and_reopens(tmp_path: Path) -> None:
    s = disk(tmp_path)
    s.put((0, 1), tile(3))
    names = sorted(p.name for p in s.root.iterdir())
    assert names == ["0_1.tile", "store.json"]  # no temporary file left behind
    reopened = disk(tmp_path)
    assert (0, 1) in reopened
    got = reopened.get((0, 1))
    assert got is not None
    np.testing.assert_array_equal(got["alpha"], tile(3)["alpha"])


def test_disk_store_detects_corruption_and_truncation(tmp_path: Path) -> None:
    s = disk(tmp_path)
    s.put((0, 0), tile(4))
    s.put((0, 1), tile(5))
    p = s.path((0, 0))
    raw = bytearray(p.read_bytes())
    raw[-10] ^= 0xFF  # one flipped byte in the payload
    p.write_bytes(bytes(raw))
    with pytest.raises(TileStoreError, match="checksum mismatch"):
        s.get((0, 0))
    q = s.path((0, 1))
    q.write_bytes(q.read_bytes()[:100])
    with pytest.raises(TileStoreError, match="truncated"):
        s.get((0, 1))
    # A bad tile is set aside for a post-mortem and forgotten: the next put rewrites it.
    assert s.get((0, 0)) is None
    assert (0, 0) not in s
    assert any(f.name.startswith("0_0.tile.corrupt-") for f in s.root.iterdir())
    s.put((0, 2), tile(6))
    s.path((0, 2)).write_bytes(b"not a tile at all, but long enough to hold a header....")
    with pytest.raises(TileStoreError, match="not a TRAVTILE file"):
        s.get((0, 2))


def test_disk_store_refuses_a_folder_of_another_grid(tmp_path: Path) -> None:
    disk(tmp_path)
    with pytest.raises(TileStoreError, match="another grid"):
        DiskTileStore(tmp_path / "tiles", resolution=0.5, tile_cells=4)


def test_a_corrupt_tile_comes_back_empty_and_is_counted(tmp_path: Path) -> None:
    s = disk(tmp_path)
    g = TiledGrid(resolution=0.25, tile_cells=4, max_extent_m=2.0, store=s)
    g.add_layer("alpha", np.float32, np.nan)
    g.ensure((0.1, 0.1), (0.2, 0.2))
    g["alpha"][0, 0] = 5.0
    g.ensure((10.1, 10.1), (10.2, 10.2))  # slides away: tile (0, 0) goes to disk
    assert (0, 0) in s
    raw = bytearray(s.path((0, 0)).read_bytes())
    raw[-5] ^= 0x01
    s.path((0, 0)).write_bytes(bytes(raw))
    g.ensure((0.1, 0.1), (0.2, 0.2))
    assert g.load_errors == 1
    assert g.loads == 0
    assert np.isnan(g["alpha"]).all()


def test_read_window_reaches_into_the_store_and_fills_the_unknown() -> None:
    g = TiledGrid(resolution=0.25, tile_cells=4, max_extent_m=2.0)
    g.add_layer("alpha", np.float32, np.nan)
    g.add_layer("material", np.int16, -1)
    g.ensure((0.1, 0.1), (0.2, 0.2))
    g["alpha"][1, 2] = 3.0  # cell centred at (0.625, 0.375)
    g.ensure((20.1, 0.1), (20.2, 0.2))  # the window slides away along x
    w = g.read_window((0.0, 0.0), (40.0, 1.0), ["alpha"])
    assert w.spec.origin_x == 0.0
    assert w.spec.resolution == 0.25
    assert set(w.layers) == {"alpha"}
    i, j = w.spec.world_to_cell(np.array([0.625, 0.375]))
    assert w.layers["alpha"][i, j] == 3.0  # from the store
    assert np.isfinite(w.layers["alpha"]).sum() == 1
    assert w.nbytes == w.layers["alpha"].nbytes
    i, j = w.spec.world_to_cell(np.array([20.15, 0.15]))
    g["alpha"][g.spec.world_to_cell(np.array([20.15, 0.15]))] = 9.0  # type: ignore[union-attr]
    w2 = g.read_window((0.0, 0.0), (40.0, 1.0), ["alpha", "material"])
    assert w2.layers["alpha"][i, j] == 9.0  # from the resident window
    assert (w2.layers["material"] == -1).all()
    with pytest.raises(KeyError, match="no layer"):
        g.read_window((0.0, 0.0), (1.0, 1.0), ["nosuch"])
    with pytest.raises(ValueError, match="non-inverted"):
        g.read_window((1.0, 1.0), (0.0, 0.0))


def test_resident_memory_bound_in_mb_sets_the_window() -> None:
    g = TiledGrid(resolution=0.25, tile_cells=4, max_extent_m=1e9, max_resident_mb=0.01)
    g.add_layer("moments", np.float64, 0.0, (10,))  # 1280 B per tile
    assert g.tile_bytes == 4 * 4 * 80
    assert g.max_side_tiles == 2  # 10,485 B hold 8 tiles: a 2 x 2 window
    g.ensure((0.0, 0.0), (100.0, 0.5))
    assert g.resident_bytes <= 0.01 * 2**20
    with pytest.raises(ValueError, match="max_resident_mb"):
        TiledGrid(resolution=0.25, max_resident_mb=0.0)


def test_a_friction_observation_is_rebased_when_the_map_moves_during_projection() -> None:
    """begin_friction / project_masks / end_friction: the projection runs outside the
    map lock; if the window grew or slid meanwhile the observation moves with it."""
    from workers.friction import FrictionObservation
    from workers.grid import Window
    from workers.terrain_map import MapParams, TerrainMap

    def obs_at(spec: GridSpec, xy: list[list[float]]) -> FrictionObservation:
        i, j = spec.world_to_cell(np.array(xy))
        n = len(xy)
        return FrictionObservation(
            cell_i=np.asarray(i, np.int64), cell_j=np.asarray(j, np.int64),
            material=np.zeros(n, np.int64), confidence=np.ones(n, np.float32),
            pixels=np.full(n, 50, np.int32),
            window=Window(int(i.min()), int(i.max()) + 1, int(j.min()), int(j.max()) + 1),
            n_masks=1,
        )  # fmt: skip

    m = TerrainMap(MapParams(resolution=1.0, tile_cells=16, max_extent_m=48.0))
    kw = {"mu": np.array([0.6]), "material_ids": np.array([3], np.int64), "stamp_s": 1.0}
    spec, _ = m.begin_friction(np.eye(4))  # the camera at the origin: 10 m reach
    cells = [[0.5, 0.5], [-12.5, 0.5]]
    obs = obs_at(spec, cells)
    m.grid.ensure((-30.0, 0.0), (-25.0, 1.0))  # another pipeline grew the map west
    assert m.spec is not None
    assert m.spec.origin_x == spec.origin_x - 16.0
    w = m.end_friction(spec, obs, **kw)  # type: ignore[arg-type]
    i, j = m.spec.world_to_cell(np.array(cells))
    np.testing.assert_array_equal(m.layers["material"][i, j], [3, 3])  # the same world cells
    assert np.isfinite(m.layers["fric_o"]).sum() == 2
    assert w == Window(int(i.min()), int(i.max()) + 1, int(j.min()), int(j.max()) + 1)
    # A slide that takes the cells away: nothing to fuse, nothing written.
    spec2, _ = m.begin_friction(np.eye(4))
    obs2 = obs_at(spec2, cells)
    m.grid.ensure((40.0, 0.0), (41.0, 1.0))
    assert m.end_friction(spec2, obs2, **kw).empty  # type: ignore[arg-type]
