"""Headless Chromium over the DevTools protocol: load the live page, look at it, hover it.

For the page's tests and ``travmap bench live``: Debian's ``chromium``
(``apt-get install chromium``), started with ``--remote-debugging-port=0``;
the port is read from its ``DevTools listening on ws://...`` line, so no
port is guessed. Commands go over a ``websockets`` client to the page
target. Nothing here is needed to *run* the monitor. The browser ends with
the process that launched it, even one killed with SIGKILL
(``PR_SET_PDEATHSIG``, :func:`service.runtime.children.pdeathsig_preexec`).
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import itertools
import json
import re
import shutil
import signal
import tempfile
from collections.abc import AsyncIterator
from typing import Any, Final

from service.runtime.children import pdeathsig_preexec

__all__ = ["Chromium", "ChromiumError", "find_chromium"]

_CANDIDATES: Final = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
_LISTENING: Final = re.compile(rb"DevTools listening on (ws://\S+)")


class ChromiumError(Exception):
    """Chromium could not be started or did not answer; the message says what it printed."""


def find_chromium() -> str | None:
    """The path of a Chromium-like browser on PATH, or None."""
    for name in _CANDIDATES:
        path = shutil.which(name)
        if path:
            return path
    return None


class Chromium:
    """One headless browser with one page; use :meth:`launch` (an async context manager)."""

    def __init__(self, proc: asyncio.subprocess.Process, ws: Any, drain: asyncio.Task[None]):
        self._proc = proc
        self._ws = ws
        self._drain = drain
        self._ids = itertools.count(1)

    @classmethod
    @contextlib.asynccontextmanager
    async def launch(
        cls, *, width: int = 1280, height: int = 800, binary: str | None = None
    ) -> AsyncIterator[Chromium]:
        """Start the browser on about:blank and connect to its page."""
        import httpx
        from websockets.asyncio.client import connect

        exe = binary or find_chromium()
        if exe is None:
            msg = "no chromium on PATH (Debian: apt-get install chromium)"
            raise ChromiumError(msg)
        with tempfile.TemporaryDirectory(prefix="travmap-chromium-") as profile:
            proc = await asyncio.create_subprocess_exec(
                exe, "--headless=new", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                "--disable-dev-shm-usage", "--no-first-run", "--mute-audio",
                "--remote-debugging-port=0", "--remote-debugging-address=127.0.0.1",
                f"--user-data-dir={profile}", f"--window-size={width},{height}", "about:blank",
                stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE,
                # A parent killed hard (SIGKILL, OOM) runs no finally: the kernel ends
                # the browser (and the browser its renderers) instead.
                preexec_fn=pdeathsig_preexec(signal.SIGTERM),
            )  # fmt: skip
            assert proc.stderr is not None
            seen: list[bytes] = []
            try:
                browser_ws = await asyncio.wait_for(_devtools_url(proc.stderr, seen), 30.0)
            except (TimeoutError, ChromiumError):
                proc.kill()
                await proc.wait()
                text = b"".join(seen).decode(errors="replace")[-2000:]
                msg = f"chromium did not start its DevTools server:\n{text}"
                raise ChromiumError(msg) from None
            drain = asyncio.create_task(_drain(proc.stderr))
            port = browser_ws.split(":")[2].split("/")[0]
            try:
                async with httpx.AsyncClient() as http:
                    targets = (await http.get(f"http://127.0.0.1:{port}/json/list")).json()
                page = next(t for t in targets if t.get("type") == "page")
                async with connect(page["webSocketDebuggerUrl"], max_size=2**27) as ws:
                    browser = cls(proc, ws, drain)
                    await browser.send("Page.enable")
                    await browser.send("Runtime.enable")
                    await browser.send(
                        "Emulation.setDeviceMetricsOverride",
                        {"width": width, "height": height, "deviceScaleFactor": 1,
                         "mobile": False},
                    )  # fmt: skip
                    yield browser
            finally:
                drain.cancel()
                if proc.returncode is None:
                    proc.terminate()
                    try:
                        await asyncio.wait_for(proc.wait(), 5.0)
                    except TimeoutError:
                        proc.kill()
                        await proc.wait()

    async def send(self, method: str, params: dict[str, Any] | None = None) -> dict[str, Any]:
        """One DevTools command; its result (events on the way are skipped)."""
        mid = next(self._ids)
        await self._ws.send(json.dumps({"id": mid, "method": method, "params": params or {}}))
        while True:
            msg = json.loads(await self._ws.recv())
            if msg.get("id") == mid:
                if "error" in msg:
                    text = f"{method}: {msg['error'].get('message')}"
                    raise ChromiumError(text)
                result: dict[str, Any] = msg.get("result", {})
                return result

    async def goto(self, url: str) -> None:
        await self.send("Page.navigate", {"url": url})

    async def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (promises awaited)."""
        r = await self.send(
            "Runtime.evaluate",
            {"expression": expression, "returnByValue": True, "awaitPromise": True},
        )
        if "exceptionDetails" in r:
            text = r["exceptionDetails"].get("exception", {}).get("description") or str(r)
            raise ChromiumError(f"javascript failed: {text}")
        return r.get("result", {}).get("value")

    async def wait_for(self, expression: str, *, timeout_s: float = 10.0) -> Any:
        """Poll ``expression`` until it is truthy; its value. TimeoutError otherwise.

        A JavaScript error counts as "not yet" (the page may still be loading).
        """
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        last = ""
        while True:
            try:
                value = await self.evaluate(expression)
            except ChromiumError as exc:
                value, last = None, f" (last: {exc})"
            if value:
                return value
            if loop.time() > deadline:
                msg = f"page never satisfied {expression!r} within {timeout_s:g} s{last}"
                raise TimeoutError(msg)
            await asyncio.sleep(0.05)

    async def screenshot(self) -> bytes:
        """The viewport as PNG bytes."""
        r = await self.send("Page.captureScreenshot", {"format": "png"})
        return base64.b64decode(r["data"])

    async def mouse_move(self, x: float, y: float) -> None:
        """Move the mouse to CSS pixel (x, y) of the viewport (fires mousemove)."""
        await self.send("Input.dispatchMouseEvent", {"type": "mouseMoved", "x": x, "y": y})

    async def click(self, x: float, y: float, *, shift: bool = False) -> None:
        """A left click at CSS pixel (x, y) (press and release: fires click), with Shift held
        when ``shift`` (DevTools' modifier bit 8)."""
        base = {"x": x, "y": y, "button": "left", "clickCount": 1, "modifiers": 8 if shift else 0}
        for kind in ("mousePressed", "mouseReleased"):
            await self.send("Input.dispatchMouseEvent", {"type": kind, **base})


async def _devtools_url(stream: asyncio.StreamReader, seen: list[bytes]) -> str:
    while True:
        line = await stream.readline()
        if not line:
            msg = "chromium exited"
            raise ChromiumError(msg)
        seen.append(line)
        m = _LISTENING.search(line)
        if m:
            return m.group(1).decode()


async def _drain(stream: asyncio.StreamReader) -> None:
    # Chromium writes warnings to stderr all along; a full pipe would block it.
    while await stream.read(65536):
        pass
