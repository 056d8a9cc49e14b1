"""The monitor outlives the service: ``travmap serve`` is stopped and started again under it.

A router (this process, as on the robot), the real service as a subprocess
client of it, and the monitor with its web page on a third session. A
WebSocket client stays connected to the page's socket all along, as a
browser would.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import os
import signal
import subprocess
import sys
from typing import Any

import pytest

from service.cli.demo import free_port
from service.cli.monitor import MonitorOptions, MonitorState, run_monitor
from service.runtime.bus import Bus, BusConfig
from service.runtime.keys import Keys

#: The service's health period here, s (default 1): the first service's six reports
#: take 1.5 s, not 6. The monitor's thresholds (silent after 3 s) are its own.
HEALTH_PERIOD_S = "0.25"


def _serve(ep: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "service", "serve", "--zenoh-mode", "client", "--zenoh-connect", ep],
        env=dict(
            os.environ, PYTHONUNBUFFERED="1", TRAVMAP_SERVICE__HEALTH_PERIOD_S=HEALTH_PERIOD_S
        ),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.mark.timeout(120)
async def test_monitor_survives_the_service_restarting_and_shows_it() -> None:
    from websockets.asyncio.client import connect

    ep = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys()
    out, stop = io.StringIO(), asyncio.Event()
    state = MonitorState(keys=keys)
    got: asyncio.Future[dict[str, str]] = asyncio.get_running_loop().create_future()
    async with Bus.open(BusConfig(mode="router", listen=(ep,), shared_memory=False)):
        monitor = asyncio.create_task(
            run_monitor(
                BusConfig(mode="client", connect=(ep,), shared_memory=False), keys,
                MonitorOptions(interval_s=0.2, web=("127.0.0.1", 0)), out=out, stop=stop,
                ready=got.set_result, state=state,
            )
        )  # fmt: skip
        url = (await asyncio.wait_for(got, 20.0))["web page"]
        ws_url = url.replace("http://", "ws://") + "ws"
        health: list[dict[str, Any]] = []
        arrived = asyncio.Event()
        proc = _serve(ep)
        try:
            async with connect(ws_url) as ws:

                async def read() -> None:
                    async for msg in ws:
                        if isinstance(msg, str) and json.loads(msg)["type"] == "health":
                            health.append(json.loads(msg))
                            arrived.set()

                reader = asyncio.create_task(read())

                async def until(pred: Any, timeout_s: float) -> dict[str, Any]:
                    async def poll() -> dict[str, Any]:
                        while not (health and pred(health[-1])):
                            arrived.clear()
                            await arrived.wait()
                        return health[-1]

                    return await asyncio.wait_for(poll(), timeout_s)

                # A restart shows as counters going back: let the first service count a
                # while (its health reports sent), so that the second one starts below it.
                sent = f"bus_{keys.health('travmap')}:sent"
                first = await until(
                    lambda h: (
                        h["service"] == "up" and h["nodes"]["travmap"]["counters"].get(sent, 0) >= 6
                    ),
                    40.0,
                )
                assert first["restarts"] == 0

                _stop(proc)
                await until(lambda h: h["service"] == "silent", 10.0)
                await asyncio.sleep(0.5)  # a status line or two
                assert "service SILENT" in out.getvalue().splitlines()[-1]

                proc = _serve(ep)
                back = await until(lambda h: h["service"] == "up" and h["restarts"] == 1, 30.0)
                assert back["nodes"]["travmap"]["age_s"] < 3.0
                assert not reader.done()  # the page's socket stayed open throughout
                await asyncio.sleep(0.5)
                assert "restarts 1" in out.getvalue().splitlines()[-1]
                reader.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await reader
        finally:
            _stop(proc)
            stop.set()
            assert await asyncio.wait_for(monitor, 10.0) == 0
    assert state.live is not None
    assert state.live.restarts == 1
