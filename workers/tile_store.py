"""Where a map's tiles go when they leave memory: the ``TileStore`` protocol.

A :class:`workers.grid.TiledGrid` keeps a bounded window of tiles resident
and hands every tile that leaves it (holding data) to a store, keyed by its
tile index ``(ti, tj)`` on the lattice anchored at world (0, 0): tile
``(ti, tj)`` covers ``x in [tj * tile_m, (tj + 1) * tile_m)``,
``y in [ti * tile_m, (ti + 1) * tile_m)`` (``tile_m = tile_cells * resolution``).
A tile is a dict of layer name -> array ``(tile_cells, tile_cells, *channels)``.

File I/O is not a kernel: the disk store lives in ``service/store/tiles.py``;
this module has the protocol and :class:`MemoryTileStore`, the in-memory
store that kernels' tests and a map without a configured store use.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

__all__ = ["MemoryTileStore", "Tile", "TileKey", "TileStore", "TileStoreError"]

TileKey = tuple[int, int]
"""(ti, tj): the tile's row (along +y) and column (along +x) on the world lattice."""
Tile = dict[str, npt.NDArray[Any]]


class TileStoreError(Exception):
    """A stored tile cannot be read back (corrupt, truncated, or of another map)."""


@runtime_checkable
class TileStore(Protocol):
    """Tiles by key. ``put`` replaces; ``get`` returns None for a tile never stored."""

    def put(self, key: TileKey, tile: Tile) -> None: ...

    def get(self, key: TileKey) -> Tile | None: ...

    def __contains__(self, key: object) -> bool: ...

    def __len__(self) -> int: ...

    def keys(self) -> list[TileKey]:
        """Every stored tile's key (what a whole-map export reads)."""
        ...

    @property
    def nbytes(self) -> int:
        """Bytes the stored tiles take (in memory or on disk)."""
        ...


class MemoryTileStore:
    """A dict of copies: tiles leave the resident window but not the process."""

    def __init__(self) -> None:
        self._tiles: dict[TileKey, Tile] = {}
        self._nbytes = 0

    def put(self, key: TileKey, tile: Tile) -> None:
        old = self._tiles.get(key)
        if old is not None:
            self._nbytes -= sum(a.nbytes for a in old.values())
        copy = {name: np.array(a, copy=True) for name, a in tile.items()}
        self._tiles[key] = copy
        self._nbytes += sum(a.nbytes for a in copy.values())

    def get(self, key: TileKey) -> Tile | None:
        tile = self._tiles.get(key)
        if tile is None:
            return None
        return {name: a.copy() for name, a in tile.items()}

    def __contains__(self, key: object) -> bool:
        return key in self._tiles

    def __len__(self) -> int:
        return len(self._tiles)

    def keys(self) -> list[TileKey]:
        return list(self._tiles)

    @property
    def nbytes(self) -> int:
        return self._nbytes
