"""Snapshots of the map and the friction cache: restored at start, written while it changes.

Every ``store.snapshot_period_s`` while the map changed, and once more on
shutdown, the layers are copied on the event loop (where every writer of the
map runs, so the copy is consistent) and written by a worker thread as one
checksummed file, atomically (:mod:`service.store.snapshot`). After a crash
(even ``kill -9``) the next start restores the last snapshot, cell for cell,
and republishes it. A corrupt, truncated or foreign snapshot is set aside
(renamed ``*.corrupt-<time>``), counted and logged, and the service starts
with an empty map rather than half of one.
"""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path
from typing import Any

import numpy as np

from service.friction_cache import FrictionCache, cache_settings
from service.pipelines.context import Runtime
from service.pipelines.publish import MapPublisher
from service.store.container import set_aside
from service.store.snapshot import SnapshotError, load_snapshot, save_snapshot

__all__ = ["MapPersistence"]

log = logging.getLogger(__name__)


class MapPersistence:
    """Owns ``store.snapshot_path``; reads the whole map, writes none of its layers."""

    def __init__(self, rt: Runtime, publisher: MapPublisher) -> None:
        self.rt = rt
        self.publisher = publisher
        path = rt.cfg.store.snapshot_path
        self.path = Path(path) if path else None
        self._saved_at: tuple[int, int] = (-1, -1)

    def _version(self) -> tuple[int, int]:
        """Changes only when a pipeline changed the map (scans, fused frames)."""
        s = self.rt.stats
        return (s["scans"], s["frames_segmented"])

    def restore(self) -> bool:
        """Load the snapshot, if any, into the (empty) map; True when one was restored."""
        rt = self.rt
        if self.path is None or not self.path.exists():
            return False
        try:
            snap = load_snapshot(self.path)
            window = rt.map.restore(snap.spec, snap.layers, scans=snap.scans)
        except (SnapshotError, ValueError) as exc:
            rt.stats["snapshots_set_aside"] += 1
            try:
                aside = set_aside(self.path)
            except OSError as err:
                log.error(
                    "snapshot %s is unusable (%s) and cannot be set aside: %s", self.path, exc, err
                )
            else:
                log.warning("snapshot set aside as %s, starting empty: %s", aside.name, exc)
            return False
        if snap.cache and len(rt.cache) == 0:
            try:
                restored = FrictionCache.from_dict(
                    snap.cache, now_s=rt.clock(), **cache_settings(rt.cfg)
                )
            except ValueError as exc:
                log.warning("snapshot's friction cache ignored: %s", exc)
            else:
                rt.cache = restored
        rt.stats["snapshots_restored"] += 1
        self.publisher.stamp_ns = max(self.publisher.stamp_ns, snap.stamp_ns)
        self.publisher.slope(window)
        rt.fusion_wake.set()
        self._saved_at = self._version()
        h, w = snap.spec.shape
        known = int(np.isfinite(snap.layers["alpha"]).sum()) if "alpha" in snap.layers else 0
        log.info("restored %s: %dx%d cells, %d with a slope", self.path, h, w, known)
        return True

    async def save(self) -> bool:
        """Snapshot now if the map changed since the last one; True when written."""
        rt = self.rt
        if self.path is None or rt.map.spec is None or self._version() == self._saved_at:
            return False
        version = self._version()

        def copy() -> tuple[Any, dict[str, Any]]:  # under the map lock: consistent
            # A scan fused since the last traversability update would restore to other
            # costs (the restore recomputes them): bring them up to date first.
            rt.map.settle()
            return rt.map.spec, {k: v.copy() for k, v in rt.map.layers.items()}

        spec, layers = await rt.in_map(copy, who="snapshot")
        cache = rt.cache.to_dict() if len(rt.cache) else None
        try:
            n = await asyncio.to_thread(
                save_snapshot, self.path, spec=spec, layers=layers, cache=cache,
                stamp_ns=self.publisher.stamp_ns, scans=rt.map.scans,
            )  # fmt: skip
        except OSError as exc:
            rt.stats["snapshot_failures"] += 1
            rt.warn.warning("snapshot", type(exc).__name__, f"could not write {self.path}: {exc}")
            return False
        self._saved_at = version
        rt.stats["snapshots"] += 1
        log.debug("snapshot %s: %d bytes", self.path, n)
        return True

    async def run(self) -> None:
        while True:
            await asyncio.sleep(self.rt.cfg.store.snapshot_period_s)
            await self.save()
