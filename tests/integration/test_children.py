"""Children end with their parent (issue 19 section 5): service.runtime.children, `travmap demo`.

Real processes throughout. A parent's descendants are read from /proc while
it lives (service.runtime.children.descendants); after the parent is stopped or
killed, each of those pids is checked again: an orphan is re-parented, so only
the pids recorded before tell whether any process of the run is left.

* the two mechanisms alone, each with the other disabled: the pipe watch (a
  parent killed with SIGKILL; also a child that ignores SIGTERM is exited hard
  after ORPHAN_GRACE_S) and Linux PR_SET_PDEATHSIG;
* Children: stop order (reverse of start), a child that exits is reported;
* Chromium (service.web.chromium), a binary that cannot watch a pipe: kill -9
  of the process that launched it, and the browser and its renderers are gone
  (PR_SET_PDEATHSIG set between fork and exec);
* `travmap demo` stopped with SIGTERM and killed with SIGKILL, with its
  children up: no process of it 5 s later. The fast pair signals while the
  service warms up (its children started, the robot not yet); the slow ones
  mid-run (the robot playing) and a failure: a worker killed makes the demo
  stop the others and exit 1.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from service.runtime.children import (
    ORPHAN_GRACE_S,
    ChildExitedError,
    Children,
    descendants,
)
from tests.integration.test_service import SHORT_SCENE

ROOT = Path(__file__).resolve().parents[2]
GONE_WITHIN_S = 5.0  # the bound: nothing of a stopped run left 5 s later


def _cmdline(pid: int) -> str | None:
    """The command line of ``pid``, or None once it has ended (zombies count as ended)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        if stat.rsplit(")", 1)[1].split()[0] == "Z":
            return None
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return None


def _wait_for(pred: Callable[[], bool], timeout_s: float, interval_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval_s)
    return True


def _alive(pids: set[int]) -> dict[int, str]:
    return {p: c for p in pids if (c := _cmdline(p)) is not None}


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")


# A parent that starts one child through Children, prints the child's pid and waits.
PARENT = textwrap.dedent(
    """
    import sys, time
    from service.runtime.children import Children
    kids = Children()
    p = kids.start("child", [sys.executable, "-c", sys.argv[1], sys.argv[2]])
    print(p.pid, flush=True)
    time.sleep(120)
    """
)

# Children (argv[1]: a file written once armed): the pipe watch only (prctl disabled),
# prctl only (no watcher thread).
PIPE_ONLY = textwrap.dedent(
    """
    import sys, time, service.runtime.children as c
    c._prctl_pdeathsig = lambda sig: False
    if c.watch_parent():
        open(sys.argv[1], "w").close()
    time.sleep(120)
    """
)
PIPE_ONLY_IGNORING_SIGTERM = "import signal; signal.signal(signal.SIGTERM, signal.SIG_IGN)\n" + (
    PIPE_ONLY
)
PRCTL_ONLY = textwrap.dedent(
    """
    import os, sys, time, service.runtime.children as c
    if c._prctl_pdeathsig(15):  # what die_with_parent arms, alone
        open(sys.argv[1], "w").close()
    time.sleep(120)
    """
)


def _orphan_after_parent_killed(child_code: str, wait_s: float, armed: Path) -> tuple[float, bool]:
    """Start PARENT with ``child_code``, SIGKILL it; (seconds until the child ended, ended)."""
    parent = subprocess.Popen(
        [sys.executable, "-c", PARENT, child_code, str(armed)], stdout=subprocess.PIPE,
        env=_env(),
    )  # fmt: skip
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        assert _wait_for(armed.exists, 30), "the child never armed itself"
        assert _cmdline(child) is not None, "the child ended before its parent"
        parent.kill()
        parent.wait(5)
        t0 = time.monotonic()
        ended = _wait_for(lambda: _cmdline(child) is None, wait_s)
        took = time.monotonic() - t0
        if not ended:
            os.kill(child, signal.SIGKILL)
        return took, ended
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait(5)


@pytest.mark.timeout(60)
def test_the_pipe_alone_ends_a_child_whose_parent_was_killed(tmp_path: Path) -> None:
    took, ended = _orphan_after_parent_killed(PIPE_ONLY, 3.0, tmp_path / "armed")
    assert ended, "the orphan runs on: the pipe watch did not fire"
    assert took < 1.5  # EOF is immediate; the SIGTERM ends a sleeping child at once


@pytest.mark.timeout(60)
def test_the_pipe_exits_hard_a_child_that_ignores_its_sigterm(tmp_path: Path) -> None:
    took, ended = _orphan_after_parent_killed(
        PIPE_ONLY_IGNORING_SIGTERM, ORPHAN_GRACE_S + 3.0, tmp_path / "armed"
    )
    assert ended, "an orphan that ignores SIGTERM runs on"
    assert ORPHAN_GRACE_S - 0.5 <= took < ORPHAN_GRACE_S + 1.5


@pytest.mark.timeout(60)
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_pdeathsig_alone_ends_a_child_whose_parent_was_killed(tmp_path: Path) -> None:
    took, ended = _orphan_after_parent_killed(PRCTL_ONLY, 3.0, tmp_path / "armed")
    assert ended, "the orphan runs on: PR_SET_PDEATHSIG did not fire"
    assert took < 1.5


# A parent that launches Chromium (service.web.chromium, as `bench live` and the page's
# tests do), prints the browser's pid once its page answers, and waits.
CHROMIUM_PARENT = textwrap.dedent(
    """
    import asyncio, sys
    from service.web.chromium import Chromium

    async def main():
        async with Chromium.launch(binary=sys.argv[1]) as browser:
            await browser.evaluate("1 + 1")
            print(browser._proc.pid, flush=True)
            await asyncio.sleep(120)

    asyncio.run(main())
    """
)


@pytest.mark.timeout(90)
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_chromium_dies_with_a_parent_killed_with_sigkill(chromium: str) -> None:
    """kill -9 the process that launched Chromium: the browser and its renderers end."""
    parent = subprocess.Popen(
        [sys.executable, "-c", CHROMIUM_PARENT, chromium], stdout=subprocess.PIPE, env=_env()
    )
    browser: set[int] = set()
    try:
        assert parent.stdout is not None
        pid = int(parent.stdout.readline())
        browser = {pid} | descendants(pid)  # zygotes, renderer, GPU/utility processes
        assert len(browser) > 1, _alive(browser)
        parent.kill()
        parent.wait(5)
        t0 = time.monotonic()

        def all_gone() -> bool:
            return not _alive(browser)

        gone = _wait_for(all_gone, GONE_WITHIN_S)
        took = time.monotonic() - t0
        assert gone, f"left after kill -9 of its parent: {_alive(browser)}"
        print(f"chromium: {len(browser)} processes gone {took:.2f} s after kill -9 of the parent")
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait(5)
        for p in _alive(browser):
            os.kill(p, signal.SIGKILL)


@pytest.mark.timeout(60)
def test_children_stop_in_reverse_order_and_report_one_that_exited(tmp_path: Path) -> None:
    order = tmp_path / "order.txt"
    # Each child appends its name when it gets SIGINT, then exits 0.
    code = textwrap.dedent(
        f"""
        import signal, sys, time
        def stop(*_):
            with open({str(order)!r}, "a") as f:
                f.write(sys.argv[1] + "\\n")
            sys.exit(0)
        signal.signal(signal.SIGINT, stop)
        print("up", flush=True)
        time.sleep(60)
        """
    )
    with Children() as kids:
        for name in ("router", "service", "robot"):
            kids.start(name, [sys.executable, "-c", code, name], log_path=tmp_path / f"{name}.log")
        for name in kids.names:
            assert _wait_for(lambda n=name: "up" in (tmp_path / f"{n}.log").read_text(), 20)  # type: ignore[misc]
        kids.check()
        kids.start("short", [sys.executable, "-c", "import sys; sys.exit(3)"])
        assert _wait_for(lambda: kids.exited() is not None, 20)
        assert kids.exited() == ("short", 3)
        with pytest.raises(ChildExitedError, match=r"the short exited early \(3\)"):
            kids.check()
        kids.check(allowed=("short",))
        rcs = kids.stop()
    assert list(rcs) == ["short", "robot", "service", "router"]
    assert order.read_text().split() == ["robot", "service", "router"]
    assert rcs == {"short": 3, "robot": 0, "service": 0, "router": 0}


# --- travmap demo ---------------------------------------------------------------------


def _start_demo(tmp_path: Path, *extra: str) -> subprocess.Popen[bytes]:
    scene = tmp_path / "short.json"
    scene.write_text(json.dumps(SHORT_SCENE))
    return subprocess.Popen(
        [sys.executable, "-m", "service", "demo", "--scene", str(scene), "--rate", "2.0",
         "--vlm-latency", "0.3,0.5", "--out", str(tmp_path / "out"), *extra],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=_env(),
    )  # fmt: skip


def _wait_children(demo: subprocess.Popen[bytes], *needles: str, timeout_s: float) -> set[int]:
    """The demo's descendants once one with each of ``needles`` in its command line runs."""
    found: set[int] = set()

    def up() -> bool:
        nonlocal found
        if demo.poll() is not None:
            return True
        found = descendants(demo.pid)
        lines = [c for p in found if (c := _cmdline(p))]
        return all(any(n in c for c in lines) for n in needles)

    assert _wait_for(up, timeout_s, 0.1), f"children {needles} not up in {timeout_s} s"
    assert demo.poll() is None, demo.stderr.read().decode()[-2000:] if demo.stderr else ""
    return found


def _signal_and_check(demo: subprocess.Popen[bytes], sig: int, kids: set[int]) -> int:
    demo.send_signal(sig)
    try:
        rc = demo.wait(GONE_WITHIN_S + 5.0)
    finally:
        if demo.poll() is None:
            demo.kill()
    t0 = time.monotonic()
    _wait_for(lambda: not _alive(kids), GONE_WITHIN_S)
    left = _alive(kids)
    for pid in left:  # leave nothing behind for the next test either way
        os.kill(pid, signal.SIGKILL)
    assert not left, f"{len(left)} left {time.monotonic() - t0:.1f} s after: {left}"
    return rc


@pytest.mark.timeout(120)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_demo_stopped_while_the_service_warms_up_leaves_no_process(
    tmp_path: Path, sig: int
) -> None:
    demo = _start_demo(tmp_path, "--workers", "1")
    kids = _wait_children(demo, " serve ", "worker segment", timeout_s=60)
    time.sleep(0.5)  # the children past their interpreter's start
    rc = _signal_and_check(demo, sig, kids)
    assert rc == (143 if sig == signal.SIGTERM else -signal.SIGKILL)


@pytest.mark.slow
@pytest.mark.timeout(240)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_demo_stopped_mid_run_leaves_no_process(tmp_path: Path, sig: int) -> None:
    demo = _start_demo(tmp_path)
    kids = _wait_children(demo, " serve ", "service.sim_node", timeout_s=180)
    assert _wait_for((tmp_path / "out" / "sim.log").exists, 10)
    time.sleep(2.0)  # the robot playing, the service mapping
    rc = _signal_and_check(demo, sig, kids)
    assert rc == (143 if sig == signal.SIGTERM else -signal.SIGKILL)


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_worker_that_dies_stops_the_demo_with_status_1(tmp_path: Path) -> None:
    demo = _start_demo(tmp_path, "--workers", "1")
    kids = _wait_children(demo, " serve ", "worker segment", "service.sim_node", timeout_s=180)
    worker = next(p for p in kids if "worker segment" in (_cmdline(p) or ""))
    os.kill(worker, signal.SIGKILL)
    rc = demo.wait(30)
    err = demo.stderr.read().decode() if demo.stderr else ""
    assert rc == 1, err[-2000:]
    assert "the worker 0 exited early (-9)" in err
    assert _wait_for(lambda: not _alive(kids), GONE_WITHIN_S), _alive(kids)


@pytest.mark.slow
@pytest.mark.timeout(240)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_experiment_stopped_mid_run_leaves_no_worker(tmp_path: Path, sig: int) -> None:
    from tests.test_experiment import TINY_SCENE

    scene = tmp_path / "tiny.json"
    scene.write_text(json.dumps(TINY_SCENE))
    exp = subprocess.Popen(
        [sys.executable, "-m", "service", "experiment", "all", "--trials", "2", "--scene",
         str(scene), "--small-sensors", "--workers", "2", "--out", str(tmp_path / "exp")],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=_env(),
    )  # fmt: skip
    # The pool's two worker processes (multiprocessing spawn: "from multiprocessing").
    kids: set[int] = set()

    def workers_up() -> bool:
        nonlocal kids
        kids = descendants(exp.pid)
        return sum("multiprocessing" in (_cmdline(p) or "") for p in kids) >= 2

    assert _wait_for(workers_up, 120, 0.1), "the experiment's workers did not start"
    time.sleep(3.0)  # the runs under way
    rc = _signal_and_check(exp, sig, kids)
    assert rc == (143 if sig == signal.SIGTERM else -signal.SIGKILL)
