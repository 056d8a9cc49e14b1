"""The map's outputs: every ``map/*`` grid leaves the service here.

Traversability goes out on every fusion update (it is on the latency path);
slope, friction and confidence follow at their own capped rates. Each grid
carries the window that changed since the previous one. The latency of
every scan, from its publication by the robot to the first traversability
grid that includes it, is kept for health.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any

import numpy as np

from schemas.codec import encode, publish_time
from schemas.messages import GridMap
from service.clock_jump import ClockJumpDetector
from service.pipelines.context import Runtime, loop_time
from workers.grid import Window
from workers.traversability import to_occupancy_int8

__all__ = ["MapPublisher"]


class MapPublisher:
    """Publishes the map's layers as :class:`schemas.messages.GridMap`."""

    def __init__(self, rt: Runtime) -> None:
        self.rt = rt
        k = rt.keys
        self._pubs: dict[str, Any] = {
            key: rt.bus.publisher(key, congestion="block")
            for key in (k.map_traversability, k.map_slope, k.map_friction, k.map_confidence)
        }
        self._seq = 0
        self._last_pub: dict[str, float] = {}
        self._friction_changed = False
        #: Stamp (ns) of the newest scan in the map: the grids' stamp.
        self.stamp_ns = 0
        # After a jump back (bag loop) the stamp starts over, rather than freeze at
        # the old time line's newest for ever.
        self._clock = ClockJumpDetector(rt.cfg.service.clock_jump_s, "grid stamp")
        # Publication (or reception) times of scans not yet in a published grid,
        # and the last latencies (ms) from there to publication, for health.
        self._pending_scans: deque[int] = deque(maxlen=1000)
        self.latency_ms: deque[float] = deque(maxlen=500)

    def scan_arrived(self, sent_ns: int, stamp_ns: int) -> None:
        """A scan changed the map: its latency runs until the next traversability grid."""
        self._pending_scans.append(sent_ns)
        if self._clock.observe(stamp_ns):
            self.rt.stats["clock_jumps"] += 1
            self.stamp_ns = stamp_ns
        else:
            self.stamp_ns = max(self.stamp_ns, stamp_ns)

    def friction_changed(self) -> None:
        self._friction_changed = True

    def _grid(self, layers: dict[str, Any], kinds: dict[str, str], changed: Window) -> bytes:
        spec = self.rt.map.spec
        assert spec is not None
        self._seq += 1
        return encode(
            GridMap(
                stamp_ns=self.stamp_ns, spec=spec, layers=layers, kinds=kinds,
                seq=self._seq, window=(changed.i0, changed.i1, changed.j0, changed.j1),
            )
        )  # fmt: skip

    def _due(self, topic: str, hz: float) -> bool:
        """Rate limit per topic: at most ``hz`` publications a second."""
        now = loop_time()
        if now - self._last_pub.get(topic, -1e9) < 1.0 / hz:
            return False
        self._last_pub[topic] = now
        return True

    def slope(self, changed: Window) -> None:
        """The geometry pipeline's output, at LiDAR rate (capped)."""
        if self.rt.map.spec is None or not self._due("slope", self.rt.cfg.service.slope_publish_hz):
            return
        L = self.rt.map.layers
        self._pubs[self.rt.keys.map_slope].put(
            self._grid(
                {"alpha": L["alpha"], "step": L["step"], "roughness": L["rough"]},
                {"alpha": "angle_rad", "step": "meters", "roughness": "meters"},
                changed,
            )
        )

    def traversability(self, changed: Window) -> None:
        """The fusion pipeline's output: traversability every update, the rest capped."""
        rt = self.rt
        if rt.map.spec is None:
            return
        L = rt.map.layers
        k = rt.keys
        sv = rt.cfg.service
        grid = self._grid(
            {
                "occupancy": to_occupancy_int8(L["trav"]),
                "interpolated": L["interp"],
                # Costed from slope with the assumed mu: friction unknown there.
                "assumed": L["assumed"],
            },
            {"occupancy": "occupancy", "interpolated": "mask", "assumed": "mask"},
            changed,
        )
        now_ns = time.time_ns()
        self._pubs[k.map_traversability].put(grid, attachment=publish_time(now_ns))
        self.latency_ms.extend((now_ns - r) / 1e6 for r in self._pending_scans)
        self._pending_scans.clear()
        if self._friction_changed and self._due("friction", sv.friction_publish_hz):
            self._friction_changed = False
            self._pubs[k.map_friction].put(
                self._grid(
                    {"mu": rt.map.mu_layer(), "material": L["material"]},
                    {"mu": "friction_mu", "material": "label"},
                    changed,
                )
            )
        if self._due("confidence", sv.confidence_publish_hz):
            self._pubs[k.map_confidence].put(
                self._grid({"confidence": L["trav_c"]}, {"confidence": "confidence"}, changed)
            )

    def latency_gauges(self) -> dict[str, float]:
        if not self.latency_ms:
            return {}
        lat = np.fromiter(self.latency_ms, dtype=np.float64)
        return {
            "scan_to_grid_ms_p50": float(np.percentile(lat, 50)),
            "scan_to_grid_ms_p99": float(np.percentile(lat, 99)),
        }
