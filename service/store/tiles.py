"""A map's tiles on disk: ``DiskTileStore`` (implements ``workers.tile_store.TileStore``).

One file per tile, ``<root>/<ti>_<tj>.tile``: a 16-byte header (magic
``b"TRAVTILE"``, format version, payload length), the SHA-256 of the
payload, then the payload, an uncompressed ``.npz`` of the tile's layers.
Writes are atomic: the bytes go to a temporary file in the same folder,
are flushed to disk (``fsync``), and ``os.replace`` puts it in place, so a
crash leaves the old tile or the new one, never half of one. A read checks
the length and the checksum and raises ``TileStoreError`` naming the file.

``<root>/store.json`` records the grid the tiles belong to (resolution,
tile_cells, frame); opening a folder written for another grid is refused.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import struct
import tempfile
from pathlib import Path

import numpy as np

from workers.tile_store import Tile, TileKey, TileStoreError

__all__ = ["DiskTileStore"]

MAGIC = b"TRAVTILE"
VERSION = 1
_HEADER = struct.Struct("<8sIQ")  # magic, version, payload bytes (little-endian)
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
            _atomic_write(manifest, (json.dumps(meta, indent=2) + "\n").encode())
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
        payload = buf.getvalue()
        data = _HEADER.pack(MAGIC, VERSION, len(payload)) + hashlib.sha256(payload).digest()
        _atomic_write(self.path(key), data + payload)
        self._sizes[key] = len(data) + len(payload)

    def get(self, key: TileKey) -> Tile | None:
        if key not in self._sizes:
            return None
        path = self.path(key)
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            self._sizes.pop(key, None)
            return None
        except OSError as exc:
            msg = f"{path}: cannot read tile ({exc.strerror or exc})"
            raise TileStoreError(msg) from None
        head = _HEADER.size + 32
        if len(raw) < head:
            msg = f"{path}: truncated tile ({len(raw)} bytes, header needs {head})"
            raise TileStoreError(msg)
        magic, version, n = _HEADER.unpack_from(raw)
        if magic != MAGIC or version != VERSION:
            msg = f"{path}: not a travmap tile (magic {magic!r}, version {version})"
            raise TileStoreError(msg)
        payload = raw[head:]
        if len(payload) != n:
            msg = f"{path}: truncated tile (payload {len(payload)} of {n} bytes)"
            raise TileStoreError(msg)
        if hashlib.sha256(payload).digest() != raw[_HEADER.size : head]:
            msg = f"{path}: checksum mismatch (the tile is corrupt)"
            raise TileStoreError(msg)
        try:
            with np.load(io.BytesIO(payload), allow_pickle=False) as z:
                return {name: z[name] for name in z.files}
        except (OSError, ValueError) as exc:
            msg = f"{path}: unreadable tile payload ({exc})"
            raise TileStoreError(msg) from None

    def __contains__(self, key: object) -> bool:
        return key in self._sizes

    def __len__(self) -> int:
        return len(self._sizes)

    @property
    def nbytes(self) -> int:
        return sum(self._sizes.values())


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
