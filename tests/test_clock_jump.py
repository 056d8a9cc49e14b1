"""ClockJumpDetector: jumps back are told apart from out-of-order stamps."""

from __future__ import annotations

import pytest

from service.runtime.clock_jump import ClockJumpDetector

S = 1_000_000_000


def test_jump_back_is_detected_once_then_time_starts_over() -> None:
    d = ClockJumpDetector(threshold_s=1.0, name="camera")
    assert [d.observe(t * S) for t in (10, 11, 12)] == [False, False, False]
    assert d.newest_ns == 12 * S
    assert d.observe(0) is True  # bag loop
    assert d.jumps == 1
    assert d.newest_ns == 0
    assert [d.observe(t * S // 10) for t in (1, 2, 3)] == [False, False, False]
    assert d.jumps == 1


def test_out_of_order_within_the_threshold_is_not_a_jump() -> None:
    d = ClockJumpDetector(threshold_s=1.0)
    d.observe(10 * S)
    assert d.observe(10 * S - S // 2) is False
    assert d.newest_ns == 10 * S  # the newest stays the newest
    assert d.observe(9 * S - 1) is True


def test_reset_forgets_the_newest_but_keeps_the_count() -> None:
    d = ClockJumpDetector(threshold_s=0.5)
    d.observe(5 * S)
    d.observe(0)
    d.reset()
    assert d.newest_ns is None
    assert d.observe(-10 * S) is False
    assert d.jumps == 1


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_threshold_must_be_positive_and_finite(bad: float) -> None:
    with pytest.raises(ValueError, match="threshold_s"):
        ClockJumpDetector(threshold_s=bad)
