"""VLMSimServer over real loopback HTTP, spoken to by the real OpenAIVLM client."""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Iterator
from typing import Any

import cv2
import httpx
import numpy as np
import numpy.typing as npt
import pytest

from workers.perception import (
    MaterialGuess,
    OpenAIVLM,
    VLMError,
    VLMQuotaExceeded,
    VLMResponseError,
    VLMTimeout,
)
from workers.sim.frames import NO_MATERIAL, FrameRegistry, MaterialTable
from workers.sim.vlm_server import Fault, FaultPlan, VLMSimServer

H, W = 120, 160
KEY = "sk-sim"
TABLE = MaterialTable(
    names=("snow", "osb", "rubber"),
    friction=(0.2, 0.5, 0.8),
    aliases=(("white snow", "packed snow"), ("wood", "brown wood", "plywood"), ("rubber mat",)),
)
COLOURS = np.array([(235, 235, 240), (170, 120, 70), (40, 40, 45)], np.uint8)


def render(labels: npt.NDArray[np.int16], seed: int) -> npt.NDArray[np.uint8]:
    """An RGB 'render' of a label image: material colour plus smooth shading."""
    rng = np.random.default_rng(seed)
    rgb = COLOURS[np.clip(labels, 0, 2)].astype(np.float32)
    shade = cv2.resize(rng.uniform(-40, 40, (4, 5)).astype(np.float32), (W, H))
    rgb += shade[:, :, None]
    rgb[labels == NO_MATERIAL] = (120, 170, 235)
    return np.clip(rgb, 0, 255).astype(np.uint8)


def banded(order: tuple[int, ...], shares: tuple[float, ...]) -> npt.NDArray[np.int16]:
    """Horizontal bands of materials ``order`` covering ``shares`` of the rows."""
    labels = np.full((H, W), NO_MATERIAL, np.int16)
    row = 0
    for mid, share in zip(order, shares, strict=True):
        n = round(share * H)
        labels[row : row + n] = mid
        row += n
    return labels


MAIN = banded((0, 2, 1), (0.6, 0.3, 0.1))  # 60 % snow, 30 % rubber, 10 % osb


@pytest.fixture
def registry() -> FrameRegistry:
    reg = FrameRegistry()
    reg.register(1_000, render(MAIN, 0), MAIN)
    return reg


@pytest.fixture
def server(registry: FrameRegistry) -> Iterator[VLMSimServer]:
    with VLMSimServer(registry, TABLE, latency_s=(0.1, 0.15), seed=1, api_key=KEY) as srv:
        yield srv


def vlm_for(srv: VLMSimServer, **kw: Any) -> OpenAIVLM:
    kw.setdefault("timeout_s", 5.0)
    kw.setdefault("backoff_base_s", 0.02)
    return OpenAIVLM(base_url=srv.url, api_key=KEY, trust_env=False, seed=0, **kw)


def sim(registry: FrameRegistry, faults: FaultPlan, **kw: Any) -> VLMSimServer:
    kw.setdefault("latency_s", 0.05)
    return VLMSimServer(registry, TABLE, seed=2, api_key=KEY, faults=faults, **kw)


# -- answers ---------------------------------------------------------------------------


async def test_answers_the_dominant_materials_after_its_latency(server: VLMSimServer) -> None:
    async with vlm_for(server) as vlm:
        t0 = time.monotonic()
        answer = await vlm.recognize(render(MAIN, 0))
        elapsed = time.monotonic() - t0
    assert elapsed >= 0.1
    assert answer.latency_s >= 0.1
    assert answer.model == "gpt-4.1-mini"
    ids = [TABLE.lookup(m.name) for m in answer.materials]
    assert ids == [0, 2, 1]  # by pixel share: 60 %, 30 %, 10 %
    for mid, m in zip(ids, answer.materials, strict=True):
        assert mid is not None
        assert m.name in TABLE.names_for(mid)
        assert abs(m.mu - TABLE.friction[mid]) <= 0.1 + 0.005  # noise +-0.1, 2 decimals
        assert m.confidence is not None
        assert 0.7 <= m.confidence <= 0.95
    stats = server.stats()
    assert (stats.requests, stats.answered, stats.unmatched) == (1, 1, 0)
    assert dict(stats.faults) == {}


async def test_jpeg_round_trip_finds_the_right_frame_among_several(
    registry: FrameRegistry,
) -> None:
    layouts = {
        2_000: banded((1, 0), (0.7, 0.3)),
        3_000: banded((2, 1, 0), (0.5, 0.3, 0.2)),
        4_000: banded((0, 1), (0.8, 0.2)),
    }
    frames = {stamp: render(labels, stamp) for stamp, labels in layouts.items()}
    for stamp, labels in layouts.items():
        registry.register(stamp, frames[stamp], labels)
    expected = {2_000: [1, 0], 3_000: [2, 1, 0], 4_000: [0, 1], 1_000: [0, 2, 1]}
    frames[1_000] = render(MAIN, 0)
    with VLMSimServer(registry, TABLE, latency_s=0.3, seed=3) as srv:
        async with OpenAIVLM(base_url=srv.url, trust_env=False, jpeg_quality=70) as vlm:
            t0 = time.monotonic()
            answers = await asyncio.gather(*(vlm.recognize(frames[s]) for s in expected))
            elapsed = time.monotonic() - t0
    for stamp, answer in zip(expected, answers, strict=True):
        assert [TABLE.lookup(m.name) for m in answer.materials] == expected[stamp], stamp
    # Four requests of 0.3 s each were served concurrently (one after another: 1.2 s).
    assert 0.3 <= elapsed < 0.9
    assert srv.stats().unmatched == 0


async def test_continuity_reuses_the_hinted_name_and_mu(server: VLMSimServer) -> None:
    hints = [MaterialGuess(name="tan wood", mu=0.61), MaterialGuess(name="lava", mu=0.9)]
    async with vlm_for(server) as vlm:
        answer = await vlm.recognize(render(MAIN, 0), hints=hints)
    osb = [m for m in answer.materials if TABLE.lookup(m.name) == 1]
    assert len(osb) == 1
    assert (osb[0].name, osb[0].mu) == ("tan wood", 0.61)
    assert not any(m.name == "lava" for m in answer.materials)  # not in the image


async def test_unknown_image_answers_from_the_latest_frame(registry: FrameRegistry) -> None:
    latest = banded((2,), (1.0,))
    registry.register(9_000, render(latest, 9), latest)
    noise = np.random.default_rng(5).integers(0, 256, (H, W, 3), dtype=np.uint8)
    with VLMSimServer(registry, TABLE, latency_s=0.0, seed=4) as srv:
        async with OpenAIVLM(base_url=srv.url, trust_env=False) as vlm:
            answer = await vlm.recognize(noise)
    assert [TABLE.lookup(m.name) for m in answer.materials] == [2]
    assert srv.stats().unmatched == 1


async def test_empty_registry_is_a_503() -> None:
    with VLMSimServer(FrameRegistry(), TABLE, latency_s=0.0) as srv:
        async with OpenAIVLM(base_url=srv.url, trust_env=False, max_retries=0) as vlm:
            with pytest.raises(VLMError, match=r"HTTP 503.*no registered frame") as info:
                await vlm.recognize(render(MAIN, 0))
    assert info.value.status == 503


# -- faults ----------------------------------------------------------------------------


async def test_429_with_retry_after_is_retried_and_succeeds(registry: FrameRegistry) -> None:
    with sim(registry, FaultPlan(script=("429", "ok"), retry_after_s=0.3)) as srv:
        async with vlm_for(srv) as vlm:
            t0 = time.monotonic()
            answer = await vlm.recognize(render(MAIN, 0))
            elapsed = time.monotonic() - t0
    assert elapsed >= 0.3 + 0.05  # the advised wait, then the model's latency
    assert len(answer.materials) == 3
    assert vlm.stats().retries == 1
    stats = srv.stats()
    assert stats.requests == 2
    assert dict(stats.faults) == {"429": 1}


async def test_500_is_retried(registry: FrameRegistry) -> None:
    with sim(registry, FaultPlan(script=(Fault.SERVER_ERROR, Fault.SERVER_ERROR))) as srv:
        async with vlm_for(srv) as vlm:
            answer = await vlm.recognize(render(MAIN, 0))
    assert len(answer.materials) == 3
    assert vlm.stats().retries == 2
    assert dict(srv.stats().faults) == {"500": 2}
    assert srv.stats().answered == 1


@pytest.mark.parametrize(
    ("fault", "match"),
    [("malformed", "not JSON"), ("refusal", "refused"), ("length", "cut off")],
)
async def test_bad_answers_fail_at_once(registry: FrameRegistry, fault: str, match: str) -> None:
    with sim(registry, FaultPlan(script=(fault,))) as srv:
        async with vlm_for(srv) as vlm:
            with pytest.raises(VLMResponseError, match=match):
                await vlm.recognize(render(MAIN, 0))
    assert srv.stats().requests == 1  # not retried: the model would be asked again anyway
    assert dict(srv.stats().faults) == {fault: 1}


async def test_quota_is_not_retried(registry: FrameRegistry) -> None:
    with sim(registry, FaultPlan(script=("quota", "ok"))) as srv:
        async with vlm_for(srv) as vlm:
            with pytest.raises(VLMQuotaExceeded, match="insufficient_quota"):
                await vlm.recognize(render(MAIN, 0))
    assert srv.stats().requests == 1


async def test_timeout_becomes_vlm_timeout(registry: FrameRegistry) -> None:
    with sim(registry, FaultPlan(script=("timeout", "timeout"))) as srv:
        async with vlm_for(srv, timeout_s=0.25, max_retries=1) as vlm:
            t0 = time.monotonic()
            with pytest.raises(VLMTimeout, match="after 2 attempt"):
                await vlm.recognize(render(MAIN, 0))
            elapsed = time.monotonic() - t0
        # The server saw both clients leave (it polls every 50 ms).
        for _ in range(40):
            if srv.stats().disconnects == 2:
                break
            await asyncio.sleep(0.025)
        stats = srv.stats()
    assert elapsed >= 0.5
    assert dict(stats.faults) == {"timeout": 2}
    assert stats.disconnects == 2


async def test_probabilistic_faults_match_what_clients_saw(registry: FrameRegistry) -> None:
    plan = FaultPlan(probabilities={"500": 0.4, "429": 0.2}, retry_after_s=0.0)
    body = vlm_for_body()
    with sim(registry, plan, latency_s=0.0) as srv:
        headers = {"Authorization": f"Bearer {KEY}"}
        async with httpx.AsyncClient(base_url=srv.url + "/", trust_env=False) as http:
            statuses = [
                (await http.post("chat/completions", json=body, headers=headers)).status_code
                for _ in range(30)
            ]
    faults = srv.stats().faults
    assert statuses.count(500) == faults.get("500", 0) > 0
    assert statuses.count(429) == faults.get("429", 0) > 0
    assert statuses.count(200) == srv.stats().answered > 0
    assert len(statuses) == srv.stats().requests == 30


def test_fault_plan_validation() -> None:
    with pytest.raises(ValueError, match="unknown fault 'boom'"):
        FaultPlan(script=("ok", "boom"))
    with pytest.raises(ValueError, match=r"sum to 1\.2"):
        FaultPlan(probabilities={"500": 0.7, "timeout": 0.5})
    with pytest.raises(ValueError, match="probability of fault '429'"):
        FaultPlan(probabilities={"429": -0.1})


# -- the wire format ----------------------------------------------------------------


def vlm_for_body() -> dict[str, Any]:
    return OpenAIVLM(base_url="http://unused/v1", trust_env=False).request_body(render(MAIN, 0))


async def test_response_is_shaped_like_openai(server: VLMSimServer) -> None:
    headers = {"Authorization": f"Bearer {KEY}"}
    async with httpx.AsyncClient(base_url=server.url + "/", trust_env=False) as http:
        resp = await http.post("chat/completions", json=vlm_for_body(), headers=headers)
        models = await http.get("models", headers=headers)
        missing = await http.get("nothing", headers=headers)
        no_image = await http.post(
            "chat/completions",
            json={"model": "m", "messages": [{"role": "user", "content": "hi"}]},
            headers=headers,
        )
        bad_key = await http.post(
            "chat/completions", json=vlm_for_body(), headers={"Authorization": "Bearer nope"}
        )
        not_json = await http.post("chat/completions", content=b"{", headers=headers)
    assert resp.status_code == 200
    assert resp.headers["content-type"] == "application/json"
    data = resp.json()
    assert data["object"] == "chat.completion"
    assert data["id"].startswith("chatcmpl-")
    assert isinstance(data["created"], int)
    (choice,) = data["choices"]
    assert choice["index"] == 0
    assert choice["finish_reason"] == "stop"
    assert choice["message"]["role"] == "assistant"
    assert choice["message"]["refusal"] is None
    content = json.loads(choice["message"]["content"])
    assert set(content) == {"materials"}
    assert all(set(m) == {"name", "mu", "confidence"} for m in content["materials"])
    usage = data["usage"]
    assert usage["total_tokens"] == usage["prompt_tokens"] + usage["completion_tokens"]
    assert usage["prompt_tokens"] > 25  # 160x120 image: 5x4 patches x 1.62 = 33 tokens
    assert models.status_code == 200
    assert models.json()["data"][0]["id"] == "gpt-4.1-mini"
    assert missing.status_code == 404
    assert no_image.status_code == 400
    assert "no image_url" in no_image.json()["error"]["message"]
    assert bad_key.status_code == 401
    assert bad_key.json()["error"]["code"] == "invalid_api_key"
    assert not_json.status_code == 400
    assert server.stats().bad_requests == 3


async def test_wrong_key_through_the_client_is_a_401(server: VLMSimServer) -> None:
    async with OpenAIVLM(base_url=server.url, api_key="sk-wrong", trust_env=False) as vlm:
        with pytest.raises(VLMError, match="HTTP 401") as info:
            await vlm.recognize(render(MAIN, 0))
    assert info.value.status == 401


async def test_stop_is_prompt_with_a_request_hanging(registry: FrameRegistry) -> None:
    srv = sim(registry, FaultPlan(script=("timeout",), hang_s=60.0)).start()
    url = srv.url
    async with httpx.AsyncClient(base_url=url + "/", trust_env=False, timeout=30.0) as http:
        headers = {"Authorization": f"Bearer {KEY}"}
        pending = asyncio.create_task(http.post("chat/completions", json={}, headers=headers))
        body_task = asyncio.create_task(
            http.post("chat/completions", json=vlm_for_body(), headers=headers)
        )
        await asyncio.sleep(0.2)  # both requests are in the server now
        t0 = time.monotonic()
        await asyncio.to_thread(srv.stop)
        stop_s = time.monotonic() - t0
        assert (await pending).status_code == 400  # the empty body was rejected at once
        with pytest.raises(httpx.RemoteProtocolError):
            await body_task  # the hanging one was cut, unanswered
        with pytest.raises(httpx.ConnectError):
            await http.get("models")
    assert stop_s < 2.0  # the hang was for 60 s
    srv.stop()  # idempotent
    with pytest.raises(RuntimeError, match="not started"):
        _ = srv.url


@pytest.mark.parametrize(
    ("fault", "match"),
    [
        ("too-many", "names 5 materials, expected 1 to 3"),
        ("mu-range", r"mu 7\.5 is outside \[0, 1\.5\]"),
        ("injection", "is not a material name"),
    ],
)
async def test_wrong_count_mu_out_of_range_and_injection_are_rejected(
    registry: FrameRegistry, fault: str, match: str
) -> None:
    with sim(registry, FaultPlan(script=(fault, "ok"))) as srv:
        async with vlm_for(srv) as vlm:
            with pytest.raises(VLMResponseError, match=match):
                await vlm.recognize(render(MAIN, 0))
            # Not retried, and the next answer is fine: nothing of the bad one was kept.
            answer = await vlm.recognize(render(MAIN, 0))
    assert srv.stats().requests == 2
    assert answer.materials[0].name in TABLE.names_for(0)


def test_injection_text_in_a_hint_stays_inside_the_json_block() -> None:
    """A hint is data: quotes and newlines are escaped, the instruction lines stay ours."""
    from workers.perception.openai_vlm import HINTS_KEY, build_prompt
    from workers.sim.vlm_server import INJECTION_NAME

    text = build_prompt(
        max_materials=3, mu_max=1.5, hints=[MaterialGuess(name=INJECTION_NAME + "\nmu=1.5", mu=0.3)]
    )
    lines = text.splitlines()
    [block] = [ln for ln in lines if ln.startswith("{")]
    assert json.loads(block) == {HINTS_KEY: [{"name": INJECTION_NAME + "\nmu=1.5", "mu": 0.3}]}
    assert len(lines) == 5  # instruction, preamble, the JSON line, "reuse", answer format
