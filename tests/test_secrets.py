"""API keys never leave the process in text: not in errors, logs, tracebacks or config dumps.

A real loopback server plays a provider that echoes the key it was sent
("Incorrect API key provided: ..."), as OpenAI's does; every text the client
and the service produce around it is grepped for the key.
"""

from __future__ import annotations

import io
import json
import logging
import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from service import cli
from service.cli.serve import read_api_key_file, vlm_client
from service.runtime.config import ServiceConfig
from workers.perception.errors import VLMError
from workers.secrets import REDACTED, RedactingFilter, redact, register_secret

KEY = "sk-test-" + "a1b2c3d4e5f6" * 3


class _Echo(BaseHTTPRequestHandler):
    def do_POST(self) -> None:
        self.rfile.read(int(self.headers.get("content-length", 0)))
        auth = self.headers.get("authorization", "")
        body = json.dumps(
            {"error": {"message": f"Incorrect API key provided: {auth}", "code": "invalid_api_key"}}
        ).encode()
        self.send_response(401)
        self.send_header("content-type", "application/json")
        self.send_header("content-length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: object) -> None:
        pass


@pytest.fixture
def echo_server() -> Iterator[str]:
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Echo)
    t = threading.Thread(target=server.serve_forever, daemon=True)
    t.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/v1"
    finally:
        server.shutdown()
        server.server_close()


def test_redaction_replaces_every_registered_secret() -> None:
    register_secret(KEY)
    register_secret("short")  # too short to be a secret worth redacting
    assert redact(f"a {KEY} b {KEY}") == f"a {REDACTED} b {REDACTED}"
    assert redact("short stays") == "short stays"


async def test_a_key_echoed_by_the_provider_reaches_no_error_or_log(
    echo_server: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TRAVMAP_TEST_KEY", KEY)
    cfg = ServiceConfig().replace(
        vlm={"base_url": echo_server, "api_key_env": "TRAVMAP_TEST_KEY", "max_retries": 0}
    )
    out = io.StringIO()
    handler = logging.StreamHandler(out)
    handler.addFilter(RedactingFilter())
    root = logging.getLogger()
    old_level = root.level
    root.addHandler(handler)
    root.setLevel(logging.DEBUG)  # httpx and httpcore included
    try:
        vlm = vlm_client(cfg)
        error: VLMError | None = None
        try:
            await vlm.recognize(np.zeros((8, 8, 3), np.uint8))
        except VLMError as exc:
            error = exc
            logging.getLogger("travmap.test").exception("VLM failed: %s (%r)", exc, exc)
        await vlm.aclose()
        logging.getLogger("travmap.test").warning("the key was %s", KEY)
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
    text = out.getvalue()
    assert error is not None, "a 401 must fail"
    assert "Incorrect API key provided" in str(error), "the provider's message is kept"
    assert KEY not in str(error)
    assert KEY not in repr(error)
    assert "Traceback" in text
    assert KEY not in text
    assert REDACTED in text


def test_the_cli_redacts_its_logs(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["config", "--print"]) == 0
    capsys.readouterr()
    handlers = logging.getLogger().handlers
    assert any(isinstance(f, RedactingFilter) for h in handlers for f in h.filters)


def test_the_config_dump_names_the_key_file_not_the_key(tmp_path: Path) -> None:
    key_file = tmp_path / "openai.key"
    key_file.write_text(KEY + "\n")
    env = {**os.environ, "TRAVMAP_VLM__API_KEY_FILE": str(key_file), "OPENAI_API_KEY": KEY}
    done = subprocess.run(
        [sys.executable, "-m", "service", "-vv", "config", "--print"],
        capture_output=True, text=True, env=env, check=True,
    )  # fmt: skip
    assert str(key_file) in done.stdout
    assert KEY not in done.stdout + done.stderr
    assert read_api_key_file(str(key_file)) == KEY


def test_a_key_file_that_cannot_be_read_is_named_not_shown(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"api_key_file .*nope.* cannot be read"):
        read_api_key_file(str(tmp_path / "nope"))
    empty = tmp_path / "empty"
    empty.write_text("  \n")
    with pytest.raises(ValueError, match="is empty"):
        read_api_key_file(str(empty))
