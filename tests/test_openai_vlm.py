"""OpenAIVLM against httpx.MockTransport: exact request shape, parsing, retries.

The same client against a real HTTP server on loopback is in
tests/test_vlm_server.py.
"""

from __future__ import annotations

import base64
import json
import time
from collections.abc import Callable
from typing import Any

import cv2
import httpx
import numpy as np
import numpy.typing as npt
import pytest

from workers.perception import (
    MaterialAnswer,
    MaterialGuess,
    MaterialRecognizer,
    OpenAIVLM,
    VLMError,
    VLMQuotaExceeded,
    VLMRateLimited,
    VLMResponseError,
    VLMTimeout,
)
from workers.perception.fake import ScriptedRecognizer
from workers.perception.openai_vlm import (
    RESPONSE_SCHEMA,
    InsecureKeyError,
    backoff_delay,
    parse_materials,
    retry_after_s,
)
from workers.sim.vlm_server import parse_hints

BASE = "https://vlm.test/v1"  # a key only goes over https to another host
Handler = Callable[[httpx.Request], httpx.Response]


def two_colour_image() -> npt.NDArray[np.uint8]:
    """Left half red, right half blue: catches an RGB/BGR swap."""
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[:, :32] = (220, 20, 20)
    rgb[:, 32:] = (20, 20, 220)
    return rgb


def completion(
    materials: Any,
    *,
    finish: str = "stop",
    refusal: str | None = None,
    model: str = "gpt-4.1-mini-2025-04-14",
    raw_content: str | None = None,
) -> dict[str, Any]:
    content = raw_content if raw_content is not None else json.dumps({"materials": materials})
    return {
        "id": "chatcmpl-1",
        "object": "chat.completion",
        "created": 1,
        "model": model,
        "choices": [
            {
                "index": 0,
                "message": {"role": "assistant", "content": content, "refusal": refusal},
                "finish_reason": finish,
            }
        ],
        "usage": {"prompt_tokens": 700, "completion_tokens": 40, "total_tokens": 740},
    }


GOOD = [
    {"name": "white snow", "mu": 0.22, "confidence": 0.9},
    {"name": "brown wood", "mu": 0.5, "confidence": 0.8},
]


def ok_handler(seen: list[httpx.Request]) -> Handler:
    def handle(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return httpx.Response(200, json=completion(GOOD))

    return handle


def scripted(responses: list[httpx.Response | Exception], seen: list[httpx.Request]) -> Handler:
    def handle(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        item = responses.pop(0) if len(responses) > 1 else responses[0]
        if isinstance(item, Exception):
            raise item
        return item

    return handle


def client(handler: Handler, **kw: Any) -> OpenAIVLM:
    kw.setdefault("api_key", "sk-test")
    kw.setdefault("backoff_base_s", 0.01)
    kw.setdefault("seed", 0)
    return OpenAIVLM(base_url=BASE, transport=httpx.MockTransport(handler), **kw)


def error(status: int, code: str | None, headers: dict[str, str] | None = None) -> httpx.Response:
    body = {"error": {"message": f"error {status}", "type": code, "param": None, "code": code}}
    return httpx.Response(status, json=body, headers=headers)


# -- the request ----------------------------------------------------------------------


async def test_request_shape_is_chat_completions_with_strict_schema_and_data_url() -> None:
    seen: list[httpx.Request] = []
    async with client(ok_handler(seen), model="gpt-4.1-mini", jpeg_quality=90) as vlm:
        answer = await vlm.recognize(two_colour_image())
    assert len(seen) == 1
    req = seen[0]
    assert req.method == "POST"
    assert str(req.url) == f"{BASE}/chat/completions"
    assert req.headers["authorization"] == "Bearer sk-test"
    assert req.headers["content-type"] == "application/json"
    body = json.loads(req.content)
    assert body["model"] == "gpt-4.1-mini"
    (message,) = body["messages"]
    assert message["role"] == "user"
    text_part, image_part = message["content"]
    assert text_part["type"] == "text"
    assert "3 most dominant ground materials" in text_part["text"]
    assert "friction" in text_part["text"]
    assert "rubber wheel" in text_part["text"]
    assert "known_materials" not in text_part["text"]  # no hints given
    assert image_part["type"] == "image_url"
    url = image_part["image_url"]["url"]
    prefix = "data:image/jpeg;base64,"
    assert url.startswith(prefix)
    jpeg = base64.b64decode(url[len(prefix) :], validate=True)
    assert jpeg[:3] == b"\xff\xd8\xff"  # a JPEG, not PNG or raw
    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert bgr is not None
    assert bgr.shape == (48, 64, 3)
    rgb = bgr[:, :, ::-1].astype(int)
    assert rgb[24, 8, 0] > 180  # left stays red ...
    assert rgb[24, 8, 2] < 60
    assert rgb[24, 56, 2] > 180  # ... and right blue: RGB was sent as RGB
    fmt = body["response_format"]
    assert fmt["type"] == "json_schema"
    assert fmt["json_schema"]["strict"] is True
    assert fmt["json_schema"]["name"]
    schema = fmt["json_schema"]["schema"]
    assert schema == RESPONSE_SCHEMA
    assert schema["additionalProperties"] is False
    assert schema["required"] == ["materials"]
    item = schema["properties"]["materials"]["items"]
    assert item["additionalProperties"] is False
    assert sorted(item["required"]) == sorted(item["properties"]) == ["confidence", "mu", "name"]
    assert answer.model == "gpt-4.1-mini-2025-04-14"


async def test_hints_go_into_the_prompt_as_json() -> None:
    seen: list[httpx.Request] = []
    hints = [
        MaterialGuess(name="tan wood", mu=0.6, confidence=0.7),
        MaterialGuess(name="ice", mu=0.1),
    ]
    async with client(ok_handler(seen)) as vlm:
        await vlm.recognize(two_colour_image(), hints=hints)
    text = json.loads(seen[0].content)["messages"][0]["content"][0]["text"]
    assert parse_hints(text) == [("tan wood", 0.6), ("ice", 0.1)]
    assert "reuse exactly the same name and mu" in text


async def test_api_key_from_environment_or_none(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[httpx.Request] = []
    monkeypatch.setenv("OPENAI_API_KEY", "sk-env")
    async with OpenAIVLM(base_url=BASE, transport=httpx.MockTransport(ok_handler(seen))) as vlm:
        await vlm.recognize(two_colour_image())
    monkeypatch.delenv("OPENAI_API_KEY")
    async with OpenAIVLM(base_url=BASE, transport=httpx.MockTransport(ok_handler(seen))) as vlm:
        await vlm.recognize(two_colour_image())
    assert seen[0].headers["authorization"] == "Bearer sk-env"
    assert "authorization" not in seen[1].headers


async def test_an_unset_configured_key_variable_sends_no_key(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Regression: the configured variable unset fell back to OPENAI_API_KEY, so that
    # key went to whatever host vlm.base_url named.
    seen: list[httpx.Request] = []
    monkeypatch.setenv("OPENAI_API_KEY", "sk-not-for-this-host")
    monkeypatch.delenv("TRAVMAP_TEST_VLM_KEY", raising=False)
    transport = httpx.MockTransport(ok_handler(seen))
    async with OpenAIVLM(
        base_url=BASE, api_key_env="TRAVMAP_TEST_VLM_KEY", transport=transport
    ) as vlm:
        await vlm.recognize(two_colour_image())
    monkeypatch.setenv("TRAVMAP_TEST_VLM_KEY", "sk-vllm")
    async with OpenAIVLM(
        base_url=BASE, api_key_env="TRAVMAP_TEST_VLM_KEY", transport=transport
    ) as vlm:
        await vlm.recognize(two_colour_image())
    assert "authorization" not in seen[0].headers
    assert seen[1].headers["authorization"] == "Bearer sk-vllm"


@pytest.mark.parametrize(
    ("url", "allowed"),
    [
        ("http://gpu.example:8000/v1", False),
        ("http://10.0.0.5:8000/v1", False),
        ("https://gpu.example:8000/v1", True),
        ("http://127.0.0.1:8000/v1", True),
        ("http://127.3.2.1:8000/v1", True),
        ("http://localhost:8000/v1", True),
        ("http://[::1]:8000/v1", True),
    ],
)
async def test_a_key_is_refused_over_plain_http_to_another_host(url: str, allowed: bool) -> None:
    if allowed:
        await OpenAIVLM(base_url=url, api_key="sk-x").aclose()
    else:
        with pytest.raises(InsecureKeyError, match=r"plain http.*allow_insecure_key"):
            OpenAIVLM(base_url=url, api_key="sk-x")
        await OpenAIVLM(base_url=url, api_key="sk-x", allow_insecure_key=True).aclose()
    # No key: nothing to protect, any URL is fine.
    await OpenAIVLM(base_url=url, api_key_env=None).aclose()


# -- the answer -------------------------------------------------------------------------


async def test_answer_is_parsed_into_guesses() -> None:
    seen: list[httpx.Request] = []
    vlm = client(ok_handler(seen))
    assert isinstance(vlm, MaterialRecognizer)
    answer = await vlm.recognize(two_colour_image())
    await vlm.aclose()
    assert answer.materials == (
        MaterialGuess(name="white snow", mu=0.22, confidence=0.9),
        MaterialGuess(name="brown wood", mu=0.5, confidence=0.8),
    )
    assert answer.latency_s >= 0.0
    stats = vlm.stats()
    assert (stats.requests, stats.retries, stats.answers, stats.failures) == (1, 0, 1, 0)
    assert stats.last_latency_s == answer.latency_s


@pytest.mark.parametrize(
    ("response", "match"),
    [
        (completion([{"name": "ice", "mu": 1.7, "confidence": 0.5}]), r"mu 1\.7 is outside"),
        (completion([{"name": "ice", "mu": -0.1, "confidence": 0.5}]), r"mu -0\.1"),
        (completion([]), "names 0 materials"),
        (completion([{"name": f"m{i}", "mu": 0.5, "confidence": 1} for i in range(4)]), "names 4"),
        (completion([{"name": "  ", "mu": 0.5, "confidence": 0.5}]), "has no name"),
        (completion([{"name": "ice", "mu": "0.1", "confidence": 0.5}]), "mu '0.1'"),
        (completion([{"name": "ice", "mu": 0.1, "confidence": 1.5}]), r"confidence 1\.5"),
        (completion(None, raw_content='{"materials": [{"name": "ice"'), "not JSON"),
        (completion(None, raw_content='["ice"]'), "is not"),
        (completion(GOOD, refusal="I can't help with that."), "refused"),
        (completion(GOOD, finish="length"), "cut off"),
        ({"object": "chat.completion", "choices": []}, "no choices"),
    ],
)
async def test_invalid_answers_raise_response_error_without_retry(
    response: dict[str, Any], match: str
) -> None:
    seen: list[httpx.Request] = []
    vlm = client(scripted([httpx.Response(200, json=response)], seen))
    with pytest.raises(VLMResponseError, match=match):
        await vlm.recognize(two_colour_image())
    assert len(seen) == 1
    assert vlm.stats().failures == 1
    await vlm.aclose()


async def test_body_that_is_not_json_is_a_response_error() -> None:
    seen: list[httpx.Request] = []
    vlm = client(scripted([httpx.Response(200, text="<html>gateway</html>")], seen))
    with pytest.raises(VLMResponseError, match="not JSON"):
        await vlm.recognize(two_colour_image())
    await vlm.aclose()


def test_parse_materials_is_lenient_only_where_servers_differ() -> None:
    # Ollama without strict: fenced JSON, no confidence.
    fenced = '```json\n{"materials": [{"name": "grass", "mu": 0.35}]}\n```'
    (g,) = parse_materials(fenced, max_materials=3, mu_max=1.5)
    assert g == MaterialGuess(name="grass", mu=0.35, confidence=None)
    with pytest.raises(VLMResponseError, match=r"outside \[0, 1\.2\]"):
        parse_materials('{"materials": [{"name": "x", "mu": 1.3}]}', max_materials=3, mu_max=1.2)


# -- retries --------------------------------------------------------------------------


async def test_429_waits_what_retry_after_ms_says_then_succeeds() -> None:
    seen: list[httpx.Request] = []
    responses: list[httpx.Response | Exception] = [
        error(429, "rate_limit_exceeded", {"retry-after-ms": "200", "retry-after": "2"}),
        httpx.Response(200, json=completion(GOOD)),
    ]
    vlm = client(scripted(responses, seen))
    t0 = time.monotonic()
    answer = await vlm.recognize(two_colour_image())
    waited = time.monotonic() - t0
    await vlm.aclose()
    assert len(seen) == 2
    assert 0.2 <= waited < 1.5  # retry-after-ms (200 ms) wins over retry-after (2 s)
    assert answer.latency_s >= 0.2
    assert vlm.stats().retries == 1


async def test_5xx_backs_off_then_gives_up_with_status() -> None:
    seen: list[httpx.Request] = []
    vlm = client(scripted([error(503, None)], seen), max_retries=3, backoff_base_s=0.04)
    t0 = time.monotonic()
    with pytest.raises(VLMError, match="HTTP 503") as info:
        await vlm.recognize(two_colour_image())
    waited = time.monotonic() - t0
    await vlm.aclose()
    assert info.value.status == 503
    assert len(seen) == 4
    # 0.04 + 0.08 + 0.16 s, each shortened by at most 25 % jitter.
    assert waited >= 0.75 * (0.04 + 0.08 + 0.16)
    stats = vlm.stats()
    assert (stats.requests, stats.retries, stats.failures, stats.answers) == (4, 3, 1, 0)


async def test_500_once_then_success() -> None:
    seen: list[httpx.Request] = []
    vlm = client(scripted([error(500, None), httpx.Response(200, json=completion(GOOD))], seen))
    answer = await vlm.recognize(two_colour_image())
    await vlm.aclose()
    assert len(seen) == 2
    assert answer.materials[0].name == "white snow"


async def test_persistent_429_is_rate_limited_with_advice() -> None:
    seen: list[httpx.Request] = []
    vlm = client(scripted([error(429, "rate_limit_exceeded", {"retry-after-ms": "10"})], seen))
    with pytest.raises(VLMRateLimited) as info:
        await vlm.recognize(two_colour_image())
    await vlm.aclose()
    assert not isinstance(info.value, VLMQuotaExceeded)
    assert info.value.retry_after_s == pytest.approx(0.01)
    assert len(seen) == 3  # default max_retries = 2


async def test_insufficient_quota_is_not_retried() -> None:
    seen: list[httpx.Request] = []
    vlm = client(scripted([error(429, "insufficient_quota", {"retry-after-ms": "10"})], seen))
    with pytest.raises(VLMQuotaExceeded, match="insufficient_quota"):
        await vlm.recognize(two_colour_image())
    await vlm.aclose()
    assert len(seen) == 1


async def test_client_errors_are_not_retried_unless_server_says_so() -> None:
    seen: list[httpx.Request] = []
    vlm = client(scripted([error(400, "invalid_request_error")], seen))
    with pytest.raises(VLMError, match="HTTP 400") as info:
        await vlm.recognize(two_colour_image())
    assert info.value.status == 400
    assert len(seen) == 1
    await vlm.aclose()
    seen.clear()
    vlm = client(scripted([error(500, None, {"x-should-retry": "false"})], seen))
    with pytest.raises(VLMError, match="HTTP 500"):
        await vlm.recognize(two_colour_image())
    assert len(seen) == 1
    await vlm.aclose()
    seen.clear()
    retry_me = error(400, None, {"x-should-retry": "true"})
    vlm = client(scripted([retry_me, httpx.Response(200, json=completion(GOOD))], seen))
    await vlm.recognize(two_colour_image())
    assert len(seen) == 2
    await vlm.aclose()


async def test_timeouts_become_vlm_timeout_after_retries() -> None:
    seen: list[httpx.Request] = []
    vlm = client(scripted([httpx.ReadTimeout("slow")], seen), max_retries=1)
    with pytest.raises(VLMTimeout, match="after 2 attempt"):
        await vlm.recognize(two_colour_image())
    await vlm.aclose()
    assert len(seen) == 2


async def test_timeout_then_answer_recovers() -> None:
    seen: list[httpx.Request] = []
    responses: list[httpx.Response | Exception] = [
        httpx.ReadTimeout("slow"),
        httpx.Response(200, json=completion(GOOD)),
    ]
    vlm = client(scripted(responses, seen))
    answer = await vlm.recognize(two_colour_image())
    await vlm.aclose()
    assert len(answer.materials) == 2
    assert vlm.stats().retries == 1


async def test_connection_errors_are_translated() -> None:
    seen: list[httpx.Request] = []
    vlm = client(scripted([httpx.ConnectError("refused")], seen), max_retries=0)
    with pytest.raises(VLMError, match=r"cannot reach .*ConnectError"):
        await vlm.recognize(two_colour_image())
    await vlm.aclose()


def test_retry_after_headers() -> None:
    assert retry_after_s({"retry-after-ms": "250"}) == pytest.approx(0.25)
    assert retry_after_s({"Retry-After": "3"}) == pytest.approx(3.0)
    assert retry_after_s({"retry-after-ms": "x", "retry-after": "2"}) == pytest.approx(2.0)
    date = "Wed, 21 Oct 2026 07:28:05 GMT"
    now = 1792567685.0 - 10.0  # that date minus ten seconds
    assert retry_after_s({"retry-after": date}, now=now) == pytest.approx(10.0)
    assert retry_after_s({"retry-after": "soon"}) is None
    assert retry_after_s({}) is None


def test_backoff_doubles_from_half_a_second_and_caps_at_eight() -> None:
    assert [backoff_delay(a, base_s=0.5, cap_s=8.0, jitter=0.0) for a in range(6)] == [
        0.5,
        1.0,
        2.0,
        4.0,
        8.0,
        8.0,
    ]
    assert backoff_delay(0, base_s=0.5, cap_s=8.0, jitter=0.999) == pytest.approx(0.375, abs=1e-3)
    assert backoff_delay(100, base_s=0.5, cap_s=8.0, jitter=0.5) == pytest.approx(7.0)


# -- validation and lifecycle -----------------------------------------------------------


async def test_bad_image_and_closed_client() -> None:
    seen: list[httpx.Request] = []
    vlm = client(ok_handler(seen))
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        await vlm.recognize(np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        await vlm.recognize(np.zeros((4, 4, 3), np.float32))  # type: ignore[arg-type]
    await vlm.aclose()
    await vlm.aclose()  # idempotent
    with pytest.raises(VLMError, match="closed"):
        await vlm.recognize(two_colour_image())
    assert seen == []


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"base_url": "ftp://x"}, "base_url"),
        ({"timeout_s": 0.0}, "timeout_s"),
        ({"max_retries": -1}, "max_retries"),
        ({"jpeg_quality": 0}, "jpeg_quality"),
        ({"max_materials": 0}, "max_materials"),
        ({"mu_max": -1.0}, "mu_max"),
        ({"backoff_base_s": 9.0}, "backoff"),
    ],
)
def test_constructor_rejects_bad_settings(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        OpenAIVLM(**kwargs)


def test_material_guess_and_answer_validation() -> None:
    g = MaterialGuess(name="  brown wood ", mu=1, confidence=1)
    assert g.name == "brown wood"
    assert isinstance(g.mu, float)
    assert g == MaterialGuess(name="brown wood", mu=1.0, confidence=1.0)
    with pytest.raises(ValueError, match="non-empty"):
        MaterialGuess(name=" ", mu=0.5)
    with pytest.raises(ValueError, match=r"mu of 'ice' must be in \[0, 10"):
        MaterialGuess(name="ice", mu=11.0)
    with pytest.raises(ValueError, match="mu of 'ice'"):
        MaterialGuess(name="ice", mu=float("nan"))
    with pytest.raises(TypeError, match="number"):
        MaterialGuess(name="ice", mu=True)
    with pytest.raises(ValueError, match="confidence of 'ice'"):
        MaterialGuess(name="ice", mu=0.1, confidence=-0.1)
    with pytest.raises(TypeError, match="tuple of MaterialGuess"):
        MaterialAnswer(materials=[g], latency_s=0.0, model="m")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="latency_s"):
        MaterialAnswer(materials=(g,), latency_s=-1.0, model="m")


async def test_scripted_recognizer_double() -> None:
    guesses = [MaterialGuess(name="snow", mu=0.2)]
    fake = ScriptedRecognizer([guesses, VLMTimeout("scripted"), guesses], model="fake")
    assert isinstance(fake, MaterialRecognizer)
    first = await fake.recognize(two_colour_image(), hints=guesses)
    assert first.materials == tuple(guesses)
    assert first.model == "fake"
    with pytest.raises(VLMTimeout):
        await fake.recognize(two_colour_image())
    await fake.recognize(two_colour_image())
    with pytest.raises(VLMError, match="spent after 3 calls"):
        await fake.recognize(two_colour_image())
    assert [c.hints for c in fake.calls[:2]] == [tuple(guesses), ()]
    assert fake.calls[0].shape == (48, 64, 3)
    forever = ScriptedRecognizer([guesses], repeat_last=True)
    for _ in range(3):
        assert (await forever.recognize(two_colour_image())).materials == tuple(guesses)
