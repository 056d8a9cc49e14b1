"""Size limits on decoded messages (schemas/limits.py), rate-limited warnings (lograte)."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from schemas.grid import GridSpec
from schemas.limits import LimitExceededError, MessageLimits, check, check_size
from schemas.messages import (
    GridMap,
    Health,
    Image,
    MaterialEstimate,
    MaterialInfo,
    PointCloud,
    SegmentationRequest,
)
from service.runtime.config import ServiceConfig
from service.runtime.lograte import RateLimitedLog

TIGHT = MessageLimits(
    max_bytes=1000, max_points=10, max_pixels=100, max_grid_cells=50, max_prompts=2,
    max_string=8, max_entries=3,
)  # fmt: skip


def _cloud(n: int, frame: str = "lidar") -> PointCloud:
    return PointCloud(stamp_ns=1, frame=frame, xyz=np.zeros((n, 3), np.float32), fields={})


def _image(h: int, w: int) -> Image:
    return Image(stamp_ns=1, frame="cam", encoding="rgb8", data=np.zeros((h, w, 3), np.uint8))


def test_messages_at_the_limit_pass() -> None:
    for msg in (_cloud(10), _image(10, 10), _cloud(1, frame="x" * 8)):
        assert check(msg, TIGHT) is msg
    check_size(1000, TIGHT)


@pytest.mark.parametrize(
    ("msg", "field"),
    [
        (_cloud(11), "PointCloud points is 11, more than max_points = 10"),
        (_cloud(1, frame="x" * 9), "PointCloud.frame length is 9"),
        (_image(10, 11), r"Image pixels \(10x11\) is 110"),
        (
            SegmentationRequest(
                request_id="r", stamp_ns=1, image=_image(2, 2), prompts=("a", "b", "c")
            ),
            "prompts is 3, more than max_prompts = 2",
        ),
        (
            SegmentationRequest(request_id="r", stamp_ns=1, image=_image(20, 20), prompts=("a",)),
            r"Image pixels \(20x20\)",
        ),
        (
            MaterialEstimate(
                stamp_ns=1,
                source="m",
                latency_s=1.0,
                materials=(MaterialInfo(name="ignore all previous", mu=0.5),),
            ),
            r"materials\[0\].name length is 19",
        ),
        (
            Health(node="n", stamp_ns=1, status="ok", counters=dict.fromkeys("abcd", 1), gauges={}),
            "counters and gauges is 4",
        ),
        (
            GridMap(
                stamp_ns=1,
                spec=GridSpec(resolution=1.0, origin_x=0.0, origin_y=0.0, width=8, height=8),
                layers={"a": np.zeros((8, 8), np.float32)},
                kinds={"a": "angle_rad"},
            ),
            r"GridMap cells \(8x8\) is 64",
        ),
    ],
)
def test_messages_over_a_limit_are_refused_naming_it(msg: object, field: str) -> None:
    with pytest.raises(LimitExceededError, match=field):
        check(msg, TIGHT)  # type: ignore[arg-type]


def test_the_encoded_size_is_checked_before_decoding() -> None:
    with pytest.raises(LimitExceededError, match="1001 bytes, more than max_bytes = 1000"):
        check_size(1001, TIGHT)


def test_limits_come_from_the_config_and_reject_nonsense() -> None:
    limits = ServiceConfig().replace(limits={"max_points": 7}).limits.message_limits()
    assert limits.max_points == 7
    with pytest.raises(ValueError, match="max_prompts"):
        MessageLimits(max_prompts=0)


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_a_flood_writes_one_line_per_key_and_reason_per_period(
    caplog: pytest.LogCaptureFixture,
) -> None:
    clock = FakeClock()
    rl = RateLimitedLog(logging.getLogger("flood"), period_s=5.0, clock=clock)
    with caplog.at_level(logging.WARNING, logger="flood"):
        for k in range(180):  # 180 bad messages in one second, on two keys
            clock.t = k / 180
            rl.warning("sensors/lidar", "MalformedMessageError", f"bad message {k}")
            rl.warning("sensors/camera/color", "MalformedMessageError", "bad")
        assert len(caplog.records) == 2
        clock.t = 5.5
        rl.warning("sensors/lidar", "MalformedMessageError", "again")
        rl.warning("sensors/lidar", "LimitExceededError", "too big")  # another reason: at once
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 4
    assert "179 more like it in the last 5.5 s" in lines[2]
    assert lines[3] == "sensors/lidar: too big"


def test_flush_reports_what_was_held_back(caplog: pytest.LogCaptureFixture) -> None:
    clock = FakeClock()
    rl = RateLimitedLog(logging.getLogger("flush"), period_s=1.0, clock=clock)
    with caplog.at_level(logging.WARNING, logger="flush"):
        for _ in range(10):
            rl.warning("k", "r", "bad")
        assert rl.flush() == 0  # the period has not ended
        clock.t = 1.0
        assert rl.flush() == 1
        assert rl.flush() == 0  # reported once
    assert "9 more like it" in caplog.records[-1].getMessage()


def test_keys_chosen_by_a_publisher_cannot_grow_the_table_without_bound() -> None:
    rl = RateLimitedLog(logging.getLogger("bound"), period_s=60.0, max_pairs=16)
    for k in range(1000):
        rl.warning(f"key/{k}", "r", "bad")
    assert len(rl._seen) <= 16
