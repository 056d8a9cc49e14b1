"""The whole map to files: every cell ever mapped, from the resident window and the tile store.

A :class:`~workers.terrain_map.TerrainMap` keeps a bounded window of tiles
in memory and the tiles it left behind in its store
(:mod:`workers.tile_store`). :func:`export_map` writes both, over the
bounding box of every tile with data (the resident ones that hold a point
or a value, and every stored one), tile row by tile row from the top of the map down, so
nothing is ever assembled whole in memory:

* ``mosaic`` layout: ``slope_deg.npy``, ``step_m.npy``, ``roughness_m.npy``,
  ``friction_mu.npy`` (float32, NaN unknown), ``traversability.npy`` (int8,
  -1 unknown, 0..100), ``assumed.npy`` (bool) over the whole extent, on the
  conventions of ``travmap grid`` (row i, column j is the cell centred at
  ``x = origin_x + (j + 0.5) * resolution``, ``y = origin_y + (i + 0.5) *
  resolution``), and ``grid.json`` giving that extent. Each ``.npy`` is
  written in place, one tile row at a time (its header first, then each
  band at its offset).
* ``tiles`` layout (a drive whose mosaic would not fit the memory bound):
  ``tiles/<ti>_<tj>.npz`` holding the same six layers for each tile with
  data, and ``tiles/index.json`` listing each tile's file and grid (origin,
  width, height, cells known); ``grid.json`` gives the whole extent and
  names the index. Tile ``(ti, tj)`` covers ``x in [tj * tile_m, (tj + 1) *
  tile_m)``, ``y in [ti * tile_m, (ti + 1) * tile_m)``.
* both: ``map.yaml`` + ``map.pgm`` (Nav2 ``map_server``, see
  :mod:`service.store.nav2_map`) of the traversability over the whole
  extent, streamed the same way (left out, and said so, in the tiles
  layout when its rows would not fit the bound); and the previews
  ``<layer>.png``, sampled every ``k`` cells when the map is larger than
  ``PREVIEW_MAX_SIDE`` cells a side (the report says ``k``).

Memory: with a bound ``bound_bytes`` (``grid.max_resident_mb``) and
``release``, the resident window first goes to the (disk) store, so the
whole bound is the writer's. ``auto`` picks the mosaic only when the whole
mosaic would fit the bound (beside what stays resident, and the reading of
one tile, ``TILE_IO_FACTOR`` tiles and ``TILE_IO_FIXED``); its working set is one tile row of the
output layers. The tiles layout holds one tile as it is read and, for the
Nav2 map, one tile row of int8. The previews' samples count against what
is left; drawing a preview (at most ``PREVIEW_MAX_SIDE`` cells a side, 800
px) is not counted.

Anything that cannot be written is in :attr:`ExportReport.left_out` (a
tile the store cannot read back, tiles that came back empty during the run,
scans wider than the window, a Nav2 map over the bound), for the caller to
print and put in its JSON.
"""

from __future__ import annotations

import gc
import json
import math
import os
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any, Literal

import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec
from service.store.nav2_map import Nav2MapWriter
from workers.friction import friction_mu
from workers.grid import TiledGrid
from workers.terrain_map import TerrainMap
from workers.tile_store import TileKey, TileStoreError
from workers.traversability import to_occupancy_int8

__all__ = [
    "DEFAULT_MOSAIC_MAX_BYTES",
    "OUTPUT_LAYERS",
    "PREVIEW_MAX_SIDE",
    "ExportReport",
    "Layout",
    "export_map",
    "map_extent",
    "output_layers",
    "write_grid_files",
]

Layout = Literal["auto", "mosaic", "tiles"]

#: Output layer -> (dtype, fill for a cell never mapped).
OUTPUT_LAYERS: dict[str, tuple[np.dtype[Any], Any]] = {
    "slope_deg": (np.dtype(np.float32), np.nan),
    "step_m": (np.dtype(np.float32), np.nan),
    "roughness_m": (np.dtype(np.float32), np.nan),
    "friction_mu": (np.dtype(np.float32), np.nan),
    "traversability": (np.dtype(np.int8), -1),
    "assumed": (np.dtype(np.bool_), False),
}
#: The map's layers the outputs are made from.
SOURCE_LAYERS = ("alpha", "step", "rough", "fric_o", "trav", "assumed")
CELL_BYTES = sum(dt.itemsize for dt, _ in OUTPUT_LAYERS.values())  # 18

TILE_IO_FACTOR = 3
TILE_IO_FIXED = 64 * 1024
"""Reading one stored tile holds its file's bytes, its arrays and the zip reader's buffers:
measured 64 KB for a 9 KB tile; counted as ``TILE_IO_FACTOR`` tiles and ``TILE_IO_FIXED``."""
DEFAULT_MOSAIC_MAX_BYTES = 2**30
"""With no memory bound, ``auto`` writes tiles past a 1 GiB mosaic (~60 M cells)."""
PREVIEW_MAX_SIDE = 2048
"""Previews are sampled every k cells past this many cells a side."""
PREVIEW_LAYERS = ("slope_deg", "step_m", "roughness_m", "friction_mu", "traversability")


def output_layers(
    raw: Mapping[str, npt.NDArray[Any]], mu_max: float
) -> dict[str, npt.NDArray[Any]]:
    """The written layers of a block of map cells (the map's ``alpha``, ``step``, ``rough``,
    ``fric_o``, ``trav``, ``assumed``): slope in degrees, step and roughness in m, friction
    mu (``mu_max`` from the map's friction parameters), traversability int8, assumed bool."""
    return {
        "slope_deg": np.degrees(raw["alpha"]).astype(np.float32),
        "step_m": np.asarray(raw["step"], dtype=np.float32),
        "roughness_m": np.asarray(raw["rough"], dtype=np.float32),
        "friction_mu": friction_mu(raw["fric_o"], mu_max).astype(np.float32),
        "traversability": to_occupancy_int8(raw["trav"]),
        "assumed": np.asarray(raw["assumed"], dtype=bool),
    }


@dataclass(slots=True)
class ExportReport:
    """What :func:`export_map` wrote, and what it left out (each with why)."""

    layout: str
    spec: GridSpec | None
    """The whole extent (None: nothing was mapped)."""
    tiles_resident: int = 0
    tiles_stored: int = 0
    """Stored tiles outside the resident window (a stored copy of a resident tile is older)."""
    tiles_written: int = 0
    """Tiles with data that went into the outputs (both layouts)."""
    cells_known_slope: int = 0
    cells_known_traversability: int = 0
    left_out: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    files: dict[str, str] = field(default_factory=dict)
    """Role -> path relative to the output folder."""
    preview_stride: int = 1
    mosaic_bytes: int = 0
    bound_bytes: int | None = None
    peak_band_bytes: int = 0
    """The largest block the writer held at once (a tile row, or a tile and the Nav2 row)."""

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["spec"] = self.spec.to_dict() if self.spec is not None else None
        if self.spec is not None:
            s = self.spec
            d["cells"] = s.width * s.height
            d["x_range_m"] = [s.origin_x, s.origin_x + s.width * s.resolution]
            d["y_range_m"] = [s.origin_y, s.origin_y + s.height * s.resolution]
        return d


def _resident_range(grid: TiledGrid) -> tuple[int, int, int, int] | None:
    """(ti0, ti1, tj0, tj1) of the resident window, half-open; None when empty."""
    spec: GridSpec | None = grid.spec
    if spec is None:
        return None
    t, c = grid.tile_m, grid.tile_cells
    ti0, tj0 = round(spec.origin_y / t), round(spec.origin_x / t)
    return ti0, ti0 + spec.height // c, tj0, tj0 + spec.width // c


def _resident_with_data(grid: TiledGrid, res: tuple[int, int, int, int]) -> list[TileKey]:
    """Resident tiles holding anything: a point, a slope, a friction or a traversability
    (the window also covers tiles it grew over that no scan reached)."""
    c = grid.tile_cells
    L = grid.layers
    held = np.zeros((res[1] - res[0], res[3] - res[2]), bool)
    for name in ("alpha", "fric_o", "trav"):
        if name in L:
            known = np.isfinite(L[name])
            held |= known.reshape(held.shape[0], c, held.shape[1], c).any(axis=(1, 3))
    if "moments" in L:
        pts = L["moments"][..., 0] > 0
        held |= pts.reshape(held.shape[0], c, held.shape[1], c).any(axis=(1, 3))
    return [(res[0] + int(a), res[2] + int(b)) for a, b in zip(*np.nonzero(held), strict=True)]


def map_extent(grid: TiledGrid) -> tuple[GridSpec | None, tuple[int, int, int, int] | None]:
    """The grid over every tile with data, resident or stored (a tile is stored only
    when it holds some), and its tile range (half-open); (None, None) if there is none."""
    res = _resident_range(grid)
    keys: list[TileKey] = list(grid.store.keys())
    if res is not None:
        keys += _resident_with_data(grid, res)
    if not keys:
        return None, None
    ti0 = min(k[0] for k in keys)
    ti1 = max(k[0] for k in keys) + 1
    tj0 = min(k[1] for k in keys)
    tj1 = max(k[1] for k in keys) + 1
    t, c = grid.tile_m, grid.tile_cells
    spec = GridSpec(
        origin_x=tj0 * t, origin_y=ti0 * t, resolution=grid.resolution,
        width=(tj1 - tj0) * c, height=(ti1 - ti0) * c, frame=grid.frame,
    )  # fmt: skip
    return spec, (ti0, ti1, tj0, tj1)


class _NpyBands:
    """A C-order ``.npy`` written band by band at its offsets (bands in any order)."""

    def __init__(self, path: Path, shape: tuple[int, int], dtype: np.dtype[Any]) -> None:
        self.path, self.shape, self.dtype = path, shape, dtype
        self._partial = path.with_name(path.name + ".partial")
        self._f: IO[bytes] = self._partial.open("wb+")
        header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
                  "shape": shape}  # fmt: skip
        np.lib.format.write_array_header_1_0(self._f, header)
        self._data0 = self._f.tell()
        # The file's full size at once: bands never written read back as zeros, so
        # every band is written (the fill where no tile holds data).
        self._f.truncate(self._data0 + shape[0] * shape[1] * dtype.itemsize)

    def write_rows(self, i0: int, rows: npt.NDArray[Any]) -> None:
        self._f.seek(self._data0 + i0 * self.shape[1] * self.dtype.itemsize)
        self._f.write(np.ascontiguousarray(rows, dtype=self.dtype).tobytes())

    def close(self) -> None:
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        os.replace(self._partial, self.path)

    def abort(self) -> None:
        if not self._f.closed:
            self._f.close()
        self._partial.unlink(missing_ok=True)


def _tile_source(
    grid: TiledGrid, res: tuple[int, int, int, int] | None, report: ExportReport
) -> Callable[[TileKey], Mapping[str, npt.NDArray[Any]] | None]:
    """key -> the tile's source layers: the resident copy (views), else the stored one."""
    c = grid.tile_cells

    def get(key: TileKey) -> Mapping[str, npt.NDArray[Any]] | None:
        ti, tj = key
        if res is not None and res[0] <= ti < res[1] and res[2] <= tj < res[3]:
            i, j = (ti - res[0]) * c, (tj - res[2]) * c
            return {n: grid.layers[n][i : i + c, j : j + c] for n in SOURCE_LAYERS}
        if key not in grid.store:
            return None
        try:
            tile = grid.store.get(key)
        except TileStoreError as exc:
            report.left_out.append(f"tile {ti}_{tj}: the store cannot read it back ({exc})")
            return None
        finally:
            # numpy's .npy header parser (ast.literal_eval) leaves reference cycles for
            # every array it reads; left to the collector's thresholds they pile up to
            # ~100 KB. The youngest generation, once per tile, is cheap.
            gc.collect(0)
        if tile is None:
            return None
        missing = [n for n in SOURCE_LAYERS if n not in tile]
        if missing:
            report.left_out.append(f"tile {ti}_{tj}: stored without {', '.join(missing)}")
            return None
        return tile

    return get


def _has_data(out: Mapping[str, npt.NDArray[Any]]) -> bool:
    return bool(np.isfinite(out["slope_deg"]).any() or (out["traversability"] >= 0).any())


def export_map(
    terrain: TerrainMap,
    out: Path,
    *,
    layout: Layout = "auto",
    bound_bytes: int | None = None,
    nav2_mode: str = "raw",
    previews: bool = True,
    release: bool = False,
) -> ExportReport:
    """Write every cell of ``terrain`` to ``out`` (see the module docstring).

    bound_bytes: the memory bound for the map's layers and the writer's arrays
    (None: none; ``auto`` then writes tiles past ``DEFAULT_MOSAIC_MAX_BYTES``).
    release: hand the resident window to the store first (``TiledGrid.spill``), so
    with a disk store the whole bound is the writer's; the map is then empty in
    memory, its cells in the store. Raises OSError when ``out`` cannot be written.
    """
    terrain.fit_pending()  # a mapper that defers its slope fits: up to its last scan
    grid = terrain.grid
    mu_max = float(terrain.params.friction.mu_max)
    spec, trange = map_extent(grid)
    report = ExportReport(layout="mosaic", spec=spec, bound_bytes=bound_bytes)
    st = grid.stats()
    if st.load_errors:
        report.left_out.append(
            f"{st.load_errors} tiles could not be read back from the store while mapping "
            "(they came back empty; their earlier cells are lost)"
        )
    if st.clipped:
        report.left_out.append(
            f"{st.clipped} scans reached wider than the resident window "
            f"(grid.max_extent_m / max_resident_mb): their farthest points were dropped"
        )
    if spec is None or trange is None:
        report.layout = "none"
        return report
    res = _resident_range(grid)
    res_keys = (
        {(ti, tj) for ti in range(res[0], res[1]) for tj in range(res[2], res[3])}
        if res is not None
        else set()
    )
    report.tiles_resident = len(res_keys)
    report.tiles_stored = len(set(grid.store.keys()) - res_keys)
    if release:
        grid.spill()
        res = None  # every tile now comes from the store
    c = grid.tile_cells
    H, W = spec.height, spec.width
    band_cells = c * W
    report.mosaic_bytes = H * W * CELL_BYTES
    resident = grid.resident_bytes
    # Reading a stored tile holds its file and its arrays, about two tiles at once.
    tile_io = TILE_IO_FACTOR * grid.tile_bytes + TILE_IO_FIXED
    if layout == "auto":
        if bound_bytes is None:
            fits = report.mosaic_bytes <= DEFAULT_MOSAIC_MAX_BYTES
        else:
            fits = resident + report.mosaic_bytes + tile_io <= bound_bytes
        layout = "mosaic" if fits else "tiles"
    report.layout = layout
    budget = None if bound_bytes is None else max(0, bound_bytes - resident)
    if layout == "tiles":
        why = (
            f"the mosaic ({report.mosaic_bytes / 2**20:.2f} MB) would not fit the memory bound "
            f"({bound_bytes / 2**20:.2f} MB)"
            if bound_bytes is not None
            else f"the mosaic ({report.mosaic_bytes / 2**20:.1f} MB) is over "
            f"{DEFAULT_MOSAIC_MAX_BYTES / 2**30:.0f} GiB"
        )
        report.notes.append(f"written as tiles with an index (tiles/index.json): {why}")

    out.mkdir(parents=True, exist_ok=True)
    ti0, ti1, tj0, tj1 = trange
    source = _tile_source(grid, res, report)

    # Previews: every k-th cell, k so that the samples fit what the bound leaves.
    k = max(1, math.ceil(max(H, W) / PREVIEW_MAX_SIDE))
    if budget is not None:
        per_cell = 4 * len(PREVIEW_LAYERS)
        while k < max(H, W) and math.ceil(H / k) * math.ceil(W / k) * per_cell > budget // 4:
            k += 1
    report.preview_stride = k
    rows_k = np.arange(0, H, k)
    cols_k = np.arange(0, W, k)
    preview = (
        {n: np.full((rows_k.size, cols_k.size), np.nan, np.float32) for n in PREVIEW_LAYERS}
        if previews
        else {}
    )
    if previews and k > 1:
        report.notes.append(
            f"previews show one cell in {k} along each axis (the map is {W} x {H} cells)"
        )

    # The Nav2 map: rows of the whole width; in the tiles layout only when a tile row fits.
    nav2: Nav2MapWriter | None = None
    nav2_band_bytes = band_cells * (2 if nav2_mode == "scale" else 1)
    if nav2_mode != "none":
        if layout == "tiles" and budget is not None and nav2_band_bytes + tile_io > budget:
            report.left_out.append(
                f"the Nav2 map (map.yaml): one tile row of it ({nav2_band_bytes} B) would not "
                "fit the memory bound"
            )
        else:
            nav2 = Nav2MapWriter(
                out, width=W, height=H, origin_x=spec.origin_x, origin_y=spec.origin_y,
                resolution=spec.resolution, frame=spec.frame, mode=nav2_mode,
            )  # fmt: skip

    npys: dict[str, _NpyBands] = {}
    index: _TileIndex | None = None
    tiles_dir = out / "tiles"
    _remove_stale_tiles(tiles_dir)  # an earlier run's tiles would read as this run's
    try:
        if layout == "mosaic":
            for name, (dt, _) in OUTPUT_LAYERS.items():
                npys[name] = _NpyBands(out / f"{name}.npy", (H, W), dt)
        else:
            index = _TileIndex(tiles_dir, tile_cells=c, resolution=spec.resolution,
                               frame=spec.frame)  # fmt: skip
        for ti in range(ti1 - 1, ti0 - 1, -1):  # top of the map first (the Nav2 image's order)
            i0 = (ti - ti0) * c
            band = (
                {n: np.full((c, W), fill, dt) for n, (dt, fill) in OUTPUT_LAYERS.items()}
                if layout == "mosaic"
                else None
            )
            trav_band = (
                band["traversability"]
                if band is not None
                else (np.full((c, W), -1, np.int8) if nav2 is not None else None)
            )
            held = band_cells * CELL_BYTES if band is not None else 0
            held += band_cells if band is None and trav_band is not None else 0
            held += tile_io
            for tj in range(tj0, tj1):
                raw = layers = None  # the last tile's arrays go before the next is read
                raw = source((ti, tj))
                if raw is None:
                    continue
                layers = output_layers(raw, mu_max)
                if not _has_data(layers):
                    continue
                report.tiles_written += 1
                report.cells_known_slope += int(np.isfinite(layers["slope_deg"]).sum())
                report.cells_known_traversability += int((layers["traversability"] >= 0).sum())
                j0 = (tj - tj0) * c
                if band is not None:
                    for n, a in layers.items():
                        band[n][:, j0 : j0 + c] = a
                elif index is not None:
                    index.add((ti, tj), layers)
                    if trav_band is not None:
                        trav_band[:, j0 : j0 + c] = layers["traversability"]
                if preview:
                    _sample(preview, layers, rows_k=rows_k, cols_k=cols_k, i0=i0, j0=j0, c=c)
            report.peak_band_bytes = max(report.peak_band_bytes, held)
            if band is not None:
                for n, w in npys.items():
                    w.write_rows(i0, band[n])
            if nav2 is not None and trav_band is not None:
                nav2.write_band(trav_band)
        for w in npys.values():
            w.close()
        if index is not None:
            index.close()
        if nav2 is not None:
            m = nav2.close()
            report.files["nav2_yaml"] = m.yaml.name
            report.files["nav2_image"] = m.image.name
    except BaseException:
        for w in npys.values():
            w.abort()
        if index is not None:
            index.abort()
        if nav2 is not None:
            nav2.abort()
        raise

    if layout == "mosaic":
        for n in OUTPUT_LAYERS:
            report.files[n] = f"{n}.npy"
    else:
        report.files["index"] = "tiles/index.json"
        for n in OUTPUT_LAYERS:  # a mosaic of an earlier run would read as this one
            (out / f"{n}.npy").unlink(missing_ok=True)
    grid_doc = {
        **spec.to_dict(),
        "output": layout,
        "files": dict(report.files),
    }
    (out / "grid.json").write_text(json.dumps(grid_doc, indent=2) + "\n")
    report.files["grid"] = "grid.json"
    if preview:
        _write_previews(out, preview, spec.resolution * k)
        for n in PREVIEW_LAYERS:
            report.files[f"{n}_png"] = f"{n}.png"
    return report


class _TileIndex:
    """The tiles layout: one ``.npz`` per tile and ``index.json``, written as they come
    (one line per tile), so the index never has to be held whole."""

    def __init__(self, tiles_dir: Path, *, tile_cells: int, resolution: float, frame: str) -> None:
        tiles_dir.mkdir(parents=True, exist_ok=True)
        self.dir, self.c, self.res = tiles_dir, tile_cells, resolution
        self.path = tiles_dir / "index.json"
        self._partial = tiles_dir / "index.json.partial"
        self._f: IO[str] = self._partial.open("w")
        head = {
            "tile_cells": tile_cells, "tile_m": tile_cells * resolution,
            "resolution": resolution, "frame": frame, "layers": list(OUTPUT_LAYERS),
            "convention": "tile (ti, tj) covers x in [tj, tj + 1) * tile_m, y in [ti, ti + 1) "
            "* tile_m; in a tile, row i along world +y, column j along +x, cell centres at "
            "origin + (index + 0.5) * resolution",
        }  # fmt: skip
        self._f.write(json.dumps(head)[:-1] + ', "tiles": [\n')
        self._n = 0

    def add(self, key: TileKey, layers: Mapping[str, npt.NDArray[Any]]) -> None:
        ti, tj = key
        name = f"{ti}_{tj}.npz"
        tmp = self.dir / (name + ".partial")
        with tmp.open("wb") as f:
            np.savez(f, **{n: np.ascontiguousarray(a) for n, a in layers.items()})  # type: ignore[arg-type]
        os.replace(tmp, self.dir / name)
        t = self.c * self.res
        entry = {
            "ti": ti, "tj": tj, "file": name, "origin_x": tj * t, "origin_y": ti * t,
            "width": self.c, "height": self.c,
            "cells_known_slope": int(np.isfinite(layers["slope_deg"]).sum()),
            "cells_known_traversability": int((layers["traversability"] >= 0).sum()),
        }  # fmt: skip
        self._f.write((",\n" if self._n else "") + json.dumps(entry))
        self._n += 1

    def close(self) -> None:
        self._f.write("\n]}\n")
        self._f.close()
        os.replace(self._partial, self.path)

    def abort(self) -> None:
        if not self._f.closed:
            self._f.close()
        self._partial.unlink(missing_ok=True)


def _remove_stale_tiles(tiles_dir: Path) -> None:
    """A tiles layout an earlier run left here would read as this run's."""
    index = tiles_dir / "index.json"
    if not index.exists():
        return
    try:
        doc = json.loads(index.read_text())
        names = [str(e["file"]) for e in doc.get("tiles", [])]
    except (OSError, ValueError, KeyError, TypeError):
        names = []
    for name in names:
        (tiles_dir / Path(name).name).unlink(missing_ok=True)
    index.unlink(missing_ok=True)


def _sample(
    preview: dict[str, npt.NDArray[np.float32]],
    layers: Mapping[str, npt.NDArray[Any]],
    *,
    rows_k: npt.NDArray[np.int64],
    cols_k: npt.NDArray[np.int64],
    i0: int,
    j0: int,
    c: int,
) -> None:
    """Copy the tile's cells that fall on the preview's lattice (every k-th)."""
    ri = np.nonzero((rows_k >= i0) & (rows_k < i0 + c))[0]
    cj = np.nonzero((cols_k >= j0) & (cols_k < j0 + c))[0]
    if ri.size == 0 or cj.size == 0:
        return
    sub = np.ix_(rows_k[ri] - i0, cols_k[cj] - j0)
    dst = np.ix_(ri, cj)
    for n in PREVIEW_LAYERS:
        v = layers[n][sub].astype(np.float32)
        if n == "traversability":
            v[v < 0] = np.nan
        preview[n][dst] = v


_PREVIEW_STYLE = {
    "slope_deg": "slope",
    "step_m": "step",
    "roughness_m": "roughness",
    "friction_mu": "friction",
    "traversability": "traversability",
}


def _write_previews(out: Path, preview: Mapping[str, npt.NDArray[Any]], resolution: float) -> None:
    """North-up previews with a legend, unknown grey (the styles of ``service.render``)."""
    from service.render import layer_picture, write_png

    for n, values in preview.items():
        write_png(out / f"{n}.png", layer_picture(_PREVIEW_STYLE[n], values, resolution=resolution))


def iter_tiles(path: Path) -> Iterator[tuple[dict[str, Any], dict[str, npt.NDArray[Any]]]]:
    """Read back a tiles layout (``tiles/index.json``): (index entry, layers) per tile."""
    doc = json.loads((path / "tiles" / "index.json").read_text())
    for e in doc["tiles"]:
        with np.load(path / "tiles" / e["file"], allow_pickle=False) as z:
            yield e, {n: z[n] for n in z.files}


def write_grid_files(
    out: Path,
    traversability: npt.NDArray[Any],
    spec: GridSpec,
    *,
    nav2_mode: str = "raw",
) -> dict[str, str]:
    """A traversability grid's files, as ``travmap map`` writes them: ``traversability.npy``
    (int8, -1 unknown, 0..100), ``grid.json`` (the grid, ``travmap grid``'s row i /
    column j convention) and the Nav2 ``map.yaml`` + image. ``traversability``: (H, W) on
    ``spec``, float (NaN unknown, 0..100) or int8. Returns role -> file name."""
    from service.store.nav2_map import write_nav2_map

    t = np.asarray(traversability)
    if t.shape != spec.shape:
        msg = f"traversability is {t.shape}, the grid {spec.shape}"
        raise ValueError(msg)
    occ = t.astype(np.int8) if t.dtype == np.int8 else to_occupancy_int8(t)
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / "traversability.npy", occ)
    m = write_nav2_map(
        out, occ, origin_x=spec.origin_x, origin_y=spec.origin_y, resolution=spec.resolution,
        frame=spec.frame, mode=nav2_mode,
    )  # fmt: skip
    files = {
        "traversability": "traversability.npy",
        "grid": "grid.json",
        "nav2_yaml": m.yaml.name,
        "nav2_image": m.image.name,
    }
    doc = {
        **spec.to_dict(),
        "convention": "row i along world +y, column j along +x; cell (i, j) centred at "
        "x = origin_x + (j + 0.5) * resolution, y = origin_y + (i + 0.5) * resolution",
        "files": {k: v for k, v in files.items() if k != "grid"},
    }
    (out / "grid.json").write_text(json.dumps(doc, indent=2) + "\n")
    return files
