"""Child processes that end with their parent, however the parent ends.

A command that starts processes (``travmap demo``, ``soak``, ``bench live``)
holds them in a :class:`Children`: started in order, stopped in the reverse
order (SIGINT, then SIGKILL after a grace period, as systemd stops units
before those they require) when the command ends, fails or is stopped.

That covers every end the parent sees. For the ends it does not see (SIGKILL,
a crash, an OOM kill) each child also ends by itself, two ways, both armed by
:func:`watch_parent` at the child's start:

* Linux ``prctl(PR_SET_PDEATHSIG, SIGTERM)``: the kernel signals the child
  when the *thread* that forked it exits. :meth:`Children.start` is called
  from the thread that runs the command (the main thread, where asyncio runs),
  never from a short-lived worker thread, or the signal would come early.
* A pipe, portable and independent of threads: the child inherits the read
  end (its number in ``$TRAVMAP_PARENT_FD``) and the parent holds the only
  write end, writing nothing. When the parent process is gone the kernel
  closes that end, the child's watcher thread reads EOF, sends the child
  SIGTERM (its own clean stop) and, if the child has not ended
  :data:`ORPHAN_GRACE_S` later (it may be busy compiling, its signal handler
  not yet installed), exits it hard with status :data:`EXIT_ORPHANED`.

Processes from :mod:`multiprocessing` (``bench pool``, ``bench map``,
``experiment``'s pool) call :func:`die_with_parent` first thing (the pool's
``initializer``): the prctl and a check that the parent is still there.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import ctypes.util
import logging
import os
import signal
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

__all__ = [
    "EXIT_ORPHANED",
    "ORPHAN_GRACE_S",
    "PARENT_FD_ENV",
    "PARENT_PID_ENV",
    "ChildExitedError",
    "Children",
    "Terminated",
    "cancel_on_sigterm",
    "descendants",
    "die_with_parent",
    "pdeathsig_preexec",
    "raise_on_sigterm",
    "terminate_pool",
    "watch_parent",
]

log = logging.getLogger(__name__)

#: The read end of the parent pipe, inherited by the child (a decimal fd).
PARENT_FD_ENV = "TRAVMAP_PARENT_FD"
#: The parent's pid, to tell a parent already gone before the prctl took effect.
PARENT_PID_ENV = "TRAVMAP_PARENT_PID"
#: Seconds an orphan has from its SIGTERM to end before it is exited hard.
ORPHAN_GRACE_S = 3.0
#: Exit status of an orphan that did not end on its SIGTERM in time.
EXIT_ORPHANED = 143

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _prctl_pdeathsig(sig: int) -> bool:
    """Ask Linux to send ``sig`` to this process when its parent thread exits."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        return int(libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


def pdeathsig_preexec(sig: int = signal.SIGTERM) -> Callable[[], None] | None:
    """A ``preexec_fn`` that makes a program we cannot change end with its parent.

    For binaries that cannot call :func:`die_with_parent` themselves (Chromium):
    between fork and exec the child asks Linux for ``sig`` when its parent
    thread exits (the flag survives ``execve``), and exits at once if the parent
    is already gone by then. Use it from the thread that outlives the child (as
    :meth:`Children.start`). None where there is no prctl (not Linux): start the
    child without it. libc is resolved here, in the parent, so the forked child
    runs only the call.
    """
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    parent = os.getpid()
    signum = int(sig)

    def preexec() -> None:
        prctl(_PR_SET_PDEATHSIG, signum, 0, 0, 0)
        if os.getppid() != parent:  # the parent died before the prctl took effect
            os._exit(EXIT_ORPHANED)

    return preexec


def die_with_parent(parent_pid: int | None = None) -> None:
    """In a child: end with SIGTERM when the parent does (Linux prctl).

    ``parent_pid``: the parent expected; default ``$TRAVMAP_PARENT_PID``, else
    the :mod:`multiprocessing` parent. If the parent is gone already (it died
    between the fork and this call, so the prctl would never fire), SIGTERM
    now. Safe to call as a ``ProcessPoolExecutor`` initializer (picklable,
    no arguments needed).
    """
    if parent_pid is None:
        text = os.environ.get(PARENT_PID_ENV, "")
        if text.isdigit():
            parent_pid = int(text)
        else:
            import multiprocessing

            parent = multiprocessing.parent_process()
            parent_pid = parent.pid if parent is not None else None
    _prctl_pdeathsig(signal.SIGTERM)
    if parent_pid is not None and os.getppid() != parent_pid:
        os.kill(os.getpid(), signal.SIGTERM)


def watch_parent(environ: os._Environ[str] | dict[str, str] | None = None) -> bool:
    """In a child started by :class:`Children`: end when the parent is gone.

    Arms the prctl and starts the pipe watcher thread (module docstring).
    Takes ``$TRAVMAP_PARENT_FD`` and ``$TRAVMAP_PARENT_PID`` out of the
    environment so the child's own children do not watch a pipe not theirs.
    Returns whether a parent pipe was found (False: not started by one).
    """
    env = os.environ if environ is None else environ
    fd_text = env.pop(PARENT_FD_ENV, None)
    pid_text = env.pop(PARENT_PID_ENV, None)
    if fd_text is None:
        return False
    try:
        fd = int(fd_text)
        if not stat.S_ISFIFO(os.fstat(fd).st_mode):
            raise OSError("not a pipe")
    except (ValueError, OSError) as exc:
        # An inherited variable without its pipe: watching it would end us at once.
        log.warning("$%s=%r is no parent pipe (%s): not watching", PARENT_FD_ENV, fd_text, exc)
        return False
    die_with_parent(int(pid_text) if pid_text and pid_text.isdigit() else None)

    def watch() -> None:
        with contextlib.suppress(OSError):
            while os.read(fd, 64):  # the parent writes nothing: only EOF (or an error) ends this
                pass
        log.warning("the parent process is gone: stopping")
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(ORPHAN_GRACE_S)
        os._exit(EXIT_ORPHANED)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
    return True


class ChildExitedError(RuntimeError):
    """A child ended while the command still needed it."""

    def __init__(self, name: str, returncode: int, log_path: Path | None) -> None:
        where = f"; see {log_path}" if log_path is not None else ""
        super().__init__(f"the {name} exited early ({returncode}){where}")
        self.name = name
        self.returncode = returncode


class Children:
    """Child processes of one command: started in order, stopped in reverse.

    Use as a context manager (``with Children() as kids:``): leaving the block
    stops every child still running, on success, on an exception and on a
    cancellation alike. Each child is a new session (a Ctrl-C at the terminal
    reaches the command only, which then stops the children in order) and is
    armed to end with this process (:func:`watch_parent`).

    Args:
        stop_timeout_s: seconds each child has after its SIGINT before SIGKILL.
    """

    def __init__(self, *, stop_timeout_s: float = 3.0) -> None:
        self.stop_timeout_s = stop_timeout_s
        self._procs: dict[str, subprocess.Popen[bytes]] = {}
        self._pipes: dict[str, int] = {}
        self._logs: dict[str, Path | None] = {}
        self._files: dict[str, IO[bytes]] = {}

    def __enter__(self) -> Children:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(
        self,
        name: str,
        cmd: Sequence[str],
        *,
        env: Mapping[str, str] | None = None,
        log_path: Path | None = None,
    ) -> subprocess.Popen[bytes]:
        """Start ``cmd`` as child ``name`` (unique); its output to ``log_path`` (else dropped).

        Call from the thread that lives as long as the children (PR_SET_PDEATHSIG
        fires when the forking thread exits).
        """
        if name in self._procs:
            msg = f"a child named {name!r} was started already"
            raise ValueError(msg)
        read_end, write_end = os.pipe()  # both close-on-exec; pass_fds lets the child keep one
        child_env = dict(os.environ if env is None else env)
        child_env[PARENT_FD_ENV] = str(read_end)
        child_env[PARENT_PID_ENV] = str(os.getpid())
        out: IO[bytes] | int = subprocess.DEVNULL
        if log_path is not None:
            out = self._files[name] = log_path.open("wb")
        try:
            proc = subprocess.Popen(
                list(cmd), env=child_env, stdout=out, stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL, start_new_session=True, pass_fds=(read_end,),
            )  # fmt: skip
        except BaseException:
            os.close(write_end)
            raise
        finally:
            os.close(read_end)
        self._procs[name] = proc
        self._pipes[name] = write_end
        self._logs[name] = log_path
        return proc

    def __getitem__(self, name: str) -> subprocess.Popen[bytes]:
        return self._procs[name]

    def __contains__(self, name: object) -> bool:
        return name in self._procs

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._procs)

    def log_path(self, name: str) -> Path | None:
        return self._logs.get(name)

    def exited(self, *, allowed: Sequence[str] = ()) -> tuple[str, int] | None:
        """The first child (in start order) that has ended, as ``(name, status)``, or None.

        ``allowed``: children whose end is expected now (not reported).
        """
        for name, proc in self._procs.items():
            if name not in allowed and proc.poll() is not None:
                return name, int(proc.returncode)
        return None

    def check(self, *, allowed: Sequence[str] = ()) -> None:
        """Raise :class:`ChildExitedError` if a child not in ``allowed`` has ended."""
        gone = self.exited(allowed=allowed)
        if gone is not None:
            raise ChildExitedError(gone[0], gone[1], self._logs.get(gone[0]))

    def stop_one(self, name: str) -> int | None:
        """SIGINT child ``name``, wait, SIGKILL after ``stop_timeout_s``; its exit status."""
        proc = self._procs[name]
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGINT)
            try:
                proc.wait(self.stop_timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop in %.1f s: killing it", name, self.stop_timeout_s)
                proc.kill()
                proc.wait(5.0)
        write_end = self._pipes.pop(name, None)
        if write_end is not None:
            os.close(write_end)
        f = self._files.pop(name, None)
        if f is not None:
            f.close()
        return proc.returncode

    def stop(self) -> dict[str, int | None]:
        """Stop every child, the last started first; their exit statuses by name."""
        return {name: self.stop_one(name) for name in reversed(list(self._procs))}


class Terminated(BaseException):
    """SIGTERM arrived (raised by :func:`raise_on_sigterm`'s handler)."""


@contextlib.contextmanager
def raise_on_sigterm() -> Iterator[None]:
    """While inside, SIGTERM raises :class:`Terminated` in the main thread.

    For commands not run on an event loop (``travmap experiment``), so their
    ``finally`` blocks and context managers stop what they started.
    """

    def handler(signum: int, frame: Any) -> None:
        raise Terminated

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def cancel_on_sigterm() -> Iterator[None]:
    """While inside (on the event loop): SIGTERM cancels the current task.

    The task's ``finally`` blocks then stop what it started, as they do on
    Ctrl-C (asyncio.run cancels the main task on SIGINT); without this a
    SIGTERM ends the process at once and its children run on.
    """
    loop = asyncio.get_running_loop()
    task = asyncio.current_task()
    if task is None:
        msg = "cancel_on_sigterm needs a running task"
        raise RuntimeError(msg)
    installed = False
    with contextlib.suppress(NotImplementedError, RuntimeError):  # not on Windows / a thread
        loop.add_signal_handler(signal.SIGTERM, task.cancel)
        installed = True
    try:
        yield
    finally:
        if installed:
            loop.remove_signal_handler(signal.SIGTERM)


def terminate_pool(pool: Any, timeout_s: float = 5.0) -> None:
    """Terminate the worker processes of a ``ProcessPoolExecutor`` now.

    ``shutdown()`` would wait for the runs in progress (minutes); on an error
    or a signal the parent ends them instead. Reads the executor's process
    table (``_processes``, CPython 3.8-3.13).
    """
    procs = list((getattr(pool, "_processes", None) or {}).values())
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    deadline = time.monotonic() + timeout_s
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.kill()
    pool.shutdown(wait=False, cancel_futures=True)


def descendants(pid: int) -> set[int]:
    """Pids of every live descendant of ``pid``, read from /proc (Linux; empty elsewhere).

    A process whose parent died is re-parented (to init or a subreaper), so
    this finds orphans only while their parent lives: tests record the
    descendants first and then check which of those pids still exist.
    """
    parents: dict[int, int] = {}
    with contextlib.suppress(OSError):
        for entry in os.scandir("/proc"):
            if not entry.name.isdigit():
                continue
            try:
                text = Path(f"/proc/{entry.name}/stat").read_text()
            except OSError:
                continue
            fields = text.rsplit(")", 1)[1].split()
            if fields[0] != "Z":  # a zombie has ended; only its parent's wait is missing
                parents[int(entry.name)] = int(fields[1])
    found: set[int] = set()
    frontier = {pid}
    while frontier:
        kids = {p for p, pp in parents.items() if pp in frontier and p not in found}
        found |= kids
        frontier = kids
    return found
