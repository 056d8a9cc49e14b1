"""Map snapshots: every layer of the map and the friction cache, in one checksummed file.

A snapshot is what a restarted service needs to go on where it stopped: the
grid (:class:`schemas.grid.GridSpec`), every layer of the
:class:`workers.terrain_map.TerrainMap` (raw moments included, so later scans
keep accumulating exactly), and the friction cache. It is one file in the
container of :mod:`service.store.container` (magic ``TRAVSNAP``), so it is
replaced atomically and a corrupt or truncated one is detected whole.

Payload: an uncompressed ``.npz`` (no pickle) holding ``layer/<name>`` for
each layer and ``meta``, the UTF-8 JSON of ``{"spec", "cache", "stamp_ns",
"saved_unix_s", "scans"}``.
"""

from __future__ import annotations

import io
import json
import time
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec
from service.store.container import ContainerError, read_checksummed, write_checksummed

__all__ = ["MAGIC", "VERSION", "Snapshot", "SnapshotError", "load_snapshot", "save_snapshot"]

MAGIC: Final = b"TRAVSNAP"
VERSION: Final = 1


class SnapshotError(ContainerError):
    """A snapshot file is unreadable, corrupt, of another version, or inconsistent."""


@dataclass(frozen=True)
class Snapshot:
    """What a snapshot holds. ``layers``: name -> array over ``spec`` (H, W, *channels)."""

    spec: GridSpec
    layers: dict[str, npt.NDArray[Any]]
    cache: dict[str, Any] | None
    stamp_ns: int
    saved_unix_s: float
    scans: int


def save_snapshot(
    path: str | Path,
    *,
    spec: GridSpec,
    layers: Mapping[str, npt.NDArray[Any]],
    cache: dict[str, Any] | None,
    stamp_ns: int,
    scans: int = 0,
) -> int:
    """Write a snapshot atomically (write, fsync, rename, fsync the folder); returns bytes."""
    meta = {
        "spec": spec.to_dict(),
        "cache": cache,
        "stamp_ns": int(stamp_ns),
        "saved_unix_s": time.time(),
        "scans": int(scans),
    }
    buf = io.BytesIO()
    arrays = {f"layer/{k}": np.ascontiguousarray(v) for k, v in layers.items()}
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    np.savez(buf, **arrays)  # type: ignore[arg-type]  # numpy stubs type **kwds as allow_pickle
    return write_checksummed(Path(path), magic=MAGIC, version=VERSION, payload=buf.getvalue())


def load_snapshot(path: str | Path) -> Snapshot:
    """Read and check a snapshot; raises :class:`SnapshotError` naming the file and the fault."""
    p = Path(path)
    try:
        payload = read_checksummed(p, magic=MAGIC, version=VERSION)
    except ContainerError as exc:
        raise SnapshotError(str(exc)) from None
    try:
        with np.load(io.BytesIO(payload), allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files}
        meta = json.loads(arrays.pop("meta").tobytes())
        spec = GridSpec.from_dict(meta["spec"])
        layers = {k.removeprefix("layer/"): v for k, v in arrays.items()}
        for name, a in layers.items():
            if a.shape[:2] != spec.shape:
                msg = f"{p}: layer {name!r} is {a.shape[:2]}, the grid is {spec.shape}"
                raise SnapshotError(msg)
        cache = meta.get("cache")
        return Snapshot(
            spec=spec,
            layers=layers,
            cache=cache if isinstance(cache, dict) else None,
            stamp_ns=int(meta["stamp_ns"]),
            saved_unix_s=float(meta["saved_unix_s"]),
            scans=int(meta.get("scans", 0)),
        )
    except SnapshotError:
        raise
    except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile) as exc:
        msg = f"{p}: unreadable snapshot payload ({type(exc).__name__}: {exc})"
        raise SnapshotError(msg) from None
