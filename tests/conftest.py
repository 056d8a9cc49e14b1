"""Shared fixtures: real Zenoh sessions on loopback, scouting off.

* ``free_tcp_port()`` / ``free_port``: a free TCP port on 127.0.0.1 (Zenoh
  cannot report the port it got for ``:0``, so pick one first).
* ``zenoh_config``: a :class:`BusConfig` peer *listening* on
  ``tcp/127.0.0.1:<free_port>``; ``peer_config``: one *connecting* to it.
  Both have multicast/gossip scouting off, so a test only ever talks to the
  sessions it opened, and shared memory off, so tests leave nothing in
  /dev/shm (one test in test_bus.py turns it on).
* ``bus`` / ``peer_bus``: :class:`Bus` sessions opened on those configs and
  closed after the test (``peer_bus`` is connected to ``bus``).
* ``eventually(predicate)``: poll instead of sleeping blindly while
  declarations propagate (~0.02-0.3 s).

Typical use::

    async def test_x(bus: Bus, peer_bus: Bus) -> None:
        sub = peer_bus.subscribe("t/x")
        pub = bus.publisher("t/x")
        assert await pub.wait_matching()
"""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import AsyncIterator, Callable

import pytest

from service.runtime.bus import Bus, BusConfig


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


async def eventually(
    predicate: Callable[[], bool], *, timeout_s: float = 2.0, interval_s: float = 0.01
) -> bool:
    """True as soon as ``predicate()`` holds; False after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() >= deadline:
            return False
        await asyncio.sleep(interval_s)
    return True


@pytest.fixture
def free_port() -> int:
    return free_tcp_port()


@pytest.fixture
def zenoh_config(free_port: int) -> BusConfig:
    """A peer listening on ``tcp/127.0.0.1:<free_port>``; no scouting, no SHM."""
    return BusConfig(listen=(f"tcp/127.0.0.1:{free_port}",), shared_memory=False)


@pytest.fixture
def peer_config(free_port: int) -> BusConfig:
    """A peer connecting to ``zenoh_config``'s endpoint; no scouting, no SHM."""
    return BusConfig(connect=(f"tcp/127.0.0.1:{free_port}",), shared_memory=False)


@pytest.fixture
async def bus(zenoh_config: BusConfig) -> AsyncIterator[Bus]:
    async with Bus.open(zenoh_config) as b:
        yield b


@pytest.fixture
async def peer_bus(bus: Bus, peer_config: BusConfig) -> AsyncIterator[Bus]:
    """A second session, connected to ``bus``."""
    async with Bus.open(peer_config) as b:
        yield b


_CHROMIUM_TRIED: list[str | None] = []


def _install_chromium() -> str | None:
    """Debian's chromium: installed once per session when running as root with apt-get."""
    import os
    import shutil
    import subprocess

    from service.web.chromium import find_chromium

    found = find_chromium()
    if found or _CHROMIUM_TRIED:
        return found
    _CHROMIUM_TRIED.append(None)
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        return None
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    for cmd in (["apt-get", "update", "-q"], ["apt-get", "install", "-y", "-q", "chromium"]):
        try:
            subprocess.run(cmd, env=env, capture_output=True, timeout=600, check=True)
        except (subprocess.SubprocessError, OSError):
            return None
    return find_chromium()


@pytest.fixture(scope="session")
def chromium() -> str:
    """The path of a headless-capable Chromium; installs Debian's when root, else skips."""
    path = _install_chromium()
    if path is None:
        pytest.skip(
            "no chromium on PATH and it could not be installed here "
            "(apt-get install chromium, as root; `make browser` does it)"
        )
    return path


def pytest_report_header(config: pytest.Config) -> str:
    """The fuzz tests' seed, so a failure's examples replay (tests/test_fuzz.py)."""
    from test_fuzz import EXAMPLES, FUZZ_SEED

    return f"fuzz seed: {FUZZ_SEED} ({EXAMPLES} examples; TRAVMAP_FUZZ_SEED={FUZZ_SEED} replays)"


# TRAVMAP_TEST_CPU=FILE: one JSON line per test with its CPU seconds (this process and
# the children it waited for) beside its wall time, to find what makes the suite slow
# on 2 cores (wall time alone hides CPU that other tests' waits overlap).
_CPU_LOG = __import__("os").environ.get("TRAVMAP_TEST_CPU")


if _CPU_LOG:
    import json as _json
    import os as _os
    import resource as _resource

    def _cpu_s() -> float:
        me = _resource.getrusage(_resource.RUSAGE_SELF)
        kids = _resource.getrusage(_resource.RUSAGE_CHILDREN)
        return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> object:
        c0, t0 = _cpu_s(), time.perf_counter()
        yield
        line = {
            "test": item.nodeid,
            "cpu_s": _cpu_s() - c0,
            "wall_s": time.perf_counter() - t0,
            # When it ended (s since the epoch) and on which xdist worker: the tier's tail.
            "end_s": time.time(),
            "worker": _os.environ.get("PYTEST_XDIST_WORKER", "main"),
        }
        with open(_CPU_LOG, "a") as f:
            f.write(_json.dumps(line) + "\n")
