"""What every benchmark shares: one thread, a median timer, the JSON last line.

Benchmarks print a human-readable table, then, as the **last line of
stdout**, one JSON object with their numbers (scripts read that line).
Timings are wall-clock medians over repeats, warm-up runs excluded (numba
compiles on first call), on one thread.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TextIO

__all__ = [
    "add_cpu_time",
    "bench_clock",
    "jsonable",
    "median_ms",
    "print_json_last",
    "single_thread",
    "table",
]

_THREAD_VARS = (
    "NUMBA_NUM_THREADS",
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
)


def single_thread() -> None:
    """Ask numba, OpenMP (Open3D) and BLAS for one thread.

    Only libraries loaded after this call are bound by it, so call it before
    importing them; variables the user set are left alone.
    """
    for var in _THREAD_VARS:
        os.environ.setdefault(var, "1")


def add_cpu_time(parser: argparse.ArgumentParser) -> None:
    """The ``--cpu-time`` option: time the thread's CPU, not the wall (see :func:`bench_clock`)."""
    parser.add_argument(
        "--cpu-time",
        action="store_true",
        help="time this thread's CPU time, not wall time (the honest number on a shared machine)",
    )


def bench_clock(args: argparse.Namespace) -> tuple[Callable[[], int], str]:
    """The clock (ns) ``--cpu-time`` chose, and its name for the JSON's ``clock``."""
    if args.cpu_time:
        return time.thread_time_ns, "thread CPU time"
    return time.perf_counter_ns, "wall"


def median_ms(
    fn: Callable[[], object],
    *,
    repeat: int,
    warmup: int = 1,
    setup: Callable[[], object] | None = None,
    clock: Callable[[], int] = time.perf_counter_ns,
) -> float:
    """Median time of ``fn()``, ms, over ``repeat`` runs after ``warmup`` runs.

    ``clock`` (ns) is wall time by default; ``time.thread_time_ns`` gives this
    thread's CPU time (the work alone, without the time other processes held
    the core: the honest number on a shared machine).

    ``setup()`` (untimed) runs before every run, warm-ups included: it resets
    state so that each run does the same work.
    """
    if repeat < 1 or warmup < 0:
        msg = f"repeat must be >= 1 and warmup >= 0, got repeat={repeat}, warmup={warmup}"
        raise ValueError(msg)
    for _ in range(warmup):
        if setup is not None:
            setup()
        fn()
    times: list[int] = []
    for _ in range(repeat):
        if setup is not None:
            setup()
        t0 = clock()
        fn()
        times.append(clock() - t0)
    times.sort()
    mid = len(times) // 2
    med = times[mid] if len(times) % 2 else (times[mid - 1] + times[mid]) / 2
    return med / 1e6


def jsonable(value: Any) -> Any:
    """``value`` with non-finite floats as None (JSON has no NaN) and tuples as lists."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    return value


def print_json_last(result: Mapping[str, Any], *, file: TextIO | None = None) -> None:
    """Print ``result`` as one JSON line; it must be the last thing on stdout."""
    out = file if file is not None else sys.stdout
    out.write(json.dumps(jsonable(result), allow_nan=False) + "\n")
    out.flush()


def table(rows: Sequence[tuple[str, ...]], *, header: tuple[str, ...] | None = None) -> str:
    """Left-aligned text columns (first column) and right-aligned numbers."""
    allrows = [header, *rows] if header is not None else list(rows)
    widths = [max(len(r[k]) for r in allrows) for k in range(len(allrows[0]))]

    def fmt(r: tuple[str, ...]) -> str:
        cells = [
            r[0].ljust(widths[0]),
            *(c.rjust(w) for c, w in zip(r[1:], widths[1:], strict=True)),
        ]
        return "  ".join(cells).rstrip()

    lines = [fmt(r) for r in allrows]
    if header is not None:
        lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
