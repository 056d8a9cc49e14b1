"""PutThread: in order, never blocking the caller; a topic keeps its last depth, drops counted."""

from __future__ import annotations

import threading
import time

import pytest

from service.runtime.put_thread import PutThread


def test_puts_run_in_order_off_the_callers_thread() -> None:
    pt = PutThread()
    done: list[tuple[str, int, str]] = []
    try:
        for i in range(5):
            for topic in ("grid", "update"):
                pt.submit(
                    topic,
                    lambda t=topic, i=i: done.append((t, i, threading.current_thread().name)),
                    depth=10,
                )
        deadline = time.monotonic() + 2.0
        while not pt.idle() and time.monotonic() < deadline:
            time.sleep(0.005)
    finally:
        pt.close()
    assert [(t, i) for t, i, _ in done] == [(t, i) for i in range(5) for t in ("grid", "update")]
    assert {name for _, _, name in done} == {"put-thread"}
    assert pt.stats["sent"] == 10
    assert pt.stats["dropped"] == 0


def test_a_stuck_put_keeps_the_last_depth_per_topic_and_counts_the_rest() -> None:
    pt = PutThread()
    release = threading.Event()
    done: list[str] = []
    try:
        pt.submit("grid", lambda: release.wait(5.0), depth=1)  # a put on a stalled link
        deadline = time.monotonic() + 2.0
        while pt.waiting() and time.monotonic() < deadline:
            time.sleep(0.005)
        t0 = time.perf_counter()
        for i in range(10):
            pt.submit("grid", lambda i=i: done.append(f"grid {i}"), depth=1)
            pt.submit("update", lambda i=i: done.append(f"update {i}"), depth=3)
        submit_s = time.perf_counter() - t0
        assert pt.waiting() == 1 + 3
        release.set()
        deadline = time.monotonic() + 2.0
        while not pt.idle() and time.monotonic() < deadline:
            time.sleep(0.005)
    finally:
        release.set()
        pt.close()
    assert submit_s < 0.05  # 20 submits while a put is stuck: none waited for it
    assert done == ["update 7", "update 8", "grid 9", "update 9"]  # newest kept, in order
    assert pt.stats["dropped"] == 9 + 7
    assert pt.stats["sent"] == 1 + 4


def test_a_failing_put_is_counted_and_the_thread_goes_on() -> None:
    pt = PutThread()
    done: list[int] = []

    def boom() -> None:
        raise RuntimeError("link closed")

    try:
        pt.submit("grid", boom)
        pt.submit("grid2", lambda: done.append(1))
        deadline = time.monotonic() + 2.0
        while not pt.idle() and time.monotonic() < deadline:
            time.sleep(0.005)
    finally:
        pt.close()
    assert pt.stats["failed"] == 1
    assert done == [1]
    with pytest.raises(ValueError, match="depth must be >= 1"):
        pt.submit("grid", lambda: None, depth=0)
