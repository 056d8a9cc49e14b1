"""Puts off the event loop: one thread sends, in order, keeping the last N per topic.

A Zenoh put can wait on a congested link: with ``CongestionControl.BLOCK``
until the link's queue has room (on a stalled subscriber, measured 5.0 s on
loopback: Zenoh's ``block.wait_before_close``, after which it closes that
link), with ``DROP`` up to its drop timeouts (measured up to 17 ms for a
480 kB payload). Done from the asyncio loop, that wait stalls every pipeline
of the service. :class:`PutThread` takes the put from the loop at once
(:meth:`submit` never blocks) and runs it on its own thread, first in first
out, so the order of messages across topics is kept (a full grid before the
updates that follow it).

While a put waits, later ones queue; each topic keeps at most ``depth``
waiting (ROS 2's KEEP_LAST): a newer message pushes the oldest waiting one of
its topic out, counted in ``dropped``. That is where the loss happens and is
counted; what Zenoh itself drops under DROP is seen by a subscriber as a gap
in the rmw_zenoh attachment's sequence numbers.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter, deque
from collections.abc import Callable

__all__ = ["PutThread"]

log = logging.getLogger(__name__)


class PutThread:
    """See the module docstring. Counters: ``submitted``, ``sent``, ``dropped``, ``failed``."""

    def __init__(self, name: str = "put-thread") -> None:
        self._queue: deque[tuple[str, Callable[[], object]]] = deque()
        self._waiting: Counter[str] = Counter()
        self._cv = threading.Condition()
        self._closing = False
        self._busy = False
        self.stats: Counter[str] = Counter()
        self._warned: set[str] = set()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, topic: str, put: Callable[[], object], *, depth: int = 1) -> None:
        """Queue ``put`` (a call that publishes on ``topic``); keeps ``depth`` >= 1 waiting."""
        if depth < 1:
            msg = f"depth must be >= 1, got {depth}"
            raise ValueError(msg)
        with self._cv:
            if self._closing:
                self.stats["dropped"] += 1
                return
            if self._waiting[topic] >= depth:
                for i, (t, _) in enumerate(self._queue):
                    if t == topic:
                        del self._queue[i]
                        self._waiting[topic] -= 1
                        self.stats["dropped"] += 1
                        break
            self._queue.append((topic, put))
            self._waiting[topic] += 1
            self.stats["submitted"] += 1
            self._cv.notify()

    def waiting(self) -> int:
        """Puts queued and not yet started."""
        with self._cv:
            return len(self._queue)

    def idle(self) -> bool:
        """Nothing queued and no put running."""
        with self._cv:
            return not self._queue and not self._busy

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._closing:
                    self._cv.wait()
                if not self._queue:
                    return
                topic, put = self._queue.popleft()
                self._waiting[topic] -= 1
                self._busy = True
            try:
                put()
                self.stats["sent"] += 1
            except Exception as exc:  # a put that fails must not end the thread
                self.stats["failed"] += 1
                if topic not in self._warned:
                    self._warned.add(topic)
                    log.warning("put on %s failed: %s", topic, exc)
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop taking puts; wait up to ``timeout_s`` for the queue to drain, then drop the rest.

        The put in flight is not interrupted (the publisher's own lock makes
        its close wait for it).
        """
        with self._cv:
            self._closing = True
            self._cv.notify_all()
            drained = self._cv.wait_for(lambda: not self._queue and not self._busy, timeout_s)
            if not drained:
                self.stats["dropped"] += len(self._queue)
                self._queue.clear()
                self._waiting.clear()
        self._thread.join(timeout=timeout_s)
