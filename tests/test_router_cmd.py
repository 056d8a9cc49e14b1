"""``travmap router``: a real router process relays between client sessions on loopback."""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import sys
import time
from argparse import Namespace
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import pytest
from conftest import free_tcp_port

from service import cli
from service.cli.router import (
    DEFAULT_ROUTER,
    RouterConfigError,
    listen_endpoints,
    operator_bus_config,
    router_config,
)
from service.runtime.bus import Bus, BusConfig

REPO = Path(__file__).resolve().parents[1]
ROUTER_JSON5 = REPO / "deploy" / "zenoh" / "router.json5"


@asynccontextmanager
async def router_process(*args: str) -> AsyncIterator[asyncio.subprocess.Process]:
    """``python -m service -v router ARGS`` until its ready line; killed if a test leaves it."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "service", "-v", "router", *args,
        cwd=REPO, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        line = (await asyncio.wait_for(proc.stdout.readline(), 15.0)).decode()
        assert "listening on" in line, line
        yield proc
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()


async def stop_within(proc: asyncio.subprocess.Process, sig: signal.Signals) -> tuple[int, float]:
    """Send ``sig``; the exit status and how long the router took to exit, s."""
    t0 = time.monotonic()
    proc.send_signal(sig)
    rc = await asyncio.wait_for(proc.wait(), 5.0)
    return rc, time.monotonic() - t0


def client(port: int) -> BusConfig:
    # Clients talk only through their router: nothing can pass beside it.
    return BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",), shared_memory=False)


async def test_router_relays_pub_sub_and_queries_between_clients_and_stops_on_sigterm(
    free_port: int,
) -> None:
    async with router_process("--listen", f"tcp/127.0.0.1:{free_port}") as proc:
        async with Bus.open(client(free_port)) as a, Bus.open(client(free_port)) as b:
            sub = b.subscribe("t/router/x")
            pub = a.publisher("t/router/x", congestion="block")
            assert await pub.wait_matching(3.0)
            pub.put(b"through the router")
            sample = await asyncio.wait_for(sub.get(), 3.0)
            assert sample.payload == b"through the router"

            async def answer(q: object) -> bytes:
                return b"answer"

            a.queryable("t/router/q", answer)
            for _ in range(100):  # the declaration takes a moment to reach b
                if replies := await b.get("t/router/q", timeout_s=1.0):
                    break
                await asyncio.sleep(0.02)
            assert [r.payload for r in replies] == [b"answer"]
            zids = {a.zid, b.zid}
        rc, took = await stop_within(proc, signal.SIGTERM)
        assert proc.stderr is not None
        log = (await proc.stderr.read()).decode()
    assert rc == 0, log
    assert took < 2.0
    for zid in zids:  # -v logs each session that connects
        assert f"client {zid} connected" in log


async def test_router_runs_the_deploy_config_and_stops_on_sigint(free_port: int) -> None:
    # --listen replaces the file's tcp/[::]:7447, so the test owns its port.
    args = ("--config", str(ROUTER_JSON5), "--listen", f"tcp/127.0.0.1:{free_port}")
    async with router_process(*args) as proc:
        async with Bus.open(client(free_port)) as a, Bus.open(client(free_port)) as b:
            watch = b.watch_liveliness("t/router/workers/*")
            a.liveliness_token("t/router/workers/gpu0")
            assert await asyncio.wait_for(watch.get(), 3.0) == ("t/router/workers/gpu0", True)
        rc, took = await stop_within(proc, signal.SIGINT)
    assert rc == 0
    assert took < 2.0


def test_bad_endpoint_or_config_is_a_usage_error(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    assert cli.main(["router", "--listen", "localhost:7447"]) == 2
    assert "--listen 'localhost:7447' is not a Zenoh endpoint" in capsys.readouterr().err
    assert cli.main(["router", "--config", str(tmp_path / "missing.json5")]) == 2
    assert "router config file not found" in capsys.readouterr().err
    bad = tmp_path / "typo.json5"
    bad.write_text('{ mode: "router", scoutin: {} }')
    assert cli.main(["router", "--config", str(bad)]) == 2
    assert "unknown field `scoutin`" in capsys.readouterr().err


def test_a_port_in_use_fails_to_start_with_status_1(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert cli.main(["router", "--listen", f"tcp/127.0.0.1:{port}"]) == 1
    err = capsys.readouterr().err
    assert f"cannot start (listen tcp/127.0.0.1:{port})" in err
    assert "Address already in use" in err


def test_router_config_defaults_file_and_overrides(tmp_path: Path) -> None:
    default = router_config()
    assert json.loads(default.get_json("mode")) == "router"
    assert listen_endpoints(default) == ["tcp/0.0.0.0:7447"]
    assert json.loads(default.get_json("scouting/multicast/enabled")) is False

    from_file = router_config(config_path=ROUTER_JSON5)
    assert listen_endpoints(from_file) == ["tcp/[::]:7447"]
    port = free_tcp_port()
    both = router_config(
        config_path=ROUTER_JSON5,
        listen=[f"tcp/127.0.0.1:{port}"],
        connect=["tcp/10.0.0.5:7447"],
    )
    assert listen_endpoints(both) == [f"tcp/127.0.0.1:{port}"]
    assert json.loads(both.get_json("connect/endpoints")) == ["tcp/10.0.0.5:7447"]

    peer = tmp_path / "peer.json5"
    peer.write_text('{ mode: "peer" }')
    with pytest.raises(RouterConfigError, match='mode must be "router"'):
        router_config(config_path=peer)
    with pytest.raises(RouterConfigError, match="--connect 'tcp' is not a Zenoh endpoint"):
        router_config(connect=["tcp"])


def test_operator_commands_dial_the_local_router_by_default() -> None:
    none = Namespace(zenoh_listen=None, zenoh_connect=None, zenoh_mode=None)
    assert operator_bus_config(none) == BusConfig(connect=(DEFAULT_ROUTER,))
    given = Namespace(zenoh_listen=None, zenoh_connect=["tcp/10.0.0.5:7447"], zenoh_mode="client")
    assert operator_bus_config(given) == BusConfig(mode="client", connect=("tcp/10.0.0.5:7447",))
