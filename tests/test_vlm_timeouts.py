"""Timeouts that follow the VLM's latency: the pure rule, then the real client
against the real VLM simulator over loopback HTTP."""

from __future__ import annotations

import time

import numpy as np
import pytest

from workers.perception import OpenAIVLM, VLMTimeout
from workers.perception.adaptive_timeout import AdaptiveTimeout
from workers.sim.frames import FrameRegistry, MaterialTable
from workers.sim.vlm_server import VLMSimServer

TABLE = MaterialTable(names=("snow", "rubber"), friction=(0.2, 0.8), aliases=((), ()))


def _frame() -> tuple[np.ndarray, np.ndarray]:
    labels = np.zeros((96, 128), np.int16)
    labels[48:] = 1
    rgb = np.where(labels[..., None] == 0, 235, 40).astype(np.uint8).repeat(3, axis=2)
    return rgb, labels


@pytest.fixture
def registry() -> FrameRegistry:
    reg = FrameRegistry()
    rgb, labels = _frame()
    reg.register(1, rgb, labels)
    return reg


def test_timeout_is_a_multiple_of_the_p90_within_its_bounds() -> None:
    t = AdaptiveTimeout(initial_s=20.0, floor_s=5.0, ceiling_s=120.0, factor=2.0, window=10)
    assert t.current_s() == 20.0  # nothing observed yet
    for lat in (1.0, 1.2, 0.9):
        t.observe(lat)
    assert t.current_s() == 5.0  # 2 x 1.2 s is under the floor
    for lat in (22.0, 25.0, 28.0, 30.0, 24.0, 26.0, 27.0):
        t.observe(lat)
    assert t.p90_s() == 28.0  # nearest rank of 10
    assert t.current_s() == pytest.approx(56.0)
    for _ in range(10):
        t.observe(100.0)
    assert t.current_s() == 120.0  # the ceiling


def test_a_timeout_makes_the_next_attempt_wait_longer_up_to_the_ceiling() -> None:
    t = AdaptiveTimeout(initial_s=20.0, floor_s=5.0, ceiling_s=100.0, factor=2.0)
    t.timed_out(20.0)
    assert t.current_s() == 40.0
    t.timed_out(40.0)
    assert t.current_s() == 80.0
    t.timed_out(80.0)
    assert t.current_s() == 100.0
    t.observe(25.0)  # answered: back to the latency rule (p90 of 20, 40, 80, 25 = 80)
    assert t.current_s() == 100.0
    fixed = AdaptiveTimeout(initial_s=3.0, floor_s=3.0, ceiling_s=3.0)
    fixed.timed_out(3.0)
    assert fixed.current_s() == 3.0


@pytest.mark.parametrize(
    "kwargs",
    [{"floor_s": 0.0}, {"floor_s": 10.0, "ceiling_s": 5.0}, {"factor": 0.5}, {"window": 0}],
)
def test_adaptive_timeout_rejects_bad_settings(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="AdaptiveTimeout"):
        AdaptiveTimeout(**kwargs)  # type: ignore[arg-type]


async def test_a_slow_endpoint_is_waited_for_up_to_the_ceiling(registry: FrameRegistry) -> None:
    # The VLM answers in 0.6-0.7 s: a fixed 0.3 s timeout fails every attempt
    # (the demo's --vlm-latency 20,30 against the 20 s default, scaled down).
    rgb, _ = _frame()
    with VLMSimServer(registry, TABLE, latency_s=(0.6, 0.7), seed=3) as srv:
        async with OpenAIVLM(
            base_url=srv.url, timeout_s=0.3, max_retries=3, backoff_base_s=0.01,
            api_key_env=None, trust_env=False, seed=0,
        ) as fixed:  # fmt: skip
            with pytest.raises(VLMTimeout):
                await fixed.recognize(rgb)
        async with OpenAIVLM(
            base_url=srv.url, timeout_s=0.3, timeout_min_s=0.3, timeout_max_s=3.0,
            max_retries=3, backoff_base_s=0.01, api_key_env=None, trust_env=False, seed=0,
        ) as adaptive:  # fmt: skip
            answer = await adaptive.recognize(rgb)
            assert {m.name for m in answer.materials} <= {"snow", "rubber"}
            first = adaptive.stats()
            assert first.timeouts >= 1
            assert first.timeout_s is not None
            assert first.timeout_s >= 1.2  # 2 x p90 of what it saw (>= 0.6 s)
            t0 = time.monotonic()
            await adaptive.recognize(rgb)  # now answered at the first attempt
            assert time.monotonic() - t0 < 1.5
            assert adaptive.stats().timeouts == first.timeouts
        # The ceiling holds: an endpoint slower than it still times out.
        async with OpenAIVLM(
            base_url=srv.url, timeout_s=0.2, timeout_min_s=0.2, timeout_max_s=0.4,
            max_retries=2, backoff_base_s=0.01, api_key_env=None, trust_env=False, seed=0,
        ) as capped:  # fmt: skip
            with pytest.raises(VLMTimeout, match=r"within 0\.4 s"):
                await capped.recognize(rgb)
