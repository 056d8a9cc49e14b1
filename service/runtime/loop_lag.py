"""Event-loop lag: how late the asyncio loop runs a callback it was asked to run now.

A kernel that runs on the event loop (or holds the GIL in a worker thread)
delays every query reply, publication and pose lookup queued behind it. The
monitor measures that delay the way a user feels it: every ``interval_s`` it
sleeps and records how much later than asked it woke up (ms). ``snapshot()``
gives p50/p99/max over the last ``window`` samples, for health.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import deque
from dataclasses import dataclass

__all__ = ["LagStats", "LoopLagMonitor"]


@dataclass(frozen=True, slots=True)
class LagStats:
    """Event-loop lag over the recent samples, ms (NaN-free: 0 with no samples)."""

    samples: int
    p50_ms: float
    p99_ms: float
    max_ms: float


def _quantile(sorted_ms: list[float], q: float) -> float:
    if not sorted_ms:
        return 0.0
    k = min(len(sorted_ms) - 1, max(0, round(q * (len(sorted_ms) - 1))))
    return sorted_ms[k]


class LoopLagMonitor:
    """Samples the running loop's lag every ``interval_s`` (s); keeps ``window`` samples."""

    def __init__(self, interval_s: float = 0.01, window: int = 3000) -> None:
        if not interval_s > 0:
            msg = f"interval_s must be > 0 s, got {interval_s!r}"
            raise ValueError(msg)
        if window < 1:
            msg = f"window must be >= 1 sample, got {window!r}"
            raise ValueError(msg)
        self.interval_s = interval_s
        self._lags: deque[float] = deque(maxlen=window)
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        """Start sampling on the running loop (idempotent)."""
        if self._task is None or self._task.done():
            self._task = asyncio.get_running_loop().create_task(self._run(), name="loop-lag")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    def reset(self) -> None:
        self._lags.clear()

    async def _run(self) -> None:
        while True:
            t0 = time.perf_counter()
            await asyncio.sleep(self.interval_s)
            late = time.perf_counter() - t0 - self.interval_s
            self._lags.append(max(0.0, late) * 1e3)

    def snapshot(self) -> LagStats:
        s = sorted(self._lags)
        return LagStats(
            samples=len(s),
            p50_ms=_quantile(s, 0.5),
            p99_ms=_quantile(s, 0.99),
            max_ms=s[-1] if s else 0.0,
        )

    def gauges(self) -> dict[str, float]:
        """For a health message: ``loop_lag_p50_ms``, ``loop_lag_p99_ms``, ``loop_lag_max_ms``."""
        st = self.snapshot()
        return {
            "loop_lag_p50_ms": st.p50_ms,
            "loop_lag_p99_ms": st.p99_ms,
            "loop_lag_max_ms": st.max_ms,
        }
