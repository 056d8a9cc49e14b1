"""Nav2 map_server maps (service/store/nav2_map.py) read back by a model of map_io.cpp.

The loader model (tests/nav2_map_io.py) follows ``loadMapYaml`` and
``loadMapFromFile`` of nav2_map_server/src/map_io.cpp, in its jazzy/rolling
(Eigen) and humble (per-pixel) versions; a file we write must give back our
grid cell for cell, with its origin and resolution.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from schemas.grid import GridSpec
from service.store.map_export import write_grid_files
from service.store.nav2_map import Nav2MapWriter, encode_pixels, write_nav2_map
from tests.nav2_map_io import MapLoadError, load_map_from_yaml, load_map_yaml

VERSIONS = ("jazzy", "humble")


def grid_with_every_value(h: int = 13, w: int = 17, seed: int = 0) -> np.ndarray:
    """Every value -1..100 at least once, and an asymmetric layout (flips show)."""
    rng = np.random.default_rng(seed)
    g = rng.integers(-1, 101, size=(h, w)).astype(np.int8)
    g.flat[:102] = np.arange(-1, 101, dtype=np.int8)
    g[0, :] = -1  # the bottom row unknown, the top row lethal
    g[-1, :] = 100
    return g


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("mode", ["raw", "scale"])
def test_every_value_and_unknown_come_back_cell_for_cell(
    tmp_path: Path, mode: str, version: str
) -> None:
    g = grid_with_every_value()
    m = write_nav2_map(tmp_path, g, origin_x=-928.0, origin_y=-16.25, resolution=0.25, mode=mode)
    assert m.yaml == tmp_path / "map.yaml"
    assert m.image.name == ("map.png" if mode == "scale" else "map.pgm")
    loaded = load_map_from_yaml(m.yaml, version)
    assert (loaded.width, loaded.height) == (g.shape[1], g.shape[0])
    np.testing.assert_array_equal(loaded.data, g)
    assert loaded.resolution == 0.25
    assert loaded.origin == (-928.0, -16.25, 0.0)


@pytest.mark.parametrize("version", VERSIONS)
def test_trinary_gives_the_three_classes_at_the_thresholds(tmp_path: Path, version: str) -> None:
    g = grid_with_every_value()
    m = write_nav2_map(
        tmp_path, g, origin_x=0.0, origin_y=0.0, resolution=0.5, mode="trinary",
        free_thresh=0.25, occupied_thresh=0.65,
    )  # fmt: skip
    want = np.full(g.shape, -1, np.int8)
    want[(g >= 0) & (g <= 25)] = 0
    want[g >= 65] = 100
    np.testing.assert_array_equal(load_map_from_yaml(m.yaml, version).data, want)


def test_the_image_top_row_is_the_map_top(tmp_path: Path) -> None:
    """One lethal cell at row 0 (lowest y), column 0: the PGM's last row, first pixel."""
    g = np.zeros((4, 6), np.int8)
    g[0, 0] = 100
    m = write_nav2_map(tmp_path, g, origin_x=1.0, origin_y=2.0, resolution=1.0)
    raw = m.image.read_bytes()
    assert raw.startswith(b"P5\n6 4\n255\n")
    px = np.frombuffer(raw[len(b"P5\n6 4\n255\n") :], np.uint8).reshape(4, 6)
    assert px[3, 0] == 100
    assert int(px.sum()) == 100


def test_streamed_bands_equal_one_write(tmp_path: Path) -> None:
    g = grid_with_every_value(h=24, w=9)
    a = write_nav2_map(tmp_path / "a", g, origin_x=0, origin_y=0, resolution=0.1, mode="scale")
    w = Nav2MapWriter(
        tmp_path / "b", width=9, height=24, origin_x=0, origin_y=0, resolution=0.1, mode="scale"
    )
    for top in range(24, 0, -8):  # top band first
        w.write_band(g[top - 8 : top])
    b = w.close()
    np.testing.assert_array_equal(load_map_from_yaml(a.yaml).data, load_map_from_yaml(b.yaml).data)
    np.testing.assert_array_equal(load_map_from_yaml(b.yaml).data, g)


def test_yaml_has_every_key_the_loader_requires(tmp_path: Path) -> None:
    g = np.zeros((2, 2), np.int8)
    m = write_nav2_map(tmp_path, g, origin_x=0.1, origin_y=-0.3, resolution=0.05, frame="odom")
    p = load_map_yaml(m.yaml)
    assert p["mode"] == "raw"
    assert p["negate"] is False
    assert p["image"] == tmp_path / "map.pgm"
    assert "frame_id to 'odom'" in m.yaml.read_text()
    # The loader refuses a yaml without a threshold (yaml_get_value throws): ours has both.
    text = m.yaml.read_text().replace("free_thresh", "# free_thresh")
    (tmp_path / "bad.yaml").write_text(text)
    with pytest.raises(MapLoadError, match="free_thresh"):
        load_map_yaml(tmp_path / "bad.yaml")


def test_bad_values_and_modes_are_refused_by_name(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"-1 or 0\.\.100"):
        encode_pixels(np.array([[101]], np.int16), "raw")
    with pytest.raises(ValueError, match="integer"):
        encode_pixels(np.array([[0.5]]), "raw")
    with pytest.raises(ValueError, match="mode"):
        write_nav2_map(tmp_path, np.zeros((1, 1), np.int8), origin_x=0, origin_y=0,
                       resolution=1, mode="binary")  # fmt: skip
    w = Nav2MapWriter(tmp_path, width=2, height=4, origin_x=0, origin_y=0, resolution=1)
    w.write_band(np.zeros((2, 2), np.int8))
    with pytest.raises(ValueError, match="2 of 4 rows"):
        w.close()
    assert not (tmp_path / "map.yaml").exists()  # no yaml names a half image
    assert not list(tmp_path.glob("map.pgm*"))


def test_grid_files_for_the_demo(tmp_path: Path) -> None:
    """write_grid_files: traversability.npy, grid.json and the Nav2 map agree."""
    import json

    spec = GridSpec(origin_x=-3.0, origin_y=4.5, resolution=0.25, width=7, height=5)
    t = np.full(spec.shape, np.nan)
    t[1, 2], t[4, 6], t[0, 0] = 12.4, 100.0, 0.0
    files = write_grid_files(tmp_path, t, spec)
    assert files == {
        "traversability": "traversability.npy", "grid": "grid.json",
        "nav2_yaml": "map.yaml", "nav2_image": "map.pgm",
    }  # fmt: skip
    occ = np.load(tmp_path / "traversability.npy")
    assert occ.dtype == np.int8
    assert (occ[1, 2], occ[4, 6], occ[0, 0], occ[3, 3]) == (12, 100, 0, -1)
    doc = json.loads((tmp_path / "grid.json").read_text())
    assert GridSpec.from_dict(doc) == spec
    assert doc["files"]["nav2_yaml"] == "map.yaml"
    loaded = load_map_from_yaml(tmp_path / "map.yaml")
    np.testing.assert_array_equal(loaded.data, occ)
    assert loaded.origin[:2] == (spec.origin_x, spec.origin_y)
