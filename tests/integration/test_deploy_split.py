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
import shlex
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from schemas.codec import decode
from schemas.messages import GridMap, Health
from service.runtime.bus import Bus, BusConfig
from service.runtime.keys import Keys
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
                    if (
                        c.get("seg_requests[cloud-seg]", 0) >= 5
                        and c.get("frames_segmented", 0) >= 5
                        and c.get("vlm_requests[cloud-vlm]", 0)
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


# --- the README's one-machine layout: simulated workers, a replayed `sim record` bag ---

README = Path(__file__).resolve().parents[2] / "README.md"
ONE_MACHINE = "### The split on one machine, simulated workers only"


def readme_commands() -> list[list[str]]:
    """The command lines of the README's one-machine block, split as a shell would."""
    text = README.read_text()
    assert ONE_MACHINE in text, "the README lost its one-machine section"
    block = text.split(ONE_MACHINE, 1)[1].split("```sh\n", 1)[1].split("```", 1)[0]
    return [shlex.split(line) for line in block.splitlines() if line.strip()]


def _adapt(
    argv: list[str], *, ep: str, bag: Path, cache: Path, scene: Path
) -> tuple[list[str], dict[str, str]]:
    """One README line as this test runs it: ``python -m service`` for ``travmap``, and only
    the router's port, the bag's and cache's paths and the (small) scene changed."""
    env: dict[str, str] = {}
    while "=" in argv[0]:
        k, v = argv.pop(0).split("=", 1)
        env[k] = str(cache) if k == "TRAVMAP_CACHE__PATH" else v
    assert argv[0] == "travmap", argv
    args = [a.replace("tcp/127.0.0.1:7447", ep) if a.startswith("tcp/") else a for a in argv[1:]]
    args = [str(bag) if a == "run.mcap" else a for a in args]
    cmd = args[:2] if args[0] in ("sim", "worker") else args[:1]
    if cmd in (["sim", "record"], ["worker", "segment"], ["worker", "recognize"]):
        args += ["--scene", str(scene)]
    if cmd == ["router"]:
        args += ["--listen", ep]  # in place of the config's tcp/[::]:7447
    elif cmd in (["serve"], ["worker", "segment"], ["worker", "recognize"], ["monitor"]) and (
        ep not in args
    ):
        args += ["--zenoh-connect", ep]  # in place of the configs' tcp/127.0.0.1:7447
    return [sys.executable, "-m", "service", *args], env


@pytest.mark.slow
@pytest.mark.timeout(420)
async def test_the_readme_one_machine_split_maps_friction_from_a_replayed_bag(
    tmp_path: Path,
) -> None:
    lines = readme_commands()
    names = [" ".join(a for a in argv if not a.startswith("-") and "=" not in a)[:40]
             for argv in lines]  # fmt: skip
    assert [n.split()[1] for n in names] == [
        "sim", "router", "serve", "worker", "worker", "replay", "monitor",
    ], names  # fmt: skip
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps(SHORT_SCENE))
    bag = tmp_path / "run.mcap"
    cmds = [
        _adapt(list(argv), ep=ep, bag=bag, cache=tmp_path / "cache.json", scene=scene)
        for argv in lines
    ]
    base_env = dict(os.environ, PYTHONUNBUFFERED="1")
    root = README.parent
    # 1. the bag (runs to its end)
    record, env = cmds[0]
    done = await asyncio.to_thread(
        subprocess.run, record, cwd=root, env=base_env | env, capture_output=True, text=True,
        timeout=240, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    assert bag.stat().st_size > 0
    # 2-5. the router, the edge, the two cloud workers; 6. the replay once both are seen
    ps = Procs(tmp_path, base_env)
    seen: dict[str, object] = {}
    try:
        for name, (cmd, env) in zip(("router", "edge", "seg", "vlm"), cmds[1:5], strict=True):
            ps.env = base_env | env
            ps.start(name, *cmd[1:])
            if name == "router":
                assert await _listening(port, 30.0), ps.logs()
        async with Bus.open(BusConfig(mode="client", connect=(ep,), shared_memory=False)) as bus:
            keys = Keys()
            health = bus.subscribe(keys.health("travmap"), maxsize=4)
            friction = bus.subscribe(keys.map_friction, maxsize=2)

            async def workers_seen() -> None:
                while True:
                    h = decode((await health.get()).payload, Health)
                    if h.gauges.get("seg_workers_alive") and h.gauges.get("vlm_workers_alive"):
                        return

            await asyncio.wait_for(workers_seen(), 150.0)
            ps.env = base_env | cmds[5][1]
            ps.start("replay", *cmds[5][0][1:])

            async def friction_mapped() -> GridMap:
                while True:
                    g = decode((await friction.get()).payload, GridMap)
                    mu = g.layers["mu"]
                    if int((mu[np.isfinite(mu)] > 0).sum()) >= 20:
                        return g

            seen["grid"] = await asyncio.wait_for(friction_mapped(), 120.0)
            # 7. the report, as a user would read it
            monitor, env = cmds[6]
            rep = await asyncio.to_thread(
                subprocess.run, monitor, cwd=root, env=base_env | env, capture_output=True,
                text=True, timeout=60, check=False,
            )  # fmt: skip
            seen["monitor"] = rep
    except TimeoutError:
        pytest.fail("the README's one-machine split did not map friction in time\n" + ps.logs())
    finally:
        rcs = ps.stop()
    grid = seen["grid"]
    assert isinstance(grid, GridMap)
    mu = grid.layers["mu"]
    known = mu[np.isfinite(mu)]
    # The short scene's ground is concrete (mu 0.75), its ramps snow (0.20) and rubber (0.80):
    # what the simulated VLM names from the frames it recognised, within its +-0.1 noise.
    assert known.size >= 20
    assert float(np.median(known)) == pytest.approx(0.75, abs=0.15)
    rep = seen["monitor"]
    assert isinstance(rep, subprocess.CompletedProcess)
    assert rep.returncode == 0, rep.stderr[-2000:]
    snap = json.loads(rep.stdout.strip().splitlines()[-1])
    counters = snap["health"]["counters"]
    assert counters["frames_segmented"] >= 1
    assert counters["seg_requests[sim-seg]"] >= 1
    assert counters["vlm_requests[sim-vlm]"] >= 1
    assert counters["seg_bad_replies"] == 0
    logs = ps.logs()
    assert "Traceback" not in logs, logs
    for name in ("replay", "vlm", "seg", "edge", "router"):
        assert rcs[name] == 0, f"{name} exited {rcs[name]}\n{logs}"
