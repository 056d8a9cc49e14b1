"""The map's outputs: every ``map/*`` grid leaves the service here.

Traversability goes out on every fusion update (it is on the latency path);
slope, friction and confidence follow at their own capped rates. Each layer
group is a :class:`~service.pipelines.streams.GridStream`: the changed window
of every update on ``map/<layer>/window`` and the full grid on ``map/<layer>``
at ``service.full_grid_hz`` (default 1 Hz, cached for late joiners), so an
update costs bytes in proportion to the window, not the map. Changes a rate
cap held back are merged into the next window. The latency of every scan,
from its publication by the robot to the first traversability grid (full or
window) that includes it, is kept for health.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np

from schemas.codec import publish_time
from service.pipelines.context import Runtime, loop_time
from service.pipelines.latency import ScanTrace
from service.pipelines.streams import GridStream, LayerSource
from service.runtime.bus import Bus
from service.runtime.clock_jump import ClockJumpDetector
from service.runtime.put_thread import PutThread
from workers.friction import friction_mu
from workers.grid import Window
from workers.traversability import to_occupancy_int8

__all__ = ["MapPublisher", "friction_layers", "slope_layers", "traversability_layers"]


def _cut(w: Window | None) -> tuple[slice, slice]:
    return (slice(None), slice(None)) if w is None else w.slices


# What each map stream carries, made from the map's layers (TerrainMap.layers) for a
# window (None: the whole grid). Derived layers (int8 occupancy, mu) are computed on
# the window only: an update costs its window, not the map, in CPU as in bytes. One
# definition, so `travmap bench ros2` measures the bytes the service sends.


def traversability_layers(L: Mapping[str, Any]) -> tuple[LayerSource, dict[str, str]]:
    """``map/traversability``: int8 occupancy, the interpolated mask, the assumed-mu mask."""
    return (
        lambda w: {
            "occupancy": to_occupancy_int8(L["trav"][_cut(w)]),
            "interpolated": L["interp"][_cut(w)],
            # Costed from slope with the assumed mu: friction unknown there.
            "assumed": L["assumed"][_cut(w)],
        },
        {"occupancy": "occupancy", "interpolated": "mask", "assumed": "mask"},
    )


def slope_layers(L: Mapping[str, Any]) -> tuple[LayerSource, dict[str, str]]:
    """``map/slope``: alpha (rad), step and roughness (m), float32."""
    return (
        lambda w: {
            "alpha": L["alpha"][_cut(w)],
            "step": L["step"][_cut(w)],
            "roughness": L["rough"][_cut(w)],
        },
        {"alpha": "angle_rad", "step": "meters", "roughness": "meters"},
    )


def friction_layers(L: Mapping[str, Any], mu_max: float) -> tuple[LayerSource, dict[str, str]]:
    """``map/friction``: mu (float32) and the material id."""
    return (
        lambda w: {
            "mu": friction_mu(L["fric_o"][_cut(w)], mu_max).astype(np.float32),
            "material": L["material"][_cut(w)],
        },
        {"mu": "friction_mu", "material": "label"},
    )


class MapPublisher:
    """Publishes the map's layers as full grids and windows (one stream per layer group).

    Everything downstream (monitor, ROS 2 bridge, recorder) subscribes to
    the streams on the bus; nothing hooks in here.
    """

    def __init__(self, rt: Runtime) -> None:
        self.rt = rt
        k = rt.keys
        hz = rt.cfg.service.full_grid_hz
        # Puts off the loop (DROP on a congested link): a stalled monitor must not
        # stall mapping (service/pipelines/streams.py). Only on a real Zenoh bus: the
        # experiments' in-process bus (service/experiment/membus.py) belongs to its
        # virtual-clock loop, and a put from another thread would race it.
        self.put_thread = PutThread("map-puts") if isinstance(rt.bus, Bus) else None
        self.streams: dict[str, GridStream] = {
            key: GridStream(
                rt.bus,
                key,
                full_hz=hz,
                clock=loop_time,
                put_thread=self.put_thread,
                # Submit -> sent of each traversability grid (off the latency path).
                put_timer=(
                    (lambda ms: rt.stages.add("put", ms)) if key == k.map_traversability else None
                ),
            )
            for key in (k.map_traversability, k.map_slope, k.map_friction, k.map_confidence)
        }
        self._last_pub: dict[str, float] = {}
        self._friction_changed = False
        # Cells fused whose friction/confidence publication is still to be decided.
        self._secondary = Window.none()
        #: Stamp (ns) of the newest scan in the map: the grids' stamp.
        self.stamp_ns = 0
        # After a jump back (bag loop) the stamp starts over, rather than freeze at
        # the old time line's newest for ever.
        self._clock = ClockJumpDetector(rt.cfg.service.clock_jump_s, "grid stamp")
        # Publication (or reception) times of scans not yet in a published grid,
        # and the last latencies (ms) from there to publication, for health.
        self._pending_scans: deque[int] = deque(maxlen=1000)
        self.latency_ms: deque[float] = deque(maxlen=500)
        # Stage marks of the scans not yet in a grid (service/pipelines/latency.py).
        self._pending_traces: deque[ScanTrace] = deque(maxlen=1000)

    def scan_arrived(self, sent_ns: int, stamp_ns: int) -> None:
        """A scan changed the map: its latency runs until the next traversability grid."""
        self._pending_scans.append(sent_ns)
        if self._clock.observe(stamp_ns):
            self.rt.stats["clock_jumps"] += 1
            self.stamp_ns = stamp_ns
        else:
            self.stamp_ns = max(self.stamp_ns, stamp_ns)

    def trace_scan(self, trace: ScanTrace) -> None:
        """``trace``'s scan is in the map: its fusion stages end with the next grid."""
        self._pending_traces.append(trace)

    def friction_changed(self) -> None:
        self._friction_changed = True

    def _send(
        self,
        key: str,
        layers: LayerSource,
        kinds: dict[str, str],
        changed: Window,
        attachment: bytes | None = None,
    ) -> None:
        spec = self.rt.map.spec
        assert spec is not None
        self.streams[key].publish(
            spec, layers, kinds, changed, stamp_ns=self.stamp_ns, attachment=attachment
        )

    def _hold(self, key: str, changed: Window) -> None:
        """A rate cap held this update back: its cells go out with the next one."""
        spec = self.rt.map.spec
        if spec is not None:
            self.streams[key].mark(changed, spec)

    def _layers(self, key: str) -> tuple[LayerSource, dict[str, str]]:
        """The layers (made for a window, or whole for None) and kinds of ``key``'s stream."""
        L = self.rt.map.layers
        k = self.rt.keys
        if key == k.map_traversability:
            return traversability_layers(L)
        if key == k.map_slope:
            return slope_layers(L)
        if key == k.map_friction:
            return friction_layers(L, self.rt.map.params.friction.mu_max)
        return lambda w: {"confidence": L["trav_c"][_cut(w)]}, {"confidence": "confidence"}

    def close(self, timeout_s: float = 2.0) -> None:
        """Send what is queued (up to ``timeout_s``), then stop the put thread."""
        if self.put_thread is not None:
            self.put_thread.close(timeout_s)

    def refresh(self) -> None:
        """Send a full grid on every stream that sent windows since its last one.

        Called about once a second (health), so a late joiner's cached full
        grid is never older than that, even when the map stops changing.
        """
        for key in self.streams:
            self.refresh_one(key)

    def refresh_one(self, key: str) -> None:
        """:meth:`refresh` for one stream (health takes the map lock once per stream,
        so a scan waits for one full grid's encoding at most, not four)."""
        spec = self.rt.map.spec
        stream = self.streams[key]
        if spec is None or not stream.windows_since_full:
            return
        layers, kinds = self._layers(key)
        stream.publish_full(spec, layers, kinds, stamp_ns=self.stamp_ns)

    def _due(self, topic: str, hz: float) -> bool:
        """Rate limit per topic: at most ``hz`` publications a second."""
        now = loop_time()
        if now - self._last_pub.get(topic, -1e9) < 1.0 / hz:
            return False
        self._last_pub[topic] = now
        return True

    def slope(self, changed: Window) -> None:
        """The geometry pipeline's output, at LiDAR rate (capped)."""
        if self.rt.map.spec is None:
            return
        key = self.rt.keys.map_slope
        if not self._due("slope", self.rt.cfg.service.slope_publish_hz):
            self._hold(key, changed)
            return
        self._send(key, *self._layers(key), changed)

    def traversability(self, changed: Window, *, locked_ns: int | None = None) -> None:
        """The fusion pipeline's output: traversability every update, the rest capped.

        ``locked_ns``: when fusion took the map lock (wall clock, ns), which
        ends the pending scans' ``fusion_wait`` stage.
        """
        rt = self.rt
        if rt.map.spec is None:
            return
        k = rt.keys
        now_ns = time.time_ns()
        t0 = time.perf_counter()
        trav = k.map_traversability
        self._send(trav, *self._layers(trav), changed, attachment=publish_time(now_ns))
        self.latency_ms.extend((now_ns - r) / 1e6 for r in self._pending_scans)
        self._pending_scans.clear()
        for tr in self._pending_traces:
            tr.mark("fusion_wait", now_ns if locked_ns is None else min(locked_ns, now_ns))
            tr.mark("fusion", now_ns)
            rt.stages.add_trace(tr)
        self._pending_traces.clear()
        # Friction and confidence follow in their own (normal) hold of the lock, so the
        # scan path's hold ends with the traversability grid (see :meth:`secondary`).
        self._secondary = self._secondary.union(changed)
        rt.stages.add("encode", (time.perf_counter() - t0) * 1e3)

    def secondary(self) -> None:
        """Friction and confidence for the cells fused since the last call, each at its
        capped rate (held changes merge into the next window). Holding the map lock,
        after :meth:`traversability`; off the scan path."""
        rt = self.rt
        changed, self._secondary = self._secondary, Window.none()
        if rt.map.spec is None or changed.empty:
            return
        k = rt.keys
        sv = rt.cfg.service
        if self._friction_changed:
            if self._due("friction", sv.friction_publish_hz):
                self._friction_changed = False
                self._send(k.map_friction, *self._layers(k.map_friction), changed)
            else:
                self._hold(k.map_friction, changed)
        if self._due("confidence", sv.confidence_publish_hz):
            self._send(k.map_confidence, *self._layers(k.map_confidence), changed)
        else:
            self._hold(k.map_confidence, changed)

    def latency_gauges(self) -> dict[str, float]:
        """Scan-to-grid p50/p99 (ms), and the same per stage and per map-lock holder
        (``stage_<name>_ms_p50``/``_p99``, service/pipelines/latency.py)."""
        stages = self.rt.stages.gauges()
        if not self.latency_ms:
            return stages
        lat = np.fromiter(self.latency_ms, dtype=np.float64)
        return {
            "scan_to_grid_ms_p50": float(np.percentile(lat, 50)),
            "scan_to_grid_ms_p99": float(np.percentile(lat, 99)),
            **stages,
        }
