"""Where a scan's latency goes: per-stage timestamps, kept as rolling p50/p99 for health.

A :class:`ScanTrace` follows one LiDAR scan from its publication by the robot
to the traversability grid that includes it. Each stage ends with a
wall-clock mark (``time.time_ns()``, the clock of the robot's publish-time
attachment and of the grid's), so the stages are contiguous and their sum is
the scan-to-grid latency exactly:

=============  ==============================================================
``transport``  robot's put -> the bus callback here (Zenoh, loopback or link)
``queue``      bus callback -> the geometry task takes it (subscription queue)
``decode``     message decode and size checks
``pose``       waiting for the scan stamp's transform (``Runtime.wait_pose``)
``lock_wait``  handing to a scan-path thread and waiting for the map lock
``filter``     dropping non-finite points (numpy, in that thread)
``geometry``   the geometry kernel (``TerrainMap.integrate_scan``), lock held
``handoff``    worker thread -> back on the event loop (0 when fusion runs in
               the scan's own hold, the default: no fusion rate cap)
``fusion_wait`` fusion task woken, thread, and the map lock again (0 likewise)
``fusion``     ``take_dirty`` + ``update_traversability``, lock held, to the
               grid's publish-time stamp
=============  ==============================================================

Off the path (after the grid's publish time, so not in the latency) but on
the lock: ``encode`` (the traversability window or full grid and the other
layers due, under the lock) and ``put`` (submit to the put thread -> sent).

:class:`StageStats` keeps the last ``n`` durations (ms) of every stage and
of every map-lock holder (``lock_hold_<who>``), and reports them as gauges
``stage_<name>_ms_p50`` / ``_p99`` (``service/pipelines/health.py``).
"""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np

__all__ = ["OFF_PATH", "STAGES", "ScanTrace", "StageStats"]

#: The stages of a scan's latency, in order (see the module docstring).
STAGES: tuple[str, ...] = (
    "transport",
    "queue",
    "decode",
    "pose",
    "lock_wait",
    "filter",
    "geometry",
    "handoff",
    "fusion_wait",
    "fusion",
)
#: Timed per grid, after its publish time: not part of the latency.
OFF_PATH: tuple[str, ...] = ("encode", "put")


class ScanTrace:
    """Wall-clock marks (ns) of one scan: ``sent_ns`` then the end of each stage."""

    __slots__ = ("marks", "sent_ns")

    def __init__(self, sent_ns: int) -> None:
        self.sent_ns = sent_ns
        self.marks: list[tuple[str, int]] = []

    def mark(self, stage: str, t_ns: int | None = None) -> int:
        """``stage`` ended at ``t_ns`` (now if None); returns the mark."""
        t = time.time_ns() if t_ns is None else t_ns
        self.marks.append((stage, t))
        return t

    def durations_ms(self) -> dict[str, float]:
        """Each stage's duration, ms (a stage marked twice: the sum)."""
        out: dict[str, float] = {}
        prev = self.sent_ns
        for stage, t in self.marks:
            out[stage] = out.get(stage, 0.0) + (t - prev) / 1e6
            prev = t
        return out

    def total_ms(self) -> float:
        """``sent_ns`` to the last mark, ms: the sum of the stages."""
        return (self.marks[-1][1] - self.sent_ns) / 1e6 if self.marks else 0.0


class StageStats:
    """Rolling durations (ms) per stage name; thread-safe (the put thread records too)."""

    def __init__(self, n: int = 500) -> None:
        self._n = n
        self._d: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def add(self, stage: str, ms: float) -> None:
        with self._lock:
            d = self._d.get(stage)
            if d is None:
                d = self._d[stage] = deque(maxlen=self._n)
            d.append(ms)

    def add_trace(self, trace: ScanTrace) -> None:
        for stage, ms in trace.durations_ms().items():
            self.add(stage, ms)
        self.add("total", trace.total_ms())

    def gauges(self) -> dict[str, float]:
        """``stage_<name>_ms_p50`` and ``_p99`` for every stage seen."""
        with self._lock:
            snap = {k: np.fromiter(v, dtype=np.float64) for k, v in self._d.items() if v}
        out: dict[str, float] = {}
        for name, a in snap.items():
            out[f"stage_{name}_ms_p50"] = float(np.percentile(a, 50))
            out[f"stage_{name}_ms_p99"] = float(np.percentile(a, 99))
        return out
