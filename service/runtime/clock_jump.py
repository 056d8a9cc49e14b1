"""Detect a stamp stream jumping back in time (a bag loop, a simulator restart).

Sensor and transform stamps normally only grow; out-of-order arrival within
a short window is normal (different links, different queues). A stamp older
than the newest one seen by more than ``threshold_s`` is a *jump back*: the
source's clock was reset, as when ``ros2 bag play --loop`` wraps or a
simulator restarts. Code that keeps state by stamp (the pose buffer, the
camera pairing, the grid stamp) must then drop that state, or every new
message looks hopelessly old and is discarded for ever. tf2 does the same
("Detected jump back in time. Clearing TF buffer.").

:class:`ClockJumpDetector` is plain data plus one method; the caller decides
what to reset. No clock of its own: it only compares the stamps it is given.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

__all__ = ["ClockJumpDetector"]

log = logging.getLogger(__name__)


@dataclass(slots=True)
class ClockJumpDetector:
    """Watches one stream of stamps (integer nanoseconds) for jumps back in time.

    Args:
        threshold_s: a stamp this many seconds older than the newest seen is a
            jump back, s (> 0). Smaller steps back are out-of-order arrivals.
        name: what the stream is, for the log line.

    Attributes:
        newest_ns: the newest stamp since the last jump (None before the first).
        jumps: jumps back detected so far.
    """

    threshold_s: float = 1.0
    name: str = "stamps"
    newest_ns: int | None = None
    jumps: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.threshold_s) and self.threshold_s > 0):
            msg = f"ClockJumpDetector.threshold_s must be finite and > 0, got {self.threshold_s!r}"
            raise ValueError(msg)

    def observe(self, stamp_ns: int) -> bool:
        """Record ``stamp_ns``; True when it is a jump back (the caller resets its state).

        After a jump the newest stamp *is* ``stamp_ns``: time starts over from there.
        """
        newest = self.newest_ns
        if newest is not None and stamp_ns < newest - int(self.threshold_s * 1e9):
            self.jumps += 1
            self.newest_ns = stamp_ns
            log.warning(
                "%s: jump back in time by %.3f s (%d -> %d ns), clearing state (jump %d)",
                self.name, (newest - stamp_ns) * 1e-9, newest, stamp_ns, self.jumps,
            )  # fmt: skip
            return True
        if newest is None or stamp_ns > newest:
            self.newest_ns = stamp_ns
        return False

    def reset(self) -> None:
        """Forget the newest stamp (the next one is accepted as is); ``jumps`` is kept."""
        self.newest_ns = None
