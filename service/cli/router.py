"""``travmap router``: a Zenoh router in a Python process, for deployments without zenohd.

A router session relays pub/sub, queries and liveliness between the clients
(and peers) connected to it; it loads no plugins (no REST, no storages). No
PyPI package ships the ``zenohd`` binary, so this command is the router on a
machine that has only travmap installed. ``deploy/zenoh/router.json5`` works
with both::

    travmap router --config deploy/zenoh/router.json5
    zenohd -c deploy/zenoh/router.json5

Endpoints: ``--listen`` replaces the config file's listen endpoints (default,
without a file: ``tcp/0.0.0.0:7447``); ``--connect`` dials other routers (an
edge router reaching a cloud router from behind NAT). Without a file,
multicast scouting is off, so the router only meets sessions that name it.

Runs until SIGINT or SIGTERM, then closes the session and exits 0 (within
about a second). Exit 2: a malformed endpoint or config file; exit 1: the
router could not start (port in use, unknown host). With ``-v`` every
session that connects or leaves is logged.

This module also holds :func:`operator_bus_config`, how the one-shot
operator commands (``monitor``, ``explain``) join the network: by default
they dial the local router on :data:`DEFAULT_ROUTER`.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any, Final

if TYPE_CHECKING:
    import zenoh

    from service.runtime.bus import BusConfig

__all__ = [
    "DEFAULT_LISTEN",
    "DEFAULT_ROUTER",
    "RouterConfigError",
    "add_parser",
    "main",
    "operator_bus_config",
    "router_config",
]

log = logging.getLogger(__name__)

#: Where ``travmap router`` listens without ``--listen`` or a config file (zenohd's port).
DEFAULT_LISTEN: Final = ("tcp/0.0.0.0:7447",)
#: Where ``monitor`` and ``explain`` look for the network without ``--zenoh-*`` options.
DEFAULT_ROUTER: Final = "tcp/127.0.0.1:7447"

# Zenoh's JSON5 errors read 'Json5Err(Message { msg: "<the message>", location: ... })'.
_JSON5_MSG: Final = re.compile(r'msg: "(.*?)(?<!\\)"')
# <protocol>/<address>[#<config>], as service.runtime.bus checks it, for a message
# naming the option.
_ENDPOINT: Final = re.compile(r"^[a-z][a-z0-9-]*/\S+$")

EXIT_OK: Final = 0
EXIT_FAILURE: Final = 1
EXIT_USAGE: Final = 2


class RouterConfigError(ValueError):
    """The router's configuration (file or endpoints) is invalid; the message says which part."""


def router_config(
    *,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_path: str | Path | None = None,
) -> zenoh.Config:
    """The ``zenoh.Config`` of a router session.

    config_path: a Zenoh JSON5 config (as zenohd reads it); its ``mode`` must
    be ``"router"``. Without one: mode router, multicast scouting off, listen
    on :data:`DEFAULT_LISTEN`.
    listen / connect: endpoints such as ``tcp/127.0.0.1:7447``; when given
    they replace the file's (Zenoh rejects a malformed one here).
    Raises :class:`RouterConfigError` naming the file, key or endpoint.
    """
    import zenoh

    if config_path is not None:
        path = Path(config_path)
        if not path.is_file():
            msg = f"router config file not found: {path}"
            raise RouterConfigError(msg)
        try:
            cfg = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            msg = f"router config {path} is not a valid Zenoh config: {exc}"
            raise RouterConfigError(msg) from None
        mode = json.loads(cfg.get_json("mode"))
        if mode != "router":
            msg = f'router config {path}: mode must be "router", got {mode!r}'
            raise RouterConfigError(msg)
    else:
        cfg = zenoh.Config()
        _insert(cfg, "mode", "router")
        # Only sessions that name this router reach it: nothing is found by accident.
        _insert(cfg, "scouting/multicast/enabled", False)
        if not listen:
            listen = DEFAULT_LISTEN
    for option, endpoints in (("--listen", listen), ("--connect", connect)):
        for ep in endpoints:
            if not isinstance(ep, str) or not _ENDPOINT.match(ep):
                msg = (
                    f"{option} {ep!r} is not a Zenoh endpoint "
                    "(<protocol>/<address>, e.g. tcp/0.0.0.0:7447)"
                )
                raise RouterConfigError(msg)
    if listen:
        _insert(cfg, "listen/endpoints", list(listen))
    if connect:
        _insert(cfg, "connect/endpoints", list(connect))
    return cfg


def _insert(cfg: zenoh.Config, key: str, value: object) -> None:
    import zenoh

    try:
        cfg.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        # Zenoh's message names the rule ("Endpoints must be of the form <protocol>/<address>").
        msg = f"{key} = {value!r} rejected: {_first_line(exc)}"
        raise RouterConfigError(msg) from None


def _first_line(exc: BaseException) -> str:
    """The readable part of a Zenoh error: no JSON5 wrapper, no Rust source location."""
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    if (m := _JSON5_MSG.search(text)) is not None:
        text = m.group(1)
    return text.split(" at /", 1)[0]


def listen_endpoints(cfg: zenoh.Config) -> list[str]:
    """The endpoints a router session with ``cfg`` listens on (Zenoh's per-mode form resolved)."""
    value: Any = json.loads(cfg.get_json("listen/endpoints"))
    if isinstance(value, dict):  # {"router": [...], "peer": [...], ...}
        value = value.get("router", [])
    return [str(v) for v in value]


def run_router(cfg: zenoh.Config, stop: threading.Event) -> None:
    """Open a router session on ``cfg``, serve until ``stop`` is set, close it.

    Raises ``zenoh.ZError`` if the session cannot start (e.g. the port is taken).
    """
    import zenoh

    lock = threading.Lock()
    connected: set[str] = set()

    def on_transport(event: zenoh.TransportEvent) -> None:  # Zenoh thread: only log
        t = event.transport
        zid, what = str(t.zid), str(t.whatami).rsplit(".", 1)[-1].lower()
        with lock:
            if event.kind == zenoh.SampleKind.PUT:
                connected.add(zid)
                verb = "connected"
            else:
                connected.discard(zid)
                verb = "left"
            n = len(connected)
        log.info("%s %s %s (%d session%s)", what, zid, verb, n, "" if n == 1 else "s")

    session = zenoh.open(cfg)
    try:
        listener = session.info.declare_transport_events_listener(on_transport, history=True)
        try:
            endpoints = ", ".join(listen_endpoints(cfg)) or "(no listen endpoint)"
            # One line on stdout: what operators (and tests) wait for before connecting.
            print(f"travmap router {session.zid()} listening on {endpoints}", flush=True)
            # Timed waits: a signal may land on one of Zenoh's threads, and Python runs its
            # handler only when the main thread next runs bytecode.
            while not stop.wait(0.1):
                pass
        finally:
            listener.undeclare()  # type: ignore[no-untyped-call]
    finally:
        session.close()  # type: ignore[no-untyped-call]


def operator_bus_config(args: argparse.Namespace) -> BusConfig:
    """How ``monitor`` and ``explain`` join: the ``--zenoh-*`` options, else dial the local router.

    Mode defaults to ``peer``, which works against a router and against a
    service that listens itself; scouting stays off.
    """
    from service.runtime.bus import BusConfig

    listen = tuple(getattr(args, "zenoh_listen", None) or ())
    connect = tuple(getattr(args, "zenoh_connect", None) or ())
    if not listen and not connect:
        connect = (DEFAULT_ROUTER,)
    return BusConfig(
        mode=getattr(args, "zenoh_mode", None) or "peer",
        listen=listen,
        connect=connect,
        tls_root_ca=getattr(args, "zenoh_tls_ca", None),
        tls_cert=getattr(args, "zenoh_tls_cert", None),
        tls_key=getattr(args, "zenoh_tls_key", None),
    )


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = sub.add_parser(
        "router",
        help="run a Zenoh router (for edge/cloud deployments without zenohd)",
        description=(
            "Open a Zenoh session in router mode and relay pub/sub, queries and liveliness "
            "between the sessions connected to it, until SIGINT/SIGTERM. The config file is "
            "the one zenohd reads (deploy/zenoh/router.json5). Use -v to log sessions as "
            "they connect and leave."
        ),
    )
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=(
            "listen on ENDPOINT (repeatable; replaces the config file's); default "
            f"{DEFAULT_LISTEN[0]} without --config"
        ),
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="also dial ENDPOINT, e.g. another router tcp/cloud.example:7447 (repeatable)",
    )
    p.add_argument("--config", metavar="FILE", help="Zenoh JSON5 config, as for zenohd -c FILE")
    p.add_argument(
        "--acl-blocks",
        nargs="+",
        metavar="KIND:NAME",
        help=(
            "print the access-control entries of a fleet robot (robot:carter3, certificate "
            "CN travmap-robot-carter3: writes only travmap/fleet/evidence/carter3) or a "
            "worker (worker:gpu2, CN travmap-worker-gpu2) to paste into "
            "deploy/zenoh/router-secure.json5, and exit. Zenoh's ACL cannot put a "
            "certificate's name into a key, so each name has rules of its own"
        ),
    )
    p.set_defaults(func=main)
    return p


def main(args: argparse.Namespace) -> int:
    import zenoh

    if args.acl_blocks:
        from service.acl_blocks import format_entries, parse_spec

        try:
            specs = [parse_spec(s) for s in args.acl_blocks]
        except ValueError as exc:
            print(f"travmap router: --acl-blocks {exc}", file=sys.stderr)
            return EXIT_USAGE
        print("\n".join(format_entries(kind, name) for kind, name in specs))
        return EXIT_OK
    try:
        cfg = router_config(
            listen=args.listen or (), connect=args.connect or (), config_path=args.config
        )
    except RouterConfigError as exc:
        print(f"travmap router: {exc}", file=sys.stderr)
        return EXIT_USAGE

    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        run_router(cfg, stop)
    except zenoh.ZError as exc:
        where = ", ".join(listen_endpoints(cfg))
        print(f"travmap router: cannot start (listen {where}): {_first_line(exc)}", file=sys.stderr)
        return EXIT_FAILURE
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return EXIT_OK
