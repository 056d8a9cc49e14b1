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
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec

__all__ = [
    "FREE",
    "LETHAL",
    "UNKNOWN",
    "GridSpec",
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


@dataclass(slots=True)
class TiledGrid:
    """A set of named dense layers whose common extent grows tile by tile.

    The map starts empty and, as data arrives (``ensure``), grows its bounding
    box in whole tiles of ``tile_cells`` x ``tile_cells`` cells, so memory
    follows the area seen. It never grows past ``max_extent_m`` on either
    axis (which must hold at least one tile): points beyond the resulting
    ``spec`` are the caller's to drop (``accumulate_moments`` does).
    The origin stays on the ``resolution`` lattice anchored at world (0, 0),
    so cells keep their identity when the map grows.

    Layers are plain numpy arrays ``(H, W, *channels)``; kernels index them
    directly. After a growth the arrays are new objects: re-read them from
    ``layers`` rather than keeping references across ``ensure``.
    """

    resolution: float
    tile_cells: int = 64
    max_extent_m: float = 400.0
    frame: str = "map"
    spec: GridSpec | None = None
    layers: dict[str, npt.NDArray[Any]] = field(default_factory=dict)
    _defs: dict[str, _LayerDef] = field(default_factory=dict)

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
            # Growth is by whole tiles: a cap below one tile could not hold.
            msg = (
                f"TiledGrid.max_extent_m ({self.max_extent_m} m) is smaller than one tile "
                f"(tile_cells {self.tile_cells} x resolution {self.resolution} = {self.tile_m} m)"
            )
            raise ValueError(msg)

    @property
    def tile_m(self) -> float:
        return self.tile_cells * self.resolution

    def add_layer(
        self,
        name: str,
        dtype: npt.DTypeLike,
        fill: float | int | bool,
        channels: tuple[int, ...] = (),
    ) -> None:
        """Declare a layer; it is allocated (filled) over the current extent."""
        if name in self._defs:
            msg = f"layer {name!r} already exists"
            raise ValueError(msg)
        d = _LayerDef(np.dtype(dtype), fill, channels)
        self._defs[name] = d
        if self.spec is not None:
            self.layers[name] = np.full((*self.spec.shape, *channels), fill, dtype=d.dtype)

    def __getitem__(self, name: str) -> npt.NDArray[Any]:
        return self.layers[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self.layers)

    def ensure(self, xy_min: tuple[float, float], xy_max: tuple[float, float]) -> tuple[int, int]:
        """Grow (if needed, and allowed) to cover a world box.

        Returns ``(di, dj)``: how far existing cells moved in index space
        (0, 0 when the origin did not move). The extent is capped at
        ``max_extent_m``; the box is clipped to the cap around what exists.
        """
        if not all(math.isfinite(v) for v in (*xy_min, *xy_max)):
            msg = f"TiledGrid.ensure needs a finite box, got min={xy_min}, max={xy_max}"
            raise ValueError(msg)
        t = self.tile_m
        ti0 = math.floor(xy_min[1] / t)
        ti1 = math.floor(xy_max[1] / t) + 1
        tj0 = math.floor(xy_min[0] / t)
        tj1 = math.floor(xy_max[0] / t) + 1
        if self.spec is not None:
            cur = self.spec
            ci0 = round(cur.origin_y / t)
            cj0 = round(cur.origin_x / t)
            ci1 = ci0 + cur.height // self.tile_cells
            cj1 = cj0 + cur.width // self.tile_cells
            ni0, ni1 = min(ti0, ci0), max(ti1, ci1)
            nj0, nj1 = min(tj0, cj0), max(tj1, cj1)
        else:
            ni0, ni1, nj0, nj1 = ti0, ti1, tj0, tj1
            ci0 = ci1 = cj0 = cj1 = 0
        max_tiles = max(1, math.floor(self.max_extent_m / t + 1e-9))
        # Clip growth to the cap, keeping what already exists.
        if ni1 - ni0 > max_tiles:
            if self.spec is None:
                ni1 = ni0 + max_tiles
            else:
                ni0 = max(ni0, ci1 - max_tiles)
                ni1 = min(ni1, ni0 + max_tiles)
        if nj1 - nj0 > max_tiles:
            if self.spec is None:
                nj1 = nj0 + max_tiles
            else:
                nj0 = max(nj0, cj1 - max_tiles)
                nj1 = min(nj1, nj0 + max_tiles)
        if self.spec is not None and (ni0, ni1, nj0, nj1) == (ci0, ci1, cj0, cj1):
            return (0, 0)
        new = GridSpec(
            origin_x=nj0 * t,
            origin_y=ni0 * t,
            resolution=self.resolution,
            width=(nj1 - nj0) * self.tile_cells,
            height=(ni1 - ni0) * self.tile_cells,
            frame=self.frame,
        )
        if self.spec is None:
            di = dj = 0
            self.layers = {
                n: np.full((*new.shape, *d.channels), d.fill, dtype=d.dtype)
                for n, d in self._defs.items()
            }
        else:
            di, dj = new.offset_of(self.spec)
            h, w = self.spec.shape
            grown: dict[str, npt.NDArray[Any]] = {}
            for n, d in self._defs.items():
                arr = np.full((*new.shape, *d.channels), d.fill, dtype=d.dtype)
                arr[di : di + h, dj : dj + w] = self.layers[n]
                grown[n] = arr
            self.layers = grown
        self.spec = new
        return (di, dj)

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
