"""``travmap serve``'s VLM client as configured: which key goes where, over real HTTP."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import numpy as np
import pytest

from service.cli.serve import vlm_client
from service.runtime.config import ServiceConfig
from workers.perception.openai_vlm import InsecureKeyError

ANSWER = {
    "id": "x", "object": "chat.completion", "created": 1, "model": "m",
    "choices": [{"index": 0, "finish_reason": "stop", "message": {
        "role": "assistant",
        "content": json.dumps({"materials": [{"name": "snow", "mu": 0.2, "confidence": 0.9}]}),
    }}],
}  # fmt: skip


class _Recorder(BaseHTTPRequestHandler):
    seen: list[str | None]

    def do_POST(self) -> None:
        self.rfile.read(int(self.headers.get("content-length", "0")))
        type(self).seen.append(self.headers.get("authorization"))
        body = json.dumps(ANSWER).encode()
        self.send_response(200)
        self.send_header("content-type", "application/json")
        self.send_header("content-length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: Any) -> None:
        pass


@pytest.fixture
def recorder() -> Iterator[tuple[str, list[str | None]]]:
    seen: list[str | None] = []
    handler = type("H", (_Recorder,), {"seen": seen})
    srv = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    t = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    t.start()
    try:
        yield f"http://127.0.0.1:{srv.server_address[1]}/v1", seen
    finally:
        srv.shutdown()
        srv.server_close()


async def test_unset_key_variable_sends_no_key_even_with_openai_api_key_set(
    recorder: tuple[str, list[str | None]], monkeypatch: pytest.MonkeyPatch
) -> None:
    url, seen = recorder
    monkeypatch.setenv("OPENAI_API_KEY", "sk-openai-account")
    monkeypatch.delenv("TRAVMAP_VLM_API_KEY", raising=False)
    cfg = ServiceConfig().replace(vlm={"base_url": url, "api_key_env": "TRAVMAP_VLM_API_KEY"})
    rgb = np.full((48, 64, 3), 200, np.uint8)
    vlm = vlm_client(cfg)
    try:
        await vlm.recognize(rgb)
    finally:
        await vlm.aclose()
    monkeypatch.setenv("TRAVMAP_VLM_API_KEY", "sk-vllm")
    vlm = vlm_client(cfg)
    try:
        await vlm.recognize(rgb)
    finally:
        await vlm.aclose()
    assert seen == [None, "Bearer sk-vllm"]


def test_a_key_over_plain_http_to_another_host_is_refused_unless_allowed(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("TRAVMAP_VLM_API_KEY", "sk-vllm")
    vlm = {"base_url": "http://gpu.travmap.example:8000/v1", "api_key_env": "TRAVMAP_VLM_API_KEY"}
    with pytest.raises(InsecureKeyError, match=r"\$TRAVMAP_VLM_API_KEY.*gpu\.travmap\.example"):
        vlm_client(ServiceConfig().replace(vlm=vlm))
    assert vlm_client(ServiceConfig().replace(vlm={**vlm, "allow_insecure_key": True}))
    monkeypatch.delenv("TRAVMAP_VLM_API_KEY")
    assert vlm_client(ServiceConfig().replace(vlm=vlm))  # no key: nothing to leak


def test_timeout_settings_are_validated() -> None:
    from service.runtime.config import ConfigError

    with pytest.raises(ConfigError, match="timeout_min_s"):
        ServiceConfig().replace(vlm={"timeout_min_s": 50.0, "timeout_max_s": 10.0})
    with pytest.raises(ConfigError, match="timeout_s"):
        ServiceConfig().replace(vlm={"timeout_s": 200.0})
    cfg = ServiceConfig().replace(vlm={"timeout_s": 20.0, "timeout_max_s": 90.0})
    assert vlm_client(cfg).stats().timeout_s == 20.0
