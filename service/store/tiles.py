"""A map's tiles on disk: ``DiskTileStore`` (implements ``workers.tile_store.TileStore``).

One file per tile, ``<root>/<ti>_<tj>.tile``, in the service's checksummed
container (``service/store/container.py``: magic ``TRAVTILE``, version,
length, SHA-256, then the payload, an uncompressed ``.npz`` of the tile's
layers), written atomically (temporary file, ``fsync``, ``os.replace``,
folder synced), so a crash leaves the old tile or the new one, never half
of one. A read checks length and checksum and raises ``TileStoreError``
naming the file; the grid then counts a load error and the tile comes back
empty (the bad file is set aside as ``*.corrupt-<time>`` for a post-mortem).

``<root>/store.json`` records the grid the tiles belong to (resolution,
tile_cells, frame); opening a folder written for another grid is refused.
"""

from __future__ import annotations

import io
import json
import re
from pathlib import Path

import numpy as np

from service.store.container import (
    ContainerError,
    read_checksummed,
    set_aside,
    write_atomic,
    write_checksummed,
)
from workers.tile_store import Tile, TileKey, TileStoreError

__all__ = ["DiskTileStore"]

MAGIC = b"TRAVTILE"
VERSION = 1
_NAME = re.compile(r"^(-?\d+)_(-?\d+)\.tile$")


class DiskTileStore:
    """Tiles as checksummed files under ``root`` (created if missing).

    resolution (m), tile_cells, frame: the grid the tiles belong to; a folder
    that already holds tiles of another grid raises ``TileStoreError``.
    """

    def __init__(
        self, root: Path, *, resolution: float, tile_cells: int, frame: str = "map"
    ) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        meta = {"resolution": float(resolution), "tile_cells": int(tile_cells), "frame": frame}
        manifest = self.root / "store.json"
        if manifest.exists():
            try:
                have = json.loads(manifest.read_text())
            except (OSError, ValueError) as exc:
                msg = f"{manifest}: unreadable tile store manifest ({exc})"
                raise TileStoreError(msg) from None
            if have != meta:
                msg = f"{manifest}: the store holds tiles of another grid {have}, not {meta}"
                raise TileStoreError(msg)
        else:
            write_atomic(manifest, (json.dumps(meta, indent=2) + "\n").encode())
        self._sizes: dict[TileKey, int] = {}
        for p in self.root.iterdir():
            m = _NAME.match(p.name)
            if m:
                self._sizes[(int(m.group(1)), int(m.group(2)))] = p.stat().st_size

    def path(self, key: TileKey) -> Path:
        return self.root / f"{key[0]}_{key[1]}.tile"

    def put(self, key: TileKey, tile: Tile) -> None:
        buf = io.BytesIO()
        arrays = {name: np.ascontiguousarray(a) for name, a in tile.items()}
        np.savez(buf, **arrays)  # type: ignore[arg-type]  # numpy stubs type **kwds as allow_pickle
        size = write_checksummed(
            self.path(key), magic=MAGIC, version=VERSION, payload=buf.getvalue()
        )
        self._sizes[key] = size

    def get(self, key: TileKey) -> Tile | None:
        if key not in self._sizes:
            return None
        path = self.path(key)
        if not path.exists():
            self._sizes.pop(key, None)
            return None
        try:
            payload = read_checksummed(path, magic=MAGIC, version=VERSION)
            with np.load(io.BytesIO(payload), allow_pickle=False) as z:
                return {name: z[name] for name in z.files}
        except (ContainerError, OSError, ValueError) as exc:
            self._set_aside(key, path)
            msg = str(exc) if isinstance(exc, ContainerError) else f"{path}: bad tile ({exc})"
            raise TileStoreError(msg) from None

    def _set_aside(self, key: TileKey, path: Path) -> None:
        """A bad tile is kept for a post-mortem and forgotten (the next put rewrites it)."""
        try:
            set_aside(path)
        except OSError:
            return  # it stays; the next read fails the same way and is counted again
        self._sizes.pop(key, None)

    def __contains__(self, key: object) -> bool:
        return key in self._sizes

    def __len__(self) -> int:
        return len(self._sizes)

    def keys(self) -> list[TileKey]:
        return list(self._sizes)

    @property
    def nbytes(self) -> int:
        return sum(self._sizes.values())
