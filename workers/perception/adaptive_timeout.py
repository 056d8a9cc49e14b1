"""A request timeout that follows an endpoint's observed latency, up to a ceiling.

A fixed timeout is wrong for a self-hosted model: on a busy GPU a VLM takes
20-30 s, so a 20 s client timeout fails every request for ever (each retry
waits the same 20 s). Here the timeout is

    timeout = clamp(factor * p90(recent latencies), floor_s, ceiling_s)

and, after an attempt timed out at T (the latency was *at least* T), the
next attempts wait at least ``factor * T`` (capped at ``ceiling_s``) until
an answer arrives. So a slow endpoint is waited for, up to the configured
ceiling, and a fast one gets a tight timeout again once it answers quickly.

Plain state, no clock, no I/O: the caller reports what it measured.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

__all__ = ["AdaptiveTimeout"]


@dataclass(slots=True)
class AdaptiveTimeout:
    """Per-attempt timeout from recent latencies, seconds throughout.

    Args:
        initial_s: the timeout before anything was observed.
        floor_s, ceiling_s: bounds of the timeout (``floor_s <= ceiling_s``).
        factor: timeout = ``factor`` x p90 of the recent latencies (>= 1).
        window: latencies remembered (most recent).
    """

    initial_s: float = 20.0
    floor_s: float = 5.0
    ceiling_s: float = 120.0
    factor: float = 2.0
    window: int = 20
    _latencies: deque[float] = field(default_factory=deque)
    _after_timeout_s: float = 0.0

    def __post_init__(self) -> None:
        ok = all(math.isfinite(v) for v in (self.initial_s, self.floor_s, self.ceiling_s))
        if not (ok and 0 < self.floor_s <= self.ceiling_s and self.initial_s > 0):
            msg = (
                "AdaptiveTimeout needs 0 < floor_s <= ceiling_s and initial_s > 0 (finite), got "
                f"floor_s={self.floor_s!r}, ceiling_s={self.ceiling_s!r}, "
                f"initial_s={self.initial_s!r}"
            )
            raise ValueError(msg)
        if not (math.isfinite(self.factor) and self.factor >= 1) or self.window < 1:
            msg = (
                "AdaptiveTimeout needs factor >= 1 and window >= 1, got "
                f"{self.factor!r}, {self.window!r}"
            )
            raise ValueError(msg)
        self._latencies = deque(maxlen=self.window)

    def _clamp(self, t: float) -> float:
        return min(max(t, self.floor_s), self.ceiling_s)

    def p90_s(self) -> float | None:
        """The 90th percentile (nearest rank) of the recent latencies; None before any."""
        if not self._latencies:
            return None
        ordered = sorted(self._latencies)
        return ordered[max(0, math.ceil(0.9 * len(ordered)) - 1)]

    def current_s(self) -> float:
        """The timeout for the next attempt, s."""
        p90 = self.p90_s()
        base = self.initial_s if p90 is None else self.factor * p90
        return self._clamp(max(base, self._after_timeout_s))

    def observe(self, latency_s: float) -> None:
        """An attempt answered after ``latency_s`` (any HTTP status: the endpoint answered)."""
        if math.isfinite(latency_s) and latency_s >= 0:
            self._latencies.append(latency_s)
            self._after_timeout_s = 0.0

    def timed_out(self, waited_s: float) -> None:
        """An attempt got no answer in ``waited_s``: the latency is at least that."""
        if math.isfinite(waited_s) and waited_s > 0:
            self._latencies.append(waited_s)
            self._after_timeout_s = min(self.ceiling_s, self.factor * waited_s)
