"""deploy/ proven by running it: the edge/cloud split on loopback, from the files.

Exactly the layout of deploy/README.md, each part its own process:

* the router: ``travmap router --config deploy/zenoh/router.json5``;
* the edge: ``travmap serve --config deploy/edge.toml`` (segmentation and the
  VLM through the bus, JPEG frames);
* the cloud: ``travmap worker segment`` and ``travmap worker recognize``, both
  ``--config deploy/cloud.toml``;
* and the simulated robot's sensors (``python -m service.sim_node``), with
  the VLM simulator standing in for vLLM on the cloud side.

Only the endpoints are rewritten at test time (``--listen``/``--zenoh-connect``
with a free port, as a deployment overrides them) and the friction cache
goes to a temporary folder (``TRAVMAP_CACHE__PATH``).
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from schemas.codec import decode
from schemas.messages import GridMap, Health
from service.bus import Bus, BusConfig
from service.keys import Keys
from tests.conftest import free_tcp_port
from tests.integration.test_service import SHORT_SCENE

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


class Procs:
    def __init__(self, log_dir: Path, env: dict[str, str]) -> None:
        self.log_dir = log_dir
        self.env = env
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str, *args: str) -> None:
        log = (self.log_dir / f"{name}.log").open("wb")
        self.procs[name] = subprocess.Popen(
            [sys.executable, *args], stdout=log, stderr=subprocess.STDOUT, env=self.env
        )

    def logs(self, skip: tuple[str, ...] = ()) -> str:
        return "\n".join(
            f"--- {n}\n" + (self.log_dir / f"{n}.log").read_text(errors="replace")[-2000:]
            for n in self.procs
            if n not in skip
        )

    def stop(self) -> dict[str, int | None]:
        """SIGINT each in the reverse order of starting, waiting for it, as systemd
        stops units before the router they require."""
        rcs: dict[str, int | None] = {}
        for name, p in reversed(list(self.procs.items())):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
            try:
                rcs[name] = p.wait(8)
            except subprocess.TimeoutExpired:
                p.kill()
                rcs[name] = p.wait()
        return rcs


async def _listening(port: int, timeout_s: float) -> bool:
    deadline = asyncio.get_running_loop().time() + timeout_s
    while asyncio.get_running_loop().time() < deadline:
        try:
            _, writer = await asyncio.open_connection("127.0.0.1", port)
        except OSError:
            await asyncio.sleep(0.1)
            continue
        writer.close()
        await writer.wait_closed()
        return True
    return False


@pytest.mark.timeout(180)
async def test_the_three_part_layout_runs_from_the_deploy_files(tmp_path: Path) -> None:
    port, vport = free_tcp_port(), free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps(SHORT_SCENE))
    env = dict(os.environ, PYTHONUNBUFFERED="1", TRAVMAP_CACHE__PATH=str(tmp_path / "cache.json"))
    ps = Procs(tmp_path, env)
    edge, cloud = str(DEPLOY / "edge.toml"), str(DEPLOY / "cloud.toml")
    svc = ["-m", "service"]
    ps.start("router", *svc, "router", "--config", str(DEPLOY / "zenoh" / "router.json5"),
             "--listen", ep)  # fmt: skip
    # Clients need their router at start-up: wait until it listens.
    assert await _listening(port, 30.0), ps.logs()
    ps.start("cloud-seg", *svc, "worker", "segment", "--backend", "sim", "--scene", str(scene),
             "--name", "cloud-seg", "--config", cloud, "--zenoh-connect", ep)  # fmt: skip
    ps.start("cloud-vlm", *svc, "worker", "recognize", "--backend", "sim", "--name", "cloud-vlm",
             "--vlm-url", f"http://127.0.0.1:{vport}/v1", "--config", cloud,
             "--zenoh-connect", ep)  # fmt: skip
    ps.start("edge", *svc, "serve", "--config", edge, "--zenoh-connect", ep)
    seen: dict[str, object] = {}
    try:
        async with Bus.open(BusConfig(mode="client", connect=(ep,), shared_memory=False)) as bus:
            keys = Keys()
            health = bus.subscribe(keys.health("travmap"), maxsize=4)
            friction = bus.subscribe(keys.map_friction, maxsize=2)

            async def healthy() -> Health:
                while True:
                    h = decode((await health.get()).payload, Health)
                    if h.gauges.get("seg_workers_alive") and h.gauges.get("vlm_workers_alive"):
                        return h

            h = await asyncio.wait_for(healthy(), 90.0)  # both workers seen by the edge
            ps.start("robot", "-m", "service.sim_node", "--zenoh-mode", "client",
                     "--zenoh-connect", ep, "--scene", str(scene), "--rate", "2.0",
                     "--vlm-port", str(vport), "--vlm-latency", "0.3,0.5", "--no-segmenter",
                     "--start-delay", "1.0")  # fmt: skip

            async def mapped() -> Health:
                while True:
                    h = decode((await health.get()).payload, Health)
                    c = h.counters
                    if c.get("seg_requests[cloud-seg]", 0) >= 5 and c.get(
                        "vlm_requests[cloud-vlm]", 0
                    ):
                        return h

            h = await asyncio.wait_for(mapped(), 60.0)
            grid = decode((await asyncio.wait_for(friction.get(), 10.0)).payload, GridMap)
            seen.update(health=h, grid=grid)
    except TimeoutError:
        pytest.fail("the split layout did not map friction in time\n" + ps.logs())
    finally:
        rcs = ps.stop()
    h = seen["health"]
    assert isinstance(h, Health)
    assert h.counters["frames_segmented"] >= 5  # friction from the cloud's segmenter ...
    assert h.counters["vlm_requests"] >= 1  # ... on materials from the cloud's VLM worker
    assert h.counters["seg_bad_replies"] == 0
    assert h.gauges["friction_stale"] == 0.0
    grid = seen["grid"]
    assert isinstance(grid, GridMap)
    assert int((grid.layers["material"] >= 0).sum()) > 0
    logs = ps.logs(skip=("robot",))  # the sensors' stand-in is stopped mid-run, not deployed
    assert "Traceback" not in logs, logs
    for name in ("edge", "cloud-seg", "cloud-vlm", "router"):
        assert rcs[name] == 0, f"{name} exited {rcs[name]}\n{logs}"
