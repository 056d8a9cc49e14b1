"""The VLM behind the bus: a real recognize worker process, the real VLM simulator over HTTP.

The worker (``travmap worker recognize --backend sim``) holds the HTTP link;
this process runs the simulator and the pool client. Every failure the
simulator can inject comes back through the bus as the same error class the
direct client raises, and the worker keeps serving.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from schemas.codec import decode
from schemas.messages import Health
from service.perception.client import PoolRecognizer
from service.runtime.bus import Bus, BusConfig
from service.runtime.keys import Keys
from tests.conftest import eventually, free_tcp_port
from workers.perception.errors import (
    VLMError,
    VLMRateLimited,
    VLMResponseError,
    VLMTimeout,
)
from workers.perception.protocols import MaterialGuess
from workers.sim.frames import FrameRegistry, MaterialTable
from workers.sim.vlm_server import FaultPlan, VLMSimServer

TABLE = MaterialTable(
    names=("snow", "rubber"), friction=(0.2, 0.8), aliases=(("white snow",), ("rubber mat",))
)
SCRIPT = (
    "ok", "timeout", "429", "500", "malformed", "refusal", "too-many", "mu-range", "injection",
    "ok",
)  # fmt: skip
EXPECT: dict[str, tuple[type[Exception], str]] = {
    "timeout": (VLMTimeout, "no answer"),
    "429": (VLMRateLimited, "HTTP 429"),
    "500": (VLMError, "HTTP 500"),
    "malformed": (VLMResponseError, "not JSON"),
    "refusal": (VLMResponseError, "refused"),
    "too-many": (VLMResponseError, "names 5 materials"),
    "mu-range": (VLMResponseError, "outside"),
    "injection": (VLMResponseError, "not a material name"),
}


def _spawn(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "service", "worker", "recognize", *args]
    return subprocess.Popen(cmd, stdout=log.open("wb"), stderr=subprocess.STDOUT, env=env)


@pytest.mark.timeout(90)
async def test_every_vlm_failure_crosses_the_bus_as_its_own_error(tmp_path: Path) -> None:
    labels = np.zeros((60, 80), np.int16)
    labels[30:] = 1
    rgb = np.where(labels[..., None] == 0, 235, 40).astype(np.uint8).repeat(3, axis=2)
    registry = FrameRegistry()
    registry.register(1, rgb, labels)
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with VLMSimServer(
        registry, TABLE, latency_s=0.05, seed=0, faults=FaultPlan(script=SCRIPT, retry_after_s=0.1)
    ) as srv:
        env = dict(
            os.environ, PYTHONUNBUFFERED="1", TRAVMAP_VLM__TIMEOUT_S="0.5",
            TRAVMAP_VLM__MAX_RETRIES="0",
        )  # fmt: skip
        proc = _spawn(
            ["--backend", "sim", "--vlm-url", srv.url, "--name", "vlm0", "--zenoh-connect", ep],
            env, tmp_path / "worker.log",
        )  # fmt: skip
        try:
            async with Bus.open(BusConfig(listen=(ep,), shared_memory=False)) as bus:
                keys = Keys()
                health = bus.subscribe(keys.health("vlm0"), maxsize=2)
                client = PoolRecognizer(bus, keys, timeout_s=5.0)
                client.start()
                assert await eventually(lambda: client.workers_alive == 1, timeout_s=30.0), (
                    tmp_path / "worker.log"
                ).read_text()
                seen: dict[str, str] = {}
                for fault in SCRIPT:
                    if fault == "ok":
                        answer = await client.recognize(
                            rgb, hints=[MaterialGuess(name="white snow", mu=0.2)]
                        )
                        assert answer.materials[0].name == "white snow"  # the hint was reused
                        assert answer.materials[0].mu == 0.2
                        continue
                    cls, match = EXPECT[fault]
                    with pytest.raises(cls, match=match) as info:
                        await client.recognize(rgb)
                    seen[fault] = type(info.value).__name__
                assert client.requests_per_worker == {"vlm0": 2}
                assert client.retries == 0  # VLM errors are not retried on another worker
                assert srv.stats().requests == len(SCRIPT)
                h = decode((await health.get()).payload, Health)
                # Reports come every second: wait for one after the last request.
                while h.counters["errors"] + h.counters["served"] < len(SCRIPT):
                    h = decode((await health.get()).payload, Health)
                assert h.counters["served"] == 2
                assert h.counters["errors"] == len(EXPECT)
                await client.aclose()
        finally:
            proc.send_signal(signal.SIGINT)
            rc = proc.wait(10)
    assert rc == 0, (tmp_path / "worker.log").read_text()
    assert seen["429"] == "VLMRateLimited"
    assert seen["timeout"] == "VLMTimeout"
