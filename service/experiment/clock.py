"""A virtual clock for asyncio: the same coroutines, simulated time, no waiting.

:class:`VirtualClockLoop` is asyncio's own selector event loop with two
changes, the pattern of the ``looptime`` pytest plugin:

* ``loop.time()`` returns a virtual time in seconds (it starts at ``start``);
  every ``asyncio.sleep``, ``call_later``, ``wait_for`` and
  ``asyncio.timeout`` reads it, because asyncio schedules all timers on
  ``loop.time()``.
* When every task is idle (nothing ready to run, no I/O ready), the loop
  does not block in ``select`` until the next timer: it jumps the virtual
  clock to that timer at once.

So code between two awaits costs no virtual time at all (compute is free),
and a coroutine that sleeps 4.2 s wakes exactly 4.2 virtual seconds later,
after everything scheduled before it. Order is preserved: asyncio runs
timers in deadline order and ready callbacks first-in first-out, as in real
time; only the idle gaps are skipped.

Two rules for code on this loop:

* Durations must come from ``loop.time()`` (or a clock built on it), not
  ``time.monotonic()``: wall time barely moves during a virtual run.
* No threads: ``run_in_executor`` (and so ``asyncio.to_thread``) runs the
  function inline and returns a finished future, so a thread's work also
  takes no virtual time and cannot race the clock.

If every task waits and no timer is scheduled, nothing can ever happen:
the loop waits ``deadlock_s`` of wall time for real I/O and then raises
:class:`VirtualDeadlockError` instead of hanging.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextvars
import selectors
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

__all__ = ["VirtualClockLoop", "VirtualDeadlockError", "run_virtual"]

_T = TypeVar("_T")


class VirtualDeadlockError(RuntimeError):
    """Every task waits, no timer is scheduled and no I/O arrived: the run is stuck."""


class _JumpingSelector(selectors.BaseSelector):
    """Wraps a real selector: polls without blocking and jumps the clock instead."""

    def __init__(self, inner: selectors.BaseSelector, loop: VirtualClockLoop) -> None:
        self._inner = inner
        self._loop = loop

    def register(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        return self._inner.register(fileobj, events, data)

    def unregister(self, fileobj: Any) -> selectors.SelectorKey:
        return self._inner.unregister(fileobj)

    def modify(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        return self._inner.modify(fileobj, events, data)

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        ready = self._inner.select(0)
        if ready or timeout == 0:
            return ready
        if timeout is None:
            # Nothing scheduled: only real I/O (a thread's call_soon_threadsafe)
            # could still wake the loop.
            ready = self._inner.select(self._loop.deadlock_s)
            if not ready:
                msg = (
                    "virtual clock: every task is waiting, no timer is scheduled and no I/O "
                    f"arrived in {self._loop.deadlock_s:g} s (a deadlock)"
                )
                raise VirtualDeadlockError(msg)
            return ready
        self._loop.advance(timeout)
        return []

    def close(self) -> None:
        self._inner.close()

    def get_key(self, fileobj: Any) -> selectors.SelectorKey:
        return self._inner.get_key(fileobj)

    def get_map(self) -> Any:
        return self._inner.get_map()


class VirtualClockLoop(asyncio.SelectorEventLoop):
    """An asyncio event loop whose ``time()`` is virtual and jumps over idle gaps.

    Args:
        start: virtual time at creation, seconds.
        deadlock_s: wall seconds to wait for real I/O when nothing is scheduled
            before raising :class:`VirtualDeadlockError`.
    """

    def __init__(self, *, start: float = 0.0, deadlock_s: float = 10.0) -> None:
        self._virtual_now = float(start)
        self.deadlock_s = float(deadlock_s)
        self.jumps = 0
        """How many idle gaps were skipped."""
        super().__init__(_JumpingSelector(selectors.DefaultSelector(), self))

    def time(self) -> float:
        """Virtual seconds (asyncio's timers all read this)."""
        return self._virtual_now

    def advance(self, seconds: float) -> None:
        """Move the virtual clock forward (the selector calls it when idle)."""
        if seconds > 0:
            self._virtual_now += seconds
            self.jumps += 1

    def run_in_executor(  # type: ignore[override]
        self, executor: Any, func: Callable[..., _T], *args: Any
    ) -> asyncio.Future[_T]:
        """Run ``func`` inline: a thread's work takes no virtual time and cannot race it."""
        fut: asyncio.Future[_T] = self.create_future()
        try:
            fut.set_result(contextvars.copy_context().run(func, *args))
        except (concurrent.futures.CancelledError, asyncio.CancelledError):
            fut.cancel()
        except Exception as exc:
            fut.set_exception(exc)
        return fut


def run_virtual(
    coro: Coroutine[Any, Any, _T], *, start: float = 0.0, deadlock_s: float = 10.0
) -> _T:
    """``asyncio.run`` on a fresh :class:`VirtualClockLoop`; returns the coroutine's result."""
    loop = VirtualClockLoop(start=start, deadlock_s=deadlock_s)
    with asyncio.Runner(loop_factory=lambda: loop) as runner:
        return runner.run(coro)
