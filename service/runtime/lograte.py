"""Logs that stay readable under a flood: one line per key and reason per period, with a count.

A publisher gone wrong can send hundreds of bad messages a second; a warning
for each buries everything else in the log (and costs the loop time). The
first occurrence of a (key, reason) pair is logged at once; repeats within
``period_s`` are only counted, and the next line says how many there were.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["RateLimitedLog"]


@dataclass
class _Entry:
    last_s: float
    suppressed: int = 0
    detail: str = ""


class RateLimitedLog:
    """Warnings keyed by (key, reason), at most one line per pair every ``period_s``."""

    def __init__(
        self,
        logger: logging.Logger,
        *,
        period_s: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
        max_pairs: int = 1024,
    ) -> None:
        if period_s < 0:
            msg = f"period_s must be >= 0, got {period_s}"
            raise ValueError(msg)
        self.log = logger
        self.period_s = period_s
        self.clock = clock
        self.max_pairs = max_pairs
        self._seen: dict[tuple[str, str], _Entry] = {}

    def warning(self, key: str, reason: str, detail: str) -> bool:
        """Log ``detail`` about ``key`` unless the pair was logged within the period.

        Returns whether a line was written.
        """
        now = self.clock()
        pair = (key, reason)
        entry = self._seen.get(pair)
        if entry is not None and now - entry.last_s < self.period_s:
            entry.suppressed += 1
            entry.detail = detail
            return False
        more = ""
        if entry is not None and entry.suppressed:
            more = f" ({entry.suppressed} more like it in the last {now - entry.last_s:.1f} s)"
        if entry is None and len(self._seen) >= self.max_pairs:
            # Keys chosen by a hostile publisher must not grow this without bound.
            self._seen.pop(next(iter(self._seen)))
        self._seen[pair] = _Entry(last_s=now)
        self.log.warning("%s: %s%s", key, detail, more)
        return True

    def flush(self) -> int:
        """Write the pending counts of pairs whose period ended; returns the lines written."""
        now = self.clock()
        lines = 0
        for (key, _reason), e in self._seen.items():
            if e.suppressed and now - e.last_s >= self.period_s:
                self.log.warning(
                    "%s: %s (%d more like it in the last %.1f s)",
                    key, e.detail, e.suppressed, now - e.last_s,
                )  # fmt: skip
                e.suppressed, e.last_s = 0, now
                lines += 1
        return lines
