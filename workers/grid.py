"""Grid geometry shared by every layer, and a global map that grows in tiles.

Conventions (binding for every layer, file and message):

* Square cells of ``resolution`` metres, axis aligned in the world (map) frame,
  origin at a cell *corner* (the lower-left corner of cell (0, 0)).
* Arrays are row-major ``[i, j]``: row ``i`` runs along world +y, column ``j``
  along world +x. Cell (i, j) is centred at
  ``x = origin_x + (j + 0.5) * resolution``, ``y = origin_y + (i + 0.5) * resolution``.
* Float layers use NaN for unknown; published occupancy layers use ``UNKNOWN``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec
from workers.tile_store import MemoryTileStore, Tile, TileKey, TileStore, TileStoreError

__all__ = [
    "FREE",
    "LETHAL",
    "UNKNOWN",
    "GridSpec",
    "LayerWindow",
    "TileStats",
    "TiledGrid",
    "Window",
    "window_of",
]

UNKNOWN = -1
"""Occupancy value of a cell with no information."""
FREE = 0
"""Lowest occupancy value: trivially traversable."""
LETHAL = 100
"""Highest occupancy value: not traversable (the body slides, or too steep)."""

#: A tile range (i0, i1, j0, j1): tile rows then columns, half-open.
_Range = tuple[int, int, int, int]


@dataclass(frozen=True, slots=True)
class Window:
    """A half-open rectangle of cells ``[i0, i1) x [j0, j1)`` of one grid."""

    i0: int
    i1: int
    j0: int
    j1: int

    def __post_init__(self) -> None:
        if self.i1 < self.i0 or self.j1 < self.j0:
            msg = f"Window bounds are inverted: {self}"
            raise ValueError(msg)

    @property
    def empty(self) -> bool:
        return self.i1 == self.i0 or self.j1 == self.j0

    @property
    def shape(self) -> tuple[int, int]:
        return (self.i1 - self.i0, self.j1 - self.j0)

    @property
    def slices(self) -> tuple[slice, slice]:
        """Index an ``(H, W, ...)`` array with ``arr[window.slices]``."""
        return (slice(self.i0, self.i1), slice(self.j0, self.j1))

    def union(self, other: Window) -> Window:
        if self.empty:
            return other
        if other.empty:
            return self
        return Window(
            min(self.i0, other.i0),
            max(self.i1, other.i1),
            min(self.j0, other.j0),
            max(self.j1, other.j1),
        )

    def grow(self, cells: int, shape: tuple[int, int]) -> Window:
        """Dilate by ``cells`` on every side, clipped to a grid of ``shape``."""
        if self.empty:
            return self
        return Window(
            max(0, self.i0 - cells),
            min(shape[0], self.i1 + cells),
            max(0, self.j0 - cells),
            min(shape[1], self.j1 + cells),
        )

    def shifted(self, di: int, dj: int) -> Window:
        return Window(self.i0 + di, self.i1 + di, self.j0 + dj, self.j1 + dj)

    @staticmethod
    def none() -> Window:
        return Window(0, 0, 0, 0)

    @staticmethod
    def full(shape: tuple[int, int]) -> Window:
        return Window(0, shape[0], 0, shape[1])


def window_of(spec: GridSpec, xy_min: tuple[float, float], xy_max: tuple[float, float]) -> Window:
    """Cells of ``spec`` overlapping a world box (metres), clipped to the grid."""
    i0, j0 = spec.world_to_cell(np.array(xy_min))
    i1, j1 = spec.world_to_cell(np.array(xy_max))
    return Window(
        int(np.clip(i0, 0, spec.height)),
        int(np.clip(i1 + 1, 0, spec.height)),
        int(np.clip(j0, 0, spec.width)),
        int(np.clip(j1 + 1, 0, spec.width)),
    )


@dataclass(frozen=True, slots=True)
class _LayerDef:
    dtype: np.dtype[Any]
    fill: float | int | bool
    channels: tuple[int, ...]
    stored: bool = True


@dataclass(frozen=True, slots=True)
class LayerWindow:
    """A copy of some layers over a world-aligned box of cells (what a map publishes).

    spec: the window's grid (on the map's lattice). layers: name -> array
    ``(spec.height, spec.width, *channels)``; cells the map never saw hold the
    layer's fill (NaN, -1, ...).
    """

    spec: GridSpec
    layers: dict[str, npt.NDArray[Any]]

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.layers.values())


@dataclass(frozen=True, slots=True)
class TileStats:
    """The tile memory of a map, for health. Bytes are of the layers' arrays."""

    resident_tiles: int
    resident_bytes: int
    max_resident_tiles: int | None
    stored_tiles: int
    stored_bytes: int
    evictions: int
    loads: int
    load_errors: int
    clipped: int
    """``ensure`` calls whose box was wider than the resident window can be."""


@dataclass(slots=True)
class TiledGrid:
    """Named dense layers over a window of whole tiles that follows the data.

    The map starts empty and, as data arrives (``ensure``), covers it in
    whole tiles of ``tile_cells`` x ``tile_cells`` cells. The resident window
    grows up to a side of ``max_extent_m`` (and to ``max_resident_mb`` of
    layers, if set); beyond that it **slides**: tiles that leave it and hold
    data go to ``store`` and come back, unchanged, when the window returns.
    So the map has no extent cap, only a bound on resident memory (and the
    store's own size). The origin stays on the ``resolution`` lattice
    anchored at world (0, 0), so cells keep their identity.

    Layers are plain numpy arrays ``(H, W, *channels)``; kernels index them
    directly. After a growth or a slide the arrays are new objects: re-read
    them from ``layers`` rather than keeping references across ``ensure``.
    A box wider than the window itself (one huge scan) is covered around its
    centre; points beyond are the caller's to drop (``accumulate_moments`` does).
    """

    resolution: float
    tile_cells: int = 64
    max_extent_m: float = 400.0
    frame: str = "map"
    max_resident_mb: float | None = None
    store: TileStore = field(default_factory=MemoryTileStore)
    spec: GridSpec | None = None
    layers: dict[str, npt.NDArray[Any]] = field(default_factory=dict)
    _defs: dict[str, _LayerDef] = field(default_factory=dict)
    evictions: int = 0
    loads: int = 0
    load_errors: int = 0
    clipped: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.resolution) and self.resolution > 0):
            msg = f"TiledGrid.resolution must be > 0 m, got {self.resolution!r}"
            raise ValueError(msg)
        if self.tile_cells <= 0:
            msg = f"TiledGrid.tile_cells must be > 0, got {self.tile_cells!r}"
            raise ValueError(msg)
        if not self.max_extent_m > 0:
            msg = f"TiledGrid.max_extent_m must be > 0, got {self.max_extent_m!r}"
            raise ValueError(msg)
        if self.max_extent_m + 1e-9 < self.tile_m:
            # Growth is by whole tiles: a window below one tile could not hold.
            msg = (
                f"TiledGrid.max_extent_m ({self.max_extent_m} m) is smaller than one tile "
                f"(tile_cells {self.tile_cells} x resolution {self.resolution} = {self.tile_m} m)"
            )
            raise ValueError(msg)
        if self.max_resident_mb is not None and not (
            math.isfinite(self.max_resident_mb) and self.max_resident_mb > 0
        ):
            msg = f"TiledGrid.max_resident_mb must be a number > 0 MB, got {self.max_resident_mb!r}"
            raise ValueError(msg)

    @property
    def tile_m(self) -> float:
        return self.tile_cells * self.resolution

    @property
    def tile_bytes(self) -> int:
        """Bytes one tile of every declared layer takes."""
        cells = self.tile_cells * self.tile_cells
        return sum(cells * math.prod(d.channels) * d.dtype.itemsize for d in self._defs.values())

    @property
    def max_side_tiles(self) -> int | None:
        """Most tiles along one axis of the resident window (None: unbounded)."""
        side: int | None = None
        if math.isfinite(self.max_extent_m):
            side = max(1, math.floor(self.max_extent_m / self.tile_m + 1e-9))
        if self.max_resident_mb is not None and self.tile_bytes > 0:
            fit = max(1, math.isqrt(int(self.max_resident_mb * 2**20 // self.tile_bytes)))
            side = fit if side is None else min(side, fit)
        return side

    @property
    def resident_tiles(self) -> int:
        if self.spec is None:
            return 0
        return (self.spec.height // self.tile_cells) * (self.spec.width // self.tile_cells)

    @property
    def resident_bytes(self) -> int:
        return sum(a.nbytes for a in self.layers.values())

    def stats(self) -> TileStats:
        side = self.max_side_tiles
        return TileStats(
            resident_tiles=self.resident_tiles,
            resident_bytes=self.resident_bytes,
            max_resident_tiles=None if side is None else side * side,
            stored_tiles=len(self.store),
            stored_bytes=self.store.nbytes,
            evictions=self.evictions,
            loads=self.loads,
            load_errors=self.load_errors,
            clipped=self.clipped,
        )

    def add_layer(
        self,
        name: str,
        dtype: npt.DTypeLike,
        fill: float | int | bool,
        channels: tuple[int, ...] = (),
        *,
        stored: bool = True,
    ) -> None:
        """Declare a layer; it is allocated (filled) over the current extent.

        ``stored=False``: the layer does not go to the store with its tile (it
        indexes memory outside the grid, e.g. the vertical filter's blocks); a
        tile that comes back has it at its fill.
        """
        if name in self._defs:
            msg = f"layer {name!r} already exists"
            raise ValueError(msg)
        d = _LayerDef(np.dtype(dtype), fill, channels, stored)
        self._defs[name] = d
        if self.spec is not None:
            self.layers[name] = np.full((*self.spec.shape, *channels), fill, dtype=d.dtype)

    def __getitem__(self, name: str) -> npt.NDArray[Any]:
        return self.layers[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self.layers)

    def _tile_range(self) -> tuple[int, int, int, int]:
        """(ti0, ti1, tj0, tj1): the resident tiles, half-open."""
        assert self.spec is not None
        t = self.tile_m
        ti0 = round(self.spec.origin_y / t)
        tj0 = round(self.spec.origin_x / t)
        return (
            ti0,
            ti0 + self.spec.height // self.tile_cells,
            tj0,
            tj0 + self.spec.width // self.tile_cells,
        )

    def ensure(self, xy_min: tuple[float, float], xy_max: tuple[float, float]) -> tuple[int, int]:
        """Grow, or slide, the resident window to cover a world box.

        Returns ``(di, dj)``: how far existing cells moved in index space (cell
        (i, j) before is (i + di, j + dj) after; negative after a slide, and
        cells that left the window are in the store). (0, 0) when nothing moved.
        """
        need, cur, new = self._plan(xy_min, xy_max)
        side = self.max_side_tiles
        if side is not None and max(need[1] - need[0], need[3] - need[2]) > side:
            self.clipped += 1  # the window covers the box's centre; the rest is dropped
        if new == cur:
            return (0, 0)
        return self._move_to(new)

    def would_move(self, xy_min: tuple[float, float], xy_max: tuple[float, float]) -> bool:
        """Whether :meth:`ensure` of this box would grow or slide the window (and
        may send tiles to the store); changes nothing."""
        _, cur, new = self._plan(xy_min, xy_max)
        return new != cur

    def _plan(
        self, xy_min: tuple[float, float], xy_max: tuple[float, float]
    ) -> tuple[_Range, _Range | None, _Range]:
        """The tile range the box needs, the current one (None before any cell), and
        the one :meth:`ensure` would move to."""
        if not all(math.isfinite(v) for v in (*xy_min, *xy_max)):
            msg = f"TiledGrid.ensure needs a finite box, got min={xy_min}, max={xy_max}"
            raise ValueError(msg)
        t = self.tile_m
        need = (
            math.floor(xy_min[1] / t),
            math.floor(xy_max[1] / t) + 1,
            math.floor(xy_min[0] / t),
            math.floor(xy_max[0] / t) + 1,
        )
        side = self.max_side_tiles
        cur = self._tile_range() if self.spec is not None else None
        if cur is None:
            new = (
                *_fit_axis(need[0], need[1], None, side),
                *_fit_axis(need[2], need[3], None, side),
            )
        else:
            new = (
                *_fit_axis(need[0], need[1], (cur[0], cur[1]), side),
                *_fit_axis(need[2], need[3], (cur[2], cur[3]), side),
            )
        return need, cur, new

    def _move_to(self, new: tuple[int, int, int, int]) -> tuple[int, int]:
        t = self.tile_m
        c = self.tile_cells
        ni0, ni1, nj0, nj1 = new
        spec = GridSpec(
            origin_x=nj0 * t,
            origin_y=ni0 * t,
            resolution=self.resolution,
            width=(nj1 - nj0) * c,
            height=(ni1 - ni0) * c,
            frame=self.frame,
        )
        layers = {
            n: np.full((*spec.shape, *d.channels), d.fill, dtype=d.dtype)
            for n, d in self._defs.items()
        }
        di = dj = 0
        kept: set[TileKey] = set()
        if self.spec is not None:
            ci0, ci1, cj0, cj1 = self._tile_range()
            di, dj = spec.offset_of(self.spec)
            # The overlap moves as one block; the rest of the old window is evicted.
            oi0, oi1 = max(ci0, ni0), min(ci1, ni1)
            oj0, oj1 = max(cj0, nj0), min(cj1, nj1)
            if oi0 < oi1 and oj0 < oj1:
                src = np.s_[(oi0 - ci0) * c : (oi1 - ci0) * c, (oj0 - cj0) * c : (oj1 - cj0) * c]
                dst = np.s_[(oi0 - ni0) * c : (oi1 - ni0) * c, (oj0 - nj0) * c : (oj1 - nj0) * c]
                for n in self._defs:
                    layers[n][dst] = self.layers[n][src]
                kept = {(ti, tj) for ti in range(oi0, oi1) for tj in range(oj0, oj1)}
            for ti in range(ci0, ci1):
                for tj in range(cj0, cj1):
                    if (ti, tj) not in kept:
                        self._evict((ti, tj), (ti - ci0) * c, (tj - cj0) * c)
        for ti in range(ni0, ni1):
            for tj in range(nj0, nj1):
                if (ti, tj) not in kept and (ti, tj) in self.store:
                    self._load((ti, tj), layers, (ti - ni0) * c, (tj - nj0) * c)
        self.layers = layers
        self.spec = spec
        return (di, dj)

    def _tile_view(self, layers: dict[str, npt.NDArray[Any]], i: int, j: int) -> Tile:
        c = self.tile_cells
        return {n: layers[n][i : i + c, j : j + c] for n, d in self._defs.items() if d.stored}

    def _evict(self, key: TileKey, i: int, j: int) -> None:
        tile = self._tile_view(self.layers, i, j)
        # An empty tile is not stored (unless an older copy must be replaced).
        if key in self.store or not all(_is_fill(a, self._defs[n].fill) for n, a in tile.items()):
            self.store.put(key, tile)
            self.evictions += 1

    def _load(self, key: TileKey, layers: dict[str, npt.NDArray[Any]], i: int, j: int) -> None:
        try:
            tile = self.store.get(key)
        except TileStoreError:
            self.load_errors += 1  # the tile comes back empty; the store said why
            return
        if tile is None:
            return
        c = self.tile_cells
        stored = [n for n, d in self._defs.items() if d.stored]
        for n in stored:
            d = self._defs[n]
            a = tile.get(n)
            shape = (c, c, *d.channels)
            if a is None or a.shape != shape or a.dtype != d.dtype:
                self.load_errors += 1
                return
        for n in stored:
            layers[n][i : i + c, j : j + c] = tile[n]
        self.loads += 1

    def spill(self) -> int:
        """Hand every resident tile to the store and empty the window; returns how many
        tiles went (empty ones are not stored, as in a slide).

        Nothing is lost: the cells read back from the store (``read_window``, or the
        next ``ensure``), minus the unstored layers (``vblock``). With a disk store
        this frees the resident memory, e.g. before a whole-map export.
        """
        if self.spec is None:
            return 0
        before = self.evictions
        ci0, ci1, cj0, cj1 = self._tile_range()
        c = self.tile_cells
        for ti in range(ci0, ci1):
            for tj in range(cj0, cj1):
                self._evict((ti, tj), (ti - ci0) * c, (tj - cj0) * c)
        self.layers = {}
        self.spec = None
        return self.evictions - before

    def restore(self, spec: GridSpec, layers: Mapping[str, npt.NDArray[Any]]) -> None:
        """Replace the extent and every layer with saved ones (a snapshot).

        ``layers`` must hold exactly the declared layers, each ``(H, W,
        *channels)`` over ``spec`` in the declared dtype; the spec must lie on
        this grid's lattice (same resolution and frame, tile-aligned origin).
        Raises ValueError naming what does not fit; on error nothing changes.
        """
        if spec.resolution != self.resolution or spec.frame != self.frame:
            msg = (
                f"snapshot grid is {spec.resolution} m in {spec.frame!r}, "
                f"this map is {self.resolution} m in {self.frame!r}"
            )
            raise ValueError(msg)
        t = self.tile_m
        if (
            spec.height % self.tile_cells
            or spec.width % self.tile_cells
            or any(abs(o / t - round(o / t)) > 1e-9 for o in (spec.origin_x, spec.origin_y))
        ):
            msg = f"snapshot grid {spec} is not made of whole {self.tile_cells}-cell tiles"
            raise ValueError(msg)
        if set(layers) != set(self._defs):
            msg = f"snapshot layers {sorted(layers)} are not this map's {sorted(self._defs)}"
            raise ValueError(msg)
        for name, d in self._defs.items():
            a = layers[name]
            want = (*spec.shape, *d.channels)
            if a.shape != want or a.dtype != d.dtype:
                msg = f"snapshot layer {name!r} is {a.shape} {a.dtype}, expected {want} {d.dtype}"
                raise ValueError(msg)
        self.layers = {name: np.array(layers[name], copy=True) for name in self._defs}
        self.spec = spec

    def read_window(
        self,
        xy_min: tuple[float, float],
        xy_max: tuple[float, float],
        names: Iterable[str] | None = None,
    ) -> LayerWindow:
        """A copy of layers ``names`` (default all) over the cells overlapping a world box.

        Resident cells are copied from memory; cells of stored tiles outside
        the resident window are read from the store (a global window at a low
        rate); the rest hold the fill. The box must be finite and not inverted.
        """
        names = list(self._defs) if names is None else list(names)
        for n in names:
            if n not in self._defs:
                msg = f"no layer {n!r} (layers: {', '.join(self._defs)})"
                raise KeyError(msg)
        if not all(math.isfinite(v) for v in (*xy_min, *xy_max)) or (
            xy_max[0] < xy_min[0] or xy_max[1] < xy_min[1]
        ):
            msg = f"read_window needs a finite, non-inverted box, got min={xy_min}, max={xy_max}"
            raise ValueError(msg)
        r = self.resolution
        pad = 1e-9 * r
        spec = GridSpec.from_bounds(
            xy_min,
            (max(xy_max[0], xy_min[0] + pad), max(xy_max[1], xy_min[1] + pad)),
            r,
            self.frame,
        )
        out = {
            n: np.full(
                (*spec.shape, *self._defs[n].channels), self._defs[n].fill, self._defs[n].dtype
            )
            for n in names
        }
        t = self.tile_m
        c = self.tile_cells
        res_tiles = self._tile_range() if self.spec is not None else (0, 0, 0, 0)
        wi0 = math.floor(spec.origin_y / t + 1e-9)
        wj0 = math.floor(spec.origin_x / t + 1e-9)
        wi1 = math.floor((spec.origin_y + spec.height * r) / t - 1e-9) + 1
        wj1 = math.floor((spec.origin_x + spec.width * r) / t - 1e-9) + 1
        if self.spec is not None:
            di, dj = spec.offset_of(self.spec)  # resident cell (i, j) is window (i+di, j+dj)
            H, W = self.spec.shape
            a0, a1 = max(0, -di), min(H, spec.height - di)
            b0, b1 = max(0, -dj), min(W, spec.width - dj)
            if a0 < a1 and b0 < b1:
                for n in names:
                    out[n][a0 + di : a1 + di, b0 + dj : b1 + dj] = self.layers[n][a0:a1, b0:b1]
        for ti in range(wi0, wi1):
            for tj in range(wj0, wj1):
                inside = res_tiles[0] <= ti < res_tiles[1] and res_tiles[2] <= tj < res_tiles[3]
                if inside or (ti, tj) not in self.store:
                    continue
                try:
                    tile = self.store.get((ti, tj))
                except TileStoreError:
                    self.load_errors += 1
                    continue
                if tile is None:
                    continue
                # Tile cell (0, 0) is window cell (oi, oj).
                oi = ti * c - round(spec.origin_y / r)
                oj = tj * c - round(spec.origin_x / r)
                a0, a1 = max(0, -oi), min(c, spec.height - oi)
                b0, b1 = max(0, -oj), min(c, spec.width - oj)
                if a0 < a1 and b0 < b1:
                    for n in names:
                        if n in tile:
                            out[n][a0 + oi : a1 + oi, b0 + oj : b1 + oj] = tile[n][a0:a1, b0:b1]
        return LayerWindow(spec=spec, layers=out)


def _is_fill(a: npt.NDArray[Any], fill: float | int | bool) -> bool:
    if isinstance(fill, float) and math.isnan(fill):
        return bool(np.isnan(a).all())
    return bool((a == fill).all())


def _fit_axis(t0: int, t1: int, cur: tuple[int, int] | None, side: int | None) -> tuple[int, int]:
    """The resident tile range along one axis that covers [t0, t1).

    Grows the current range while it stays within ``side`` tiles; past that,
    a window of ``side`` tiles centred on the need (so the robot can move
    about half a window before the next slide).
    """
    lo, hi = (t0, t1) if cur is None else (min(t0, cur[0]), max(t1, cur[1]))
    if side is None or hi - lo <= side:
        return lo, hi
    if cur is not None and cur[0] <= t0 and t1 <= cur[1]:
        return cur
    n0 = t0 - (side - (t1 - t0)) // 2 if t1 - t0 <= side else t0 + ((t1 - t0) - side) // 2
    return n0, n0 + side
