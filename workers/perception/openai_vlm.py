"""Material recognition through an OpenAI-compatible Chat Completions API.

Works with OpenAI itself and with self-hosted servers that speak the same API
(vLLM, Ollama ``/v1``, llama.cpp server, LM Studio, SGLang) and with the
simulator's :class:`workers.sim.vlm_server.VLMSimServer`.

One request per image: a user message holding the instruction text (plus the
already known materials as a JSON block, the paper's continuity) and the
image as a ``data:image/jpeg;base64`` URL, with a strict ``json_schema``
response format. The answer is checked here anyway (count, ranges), because
several compatible servers ignore ``strict``.

The API key: ``api_key`` if given, else the variable ``api_key_env`` names
(default ``OPENAI_API_KEY``); an unset variable means no key, never another
variable's. A key is refused over plain http to a host other than loopback
(it would cross the network in clear) unless ``allow_insecure_key``.

Timeouts: fixed ``timeout_s`` by default; with ``timeout_max_s`` each attempt
waits what :class:`~workers.perception.adaptive_timeout.AdaptiveTimeout`
says (a multiple of the endpoint's recent p90 latency, between
``timeout_min_s`` and ``timeout_max_s``), so a slow self-hosted model is
waited for instead of failing every request.

Retries follow the OpenAI client's rules: 408, 409, 429 and 5xx, and
connection errors and timeouts, are retried up to ``max_retries`` times,
waiting what ``retry-after-ms`` / ``retry-after`` advise when given, else an
exponential backoff (0.5 s doubling, capped at 8 s, with jitter); a 429 whose
error code is ``insufficient_quota`` is not retried. A malformed answer is not
retried either: the model has spent its 3-6 s and the orchestrator asks again
on its next trigger anyway.
"""

from __future__ import annotations

import asyncio
import base64
import email.utils
import ipaddress
import json
import logging
import math
import os
import random
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC
from types import TracebackType
from typing import Any, Final, Self

import cv2
import httpx
import numpy as np
import numpy.typing as npt

from workers.perception.adaptive_timeout import AdaptiveTimeout
from workers.perception.errors import (
    VLMError,
    VLMQuotaExceeded,
    VLMRateLimited,
    VLMResponseError,
    VLMTimeout,
)
from workers.perception.protocols import MaterialAnswer, MaterialGuess, check_rgb
from workers.secrets import redact, register_secret

__all__ = [
    "DEFAULT_BASE_URL",
    "DEFAULT_MODEL",
    "HINTS_KEY",
    "RESPONSE_SCHEMA",
    "RETRYABLE_STATUS",
    "InsecureKeyError",
    "OpenAIVLM",
    "VLMClientStats",
    "backoff_delay",
    "build_prompt",
    "encode_jpeg",
    "is_loopback_url",
    "parse_materials",
    "retry_after_s",
]

_log = logging.getLogger(__name__)

DEFAULT_BASE_URL: Final = "https://api.openai.com/v1"
DEFAULT_MODEL: Final = "gpt-4.1-mini"
HINTS_KEY: Final = "known_materials"
"""Key of the JSON object in the prompt that lists the hints (the simulator reads it)."""
RETRYABLE_STATUS: Final = frozenset({408, 409, 429})
"""Retried statuses besides every 5xx."""
MAX_NAME_CHARS: Final = 48
MAX_NAME_WORDS: Final = 6
_NAME_OK: Final = re.compile(r"^[\w][\w \-,.'()/&+]*$")
"""A material name is a short noun phrase ("light brown wood"): letters, digits,
spaces and a little punctuation. Anything else (quotes, braces, newlines, a
sentence) is not a material but text the image or a broken model put there,
and it would travel on as a segmentation prompt and into the next prompt's
hints; such an answer is rejected."""

RESPONSE_SCHEMA: Final[dict[str, Any]] = {
    "type": "object",
    "properties": {
        "materials": {
            "type": "array",
            "description": "The dominant ground materials, most dominant first.",
            "items": {
                "type": "object",
                "properties": {
                    "name": {
                        "type": "string",
                        "description": "Short name of the ground material, e.g. 'grey concrete'.",
                    },
                    "mu": {
                        "type": "number",
                        "description": "Static friction coefficient of a rubber wheel on it.",
                    },
                    "confidence": {
                        "type": "number",
                        "description": "Confidence in the name and mu, 0 to 1.",
                    },
                },
                "required": ["name", "mu", "confidence"],
                "additionalProperties": False,
            },
        }
    },
    "required": ["materials"],
    "additionalProperties": False,
}
"""The answer's JSON schema (strict: every property required, nothing else)."""


@dataclass(frozen=True, kw_only=True, slots=True)
class VLMClientStats:
    """Counters of one :class:`OpenAIVLM` since it was created.

    Attributes:
        requests: HTTP attempts made (retries included).
        retries: attempts that were retries.
        answers: recognize calls that returned an answer.
        failures: recognize calls that raised.
        last_latency_s: wall time of the last successful call, seconds.
        timeouts: attempts that got no answer in time.
        timeout_s: the timeout the next attempt will use, seconds.
    """

    requests: int
    retries: int
    answers: int
    failures: int
    last_latency_s: float | None
    timeouts: int = 0
    timeout_s: float | None = None


class InsecureKeyError(ValueError):
    """An API key would go over plain http to another host; the message says how to fix it."""


def is_loopback_url(url: str) -> bool:
    """True when ``url``'s host is this machine (``localhost``, 127.0.0.0/8, ``::1``)."""
    host = httpx.URL(url).host
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def build_prompt(*, max_materials: int, mu_max: float, hints: Sequence[MaterialGuess]) -> str:
    """The instruction text; known materials follow as a ``{"known_materials": [...]}`` line."""
    text = (
        f"Name the {max_materials} most dominant ground materials in this image: the "
        "surfaces a wheeled robot would drive on, not walls, sky or objects (fewer if "
        f"fewer are visible). For each, give the static friction coefficient mu of a "
        f"rubber wheel on it (0 to {mu_max:g}) and your confidence (0 to 1)."
    )
    if hints:
        known = [{"name": h.name, "mu": round(h.mu, 3)} for h in hints]
        text += (
            "\nThese materials were seen earlier, with the friction coefficients given "
            "for them then:\n"
            + json.dumps({HINTS_KEY: known})
            + "\nIf one of them is in this image, reuse exactly the same name and mu for it."
        )
    return text + '\nAnswer as JSON: {"materials": [{"name": ..., "mu": ..., "confidence": ...}]}'


def encode_jpeg(rgb: npt.NDArray[np.uint8], *, quality: int = 85) -> bytes:
    """JPEG bytes of an ``(H, W, 3) uint8`` RGB image."""
    check_rgb(rgb)
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)  # OpenCV encodes BGR
    ok, buf = cv2.imencode(".jpg", bgr, [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:
        msg = f"OpenCV could not JPEG-encode an image of shape {rgb.shape}"
        raise ValueError(msg)
    return bytes(buf.tobytes())


def _strip_code_fence(content: str) -> str:
    # Servers that ignore response_format (Ollama without `format`) like to
    # wrap JSON in a markdown fence.
    s = content.strip()
    if s.startswith("```"):
        s = s.split("\n", 1)[1] if "\n" in s else ""
        s = s.removesuffix("```").strip()
    return s


def _number(value: object) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value)


def parse_materials(
    content: str, *, max_materials: int, mu_max: float
) -> tuple[MaterialGuess, ...]:
    """Validate the model's JSON answer and turn it into guesses.

    Raises:
        VLMResponseError: not JSON, not ``{"materials": [...]}``, no or more than
            ``max_materials`` materials, an empty name or one that is not a
            short material name (see ``MAX_NAME_CHARS``), ``mu`` outside
            ``[0, mu_max]`` or a confidence outside ``[0, 1]``.
    """
    try:
        data = json.loads(_strip_code_fence(content))
    except json.JSONDecodeError:
        msg = f"answer is not JSON: {content[:120]!r}"
        raise VLMResponseError(msg) from None
    if not isinstance(data, dict) or not isinstance(data.get("materials"), list):
        msg = f'answer is not {{"materials": [...]}}: {content[:120]!r}'
        raise VLMResponseError(msg)
    items: list[object] = data["materials"]
    if not 1 <= len(items) <= max_materials:
        msg = f"answer names {len(items)} materials, expected 1 to {max_materials}"
        raise VLMResponseError(msg)
    out: list[MaterialGuess] = []
    for i, item in enumerate(items):
        if not isinstance(item, dict):
            msg = f"material {i} is not an object: {item!r}"
            raise VLMResponseError(msg)
        name = item.get("name")
        if not isinstance(name, str) or not name.strip():
            msg = f"material {i} has no name: {item!r}"
            raise VLMResponseError(msg)
        clean = name.strip()
        if (
            len(clean) > MAX_NAME_CHARS
            or len(clean.split()) > MAX_NAME_WORDS
            or not _NAME_OK.match(clean)
        ):
            msg = (
                f"material {i}: {clean[:60]!r} is not a material name (at most "
                f"{MAX_NAME_WORDS} words, {MAX_NAME_CHARS} characters, no quotes or markup)"
            )
            raise VLMResponseError(msg)
        mu = _number(item.get("mu"))
        if mu is None or not math.isfinite(mu) or not 0.0 <= mu <= mu_max:
            msg = f"material {i} ({name!r}): mu {item.get('mu')!r} is outside [0, {mu_max:g}]"
            raise VLMResponseError(msg)
        raw_conf = item.get("confidence")
        conf = _number(raw_conf)
        # Strict servers always send a confidence; lenient ones may omit it.
        if raw_conf is not None and (conf is None or not 0.0 <= conf <= 1.0):
            msg = f"material {i} ({name!r}): confidence {raw_conf!r} is outside [0, 1]"
            raise VLMResponseError(msg)
        out.append(MaterialGuess(name=name, mu=mu, confidence=conf))
    return tuple(out)


def retry_after_s(headers: Mapping[str, str], *, now: float | None = None) -> float | None:
    """Seconds the server asks to wait: ``retry-after-ms``, else ``retry-after``.

    ``retry-after`` may be seconds or an HTTP date; None when neither header
    is present or readable.
    """
    lower = {k.lower(): v for k, v in headers.items()}
    if (ms := lower.get("retry-after-ms")) is not None:
        try:
            return float(ms) / 1000.0
        except ValueError:
            pass
    if (ra := lower.get("retry-after")) is not None:
        try:
            return float(ra)
        except ValueError:
            pass
        try:
            when = email.utils.parsedate_to_datetime(ra)
        except (TypeError, ValueError):
            return None
        if when.tzinfo is None:  # an HTTP date is GMT by definition
            when = when.replace(tzinfo=UTC)
        return when.timestamp() - (time.time() if now is None else now)
    return None


def backoff_delay(attempt: int, *, base_s: float, cap_s: float, jitter: float) -> float:
    """Exponential backoff before retry ``attempt`` (0 = first retry), seconds.

    ``min(cap_s, base_s * 2**attempt)`` scaled down by up to 25 % with
    ``jitter`` in ``[0, 1)`` (the OpenAI client's rule), so clients that failed
    together do not retry together.
    """
    return min(cap_s, base_s * 2.0 ** min(attempt, 30)) * (1.0 - 0.25 * jitter)


def _error_info(resp: httpx.Response) -> tuple[str | None, str]:
    """``(code, message)`` of an OpenAI-style error body, tolerating anything else."""
    # Servers echo the key they were sent ("Incorrect API key provided: sk-..."):
    # what they say is redacted before it becomes an error message.
    try:
        err = resp.json().get("error")
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        return None, redact(resp.text[:200])
    if not isinstance(err, dict):
        return None, redact(resp.text[:200])
    code = err.get("code") or err.get("type")
    return (str(code) if code is not None else None), redact(str(err.get("message", "")))


class OpenAIVLM:
    """A :class:`~workers.perception.protocols.MaterialRecognizer` over Chat Completions.

    Args:
        base_url: API root, e.g. ``http://127.0.0.1:8000/v1``.
        api_key: bearer token; None: the variable ``api_key_env`` names.
        api_key_env: environment variable holding the key (None: none); unset
            means no key is sent (local servers), with no fallback.
        allow_insecure_key: allow a key over plain http to a non-loopback host.
        model: model name sent with each request.
        timeout_s: per-attempt timeout (connect, read, write, pool), seconds;
            with ``timeout_max_s`` the first attempt's, before any latency is known.
        timeout_min_s, timeout_max_s: bounds of the adaptive timeout, seconds;
            ``timeout_max_s=None`` keeps the timeout fixed at ``timeout_s``.
        timeout_factor: adaptive timeout = factor x p90 of recent latencies.
        max_retries: retries after the first attempt.
        jpeg_quality: quality of the JPEG sent, 1..100.
        max_materials: materials asked for; more in an answer is an error.
        mu_max: largest acceptable mu (the map's mu_max, 1.5 in the paper).
        backoff_base_s, backoff_cap_s: exponential backoff, seconds.
        max_retry_after_s: a server's retry advice longer than this is ignored
            in favour of the backoff (as the OpenAI client does).
        temperature, max_completion_tokens: sent when not None.
        transport: httpx transport seam (``httpx.MockTransport`` in tests);
            None for the real network.
        trust_env: let httpx read proxy settings from the environment.
        seed: seed of the backoff jitter.
    """

    def __init__(
        self,
        *,
        base_url: str = DEFAULT_BASE_URL,
        api_key: str | None = None,
        api_key_env: str | None = "OPENAI_API_KEY",
        allow_insecure_key: bool = False,
        model: str = DEFAULT_MODEL,
        timeout_s: float = 30.0,
        timeout_min_s: float | None = None,
        timeout_max_s: float | None = None,
        timeout_factor: float = 2.0,
        timeout_window: int = 20,
        max_retries: int = 2,
        jpeg_quality: int = 85,
        max_materials: int = 3,
        mu_max: float = 1.5,
        backoff_base_s: float = 0.5,
        backoff_cap_s: float = 8.0,
        max_retry_after_s: float = 60.0,
        temperature: float | None = None,
        max_completion_tokens: int | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
        trust_env: bool = True,
        seed: int | None = None,
    ) -> None:
        if not base_url.startswith(("http://", "https://")):
            msg = f"base_url must be an http(s) URL, got {base_url!r}"
            raise ValueError(msg)
        if not model.strip():
            msg = "model must be a non-empty name"
            raise ValueError(msg)
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            msg = f"timeout_s must be > 0, got {timeout_s}"
            raise ValueError(msg)
        if max_retries < 0:
            msg = f"max_retries must be >= 0, got {max_retries}"
            raise ValueError(msg)
        if not 1 <= jpeg_quality <= 100:
            msg = f"jpeg_quality must be in [1, 100], got {jpeg_quality}"
            raise ValueError(msg)
        if max_materials < 1:
            msg = f"max_materials must be >= 1, got {max_materials}"
            raise ValueError(msg)
        if not (math.isfinite(mu_max) and mu_max > 0):
            msg = f"mu_max must be > 0, got {mu_max}"
            raise ValueError(msg)
        if not (0 <= backoff_base_s <= backoff_cap_s):
            msg = (
                f"need 0 <= backoff_base_s <= backoff_cap_s, got {backoff_base_s}, {backoff_cap_s}"
            )
            raise ValueError(msg)
        self.base_url = base_url.rstrip("/")
        self.model = model
        self.timeout_s = float(timeout_s)
        self.max_retries = int(max_retries)
        self.jpeg_quality = int(jpeg_quality)
        self.max_materials = int(max_materials)
        self.mu_max = float(mu_max)
        self.backoff_base_s = float(backoff_base_s)
        self.backoff_cap_s = float(backoff_cap_s)
        self.max_retry_after_s = float(max_retry_after_s)
        self.temperature = temperature
        self.max_completion_tokens = max_completion_tokens
        if timeout_max_s is None:
            # Fixed: floor = ceiling = timeout_s.
            self._timeout = AdaptiveTimeout(
                initial_s=self.timeout_s, floor_s=self.timeout_s, ceiling_s=self.timeout_s
            )
        else:
            floor = min(self.timeout_s, timeout_max_s) if timeout_min_s is None else timeout_min_s
            self._timeout = AdaptiveTimeout(
                initial_s=self.timeout_s, floor_s=floor, ceiling_s=timeout_max_s,
                factor=timeout_factor, window=timeout_window,
            )  # fmt: skip
        key = api_key
        source = "api_key"
        if key is None and api_key_env:
            key = os.environ.get(api_key_env) or None
            source = f"${api_key_env}"
        plain = self.base_url.startswith("http://") and not is_loopback_url(self.base_url)
        if key and plain and not allow_insecure_key:
            host = httpx.URL(self.base_url).host
            msg = (
                f"refusing to send the API key ({source}) over plain http to {host!r}: "
                "it would cross the network unencrypted. Use an https:// base_url, "
                "or set vlm.allow_insecure_key = true for a trusted link"
            )
            raise InsecureKeyError(msg)
        headers = {"User-Agent": "travmap/0.1"}
        if key:
            register_secret(key)
            headers["Authorization"] = f"Bearer {key}"
        self._client = httpx.AsyncClient(
            base_url=self.base_url + "/",
            headers=headers,
            timeout=httpx.Timeout(self.timeout_s),
            transport=transport,
            trust_env=trust_env,
        )
        self._rng = random.Random(seed)
        self._closed = False
        self._requests = 0
        self._retries = 0
        self._answers = 0
        self._failures = 0
        self._timeouts = 0
        self._last_latency_s: float | None = None

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        """Close the HTTP connections; later calls raise VLMError."""
        if not self._closed:
            self._closed = True
            await self._client.aclose()

    def stats(self) -> VLMClientStats:
        """A snapshot of the counters."""
        return VLMClientStats(
            requests=self._requests,
            retries=self._retries,
            answers=self._answers,
            failures=self._failures,
            last_latency_s=self._last_latency_s,
            timeouts=self._timeouts,
            timeout_s=self._timeout.current_s(),
        )

    def request_body(
        self, rgb: npt.NDArray[np.uint8], hints: Sequence[MaterialGuess] = ()
    ) -> dict[str, Any]:
        """The JSON body of the Chat Completions request for ``rgb``."""
        jpeg = encode_jpeg(rgb, quality=self.jpeg_quality)
        url = "data:image/jpeg;base64," + base64.b64encode(jpeg).decode("ascii")
        text = build_prompt(max_materials=self.max_materials, mu_max=self.mu_max, hints=hints)
        body: dict[str, Any] = {
            "model": self.model,
            "messages": [
                {
                    "role": "user",
                    "content": [
                        {"type": "text", "text": text},
                        {"type": "image_url", "image_url": {"url": url}},
                    ],
                }
            ],
            "response_format": {
                "type": "json_schema",
                "json_schema": {
                    "name": "ground_materials",
                    "strict": True,
                    "schema": RESPONSE_SCHEMA,
                },
            },
        }
        if self.temperature is not None:
            body["temperature"] = self.temperature
        if self.max_completion_tokens is not None:
            body["max_completion_tokens"] = self.max_completion_tokens
        return body

    async def recognize(
        self, rgb: npt.NDArray[np.uint8], *, hints: Sequence[MaterialGuess] = ()
    ) -> MaterialAnswer:
        """Ask the model for the dominant ground materials of ``rgb``.

        Args:
            rgb: ``(H, W, 3) uint8`` RGB image (JPEG-encoded on the loop
                thread: ~3 ms for 848x480).
            hints: known materials; the prompt asks to reuse their names and mu.

        Returns:
            The answer; ``latency_s`` covers every attempt and wait.

        Raises:
            ValueError: ``rgb`` is not an RGB image.
            VLMResponseError: malformed, refused or truncated answer.
            VLMQuotaExceeded: 429 ``insufficient_quota`` (never retried).
            VLMRateLimited: 429 after the retries.
            VLMTimeout: no answer in ``timeout_s`` on every attempt.
            VLMError: any other HTTP or connection failure.
        """
        check_rgb(rgb)
        if self._closed:
            msg = "OpenAIVLM is closed"
            raise VLMError(msg)
        # JPEG + base64 of the frame in a worker thread: on the event loop it held up
        # the service's scan path for ~10 ms per request (issue 22).
        body = await asyncio.to_thread(self.request_body, rgb, hints)
        t0 = time.monotonic()
        try:
            resp = await self._post(body)
            materials, model = self._parse(resp)
        except VLMError:
            self._failures += 1
            raise
        latency = time.monotonic() - t0
        self._answers += 1
        self._last_latency_s = latency
        return MaterialAnswer(materials=materials, latency_s=latency, model=model)

    def _retry_delay(self, attempt: int, resp: httpx.Response | None) -> float:
        if resp is not None:
            advised = retry_after_s(resp.headers)
            if advised is not None and 0.0 <= advised <= self.max_retry_after_s:
                return advised
        return backoff_delay(
            attempt, base_s=self.backoff_base_s, cap_s=self.backoff_cap_s, jitter=self._rng.random()
        )

    async def _post(self, body: dict[str, Any]) -> httpx.Response:
        url = f"{self.base_url}/chat/completions"
        attempt = 0
        while True:
            self._requests += 1
            resp: httpx.Response | None = None
            failure: VLMError
            retry = True  # timeouts and connection errors are worth another try
            timeout = self._timeout.current_s()
            t0 = time.monotonic()
            try:
                # Connecting is not the model's work: a long adaptive timeout must not
                # make an unreachable host hang that long.
                answer = await self._client.post(
                    "chat/completions",
                    json=body,
                    timeout=httpx.Timeout(timeout, connect=min(timeout, self.timeout_s)),
                )
            except httpx.TimeoutException:
                self._timeouts += 1
                self._timeout.timed_out(time.monotonic() - t0)
                failure = VLMTimeout(
                    f"no answer from {url} within {timeout:g} s after {attempt + 1} attempt(s)"
                )
            except httpx.TransportError as exc:
                failure = VLMError(f"cannot reach {url}: {type(exc).__name__}: {exc}")
            except RuntimeError as exc:  # httpx: the client was closed underneath us
                raise VLMError(f"cannot send to {url}: {exc}") from None
            else:
                self._timeout.observe(time.monotonic() - t0)
                if answer.is_success:
                    return answer
                resp = answer
                failure, retry = self._status_failure(answer, url, attempt)
            if not retry or attempt >= self.max_retries:
                raise failure
            delay = self._retry_delay(attempt, resp)
            _log.info("VLM attempt %d failed (%s); retrying in %.2f s", attempt + 1, failure, delay)
            await asyncio.sleep(delay)
            attempt += 1
            self._retries += 1

    def _status_failure(
        self, resp: httpx.Response, url: str, attempt: int
    ) -> tuple[VLMError, bool]:
        status = resp.status_code
        code, message = _error_info(resp)
        retry = status in RETRYABLE_STATUS or status >= 500
        should = resp.headers.get("x-should-retry")
        if should in {"true", "false"}:
            retry = should == "true"
        text = (
            f"{url} answered HTTP {status}"
            + (f" ({code})" if code else "")
            + f": {message} after {attempt + 1} attempt(s)"
        )
        failure: VLMError
        if status == 429 and code == "insufficient_quota":
            return VLMQuotaExceeded(text, status=status), False
        if status == 429:
            failure = VLMRateLimited(text, status=status, retry_after_s=retry_after_s(resp.headers))
        elif status == 408:
            failure = VLMTimeout(text, status=status)
        else:
            failure = VLMError(text, status=status)
        return failure, retry

    def _parse(self, resp: httpx.Response) -> tuple[tuple[MaterialGuess, ...], str]:
        try:
            data = resp.json()
        except (json.JSONDecodeError, UnicodeDecodeError):
            msg = f"response body is not JSON: {redact(resp.text[:120])!r}"
            raise VLMResponseError(msg, status=resp.status_code) from None
        choices = data.get("choices") if isinstance(data, dict) else None
        if not isinstance(choices, list) or not choices or not isinstance(choices[0], dict):
            msg = f"response has no choices: {redact(resp.text[:120])!r}"
            raise VLMResponseError(msg, status=resp.status_code)
        choice = choices[0]
        message = choice.get("message")
        if not isinstance(message, dict):
            msg = f"choice has no message: {choice!r}"
            raise VLMResponseError(msg, status=resp.status_code)
        if message.get("refusal"):
            msg = f"model refused: {message['refusal']!r}"
            raise VLMResponseError(msg, status=resp.status_code)
        finish = choice.get("finish_reason")
        if finish in {"length", "content_filter"}:
            msg = f"answer cut off (finish_reason {finish!r})"
            raise VLMResponseError(msg, status=resp.status_code)
        content = message.get("content")
        if not isinstance(content, str):
            msg = f"message has no text content: {message!r}"
            raise VLMResponseError(msg, status=resp.status_code)
        materials = parse_materials(content, max_materials=self.max_materials, mu_max=self.mu_max)
        model = data.get("model")
        return materials, model if isinstance(model, str) and model else self.model
