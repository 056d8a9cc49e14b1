"""``travmap fleet``: the fleet's material table, on the cloud side.

Every robot's service publishes what its wheels felt per material (slip
evidence, :mod:`workers.traction`) on ``travmap/fleet/evidence/<robot>``.
This node keeps all of it in a SQLite table (``--db``), durable across
restarts, and answers ``travmap/fleet/table`` so a robot that joins gets what
the others learned, even from robots that are offline now. Run it beside the
perception workers: ``travmap fleet --db /var/lib/travmap/fleet.sqlite
--zenoh-connect tcp/ROUTER:7447``.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from typing import Any

__all__ = ["add_parser", "main"]

log = logging.getLogger(__name__)


def add_parser(sub: Any) -> argparse.ArgumentParser:
    from service.cli.serve import add_common_bus_arguments

    p: argparse.ArgumentParser = sub.add_parser(
        "fleet",
        help="keep the fleet's material table (slip evidence of every robot), durable",
        description=(
            "The fleet's material table, on the cloud side. Every robot's service publishes "
            "what its wheels felt per material (slip evidence) on "
            "travmap/fleet/evidence/<robot> (with learning.fleet = true). This node keeps all "
            "of it in a SQLite table (--db), durable across restarts, and answers "
            "travmap/fleet/table, so a robot that joins gets what the others learned, even "
            "from robots that are offline now. Run it beside the perception workers, e.g. "
            "travmap fleet --db /var/lib/travmap/fleet.sqlite --zenoh-mode client "
            "--zenoh-connect tcp/ROUTER:7447"
        ),
    )
    p.add_argument(
        "--db", metavar="FILE", default="fleet.sqlite",
        help="the SQLite table (created if absent; default ./fleet.sqlite)",
    )  # fmt: skip
    p.add_argument(
        "--config", metavar="FILE", help="TOML config: its [bus] is used, e.g. deploy/cloud.toml"
    )
    add_common_bus_arguments(p)
    p.set_defaults(func=main)
    return p


async def _run(args: argparse.Namespace, cfg: Any) -> int:
    from service.cli.serve import bus_config, install_stop_signals
    from service.fleet.node import FleetNode
    from service.fleet.table import FleetTable
    from service.runtime.bus import Bus
    from service.runtime.keys import Keys

    stop = asyncio.Event()
    install_stop_signals(stop)
    with FleetTable(args.db) as table:
        async with Bus.open(bus_config(cfg)) as bus:
            node = FleetNode(bus, Keys(robot=cfg.bus.robot), table)
            node.start()  # the queryable exists before the line that says we are ready
            print(
                f"travmap fleet: table {table.path} {table.counts()}", file=sys.stderr, flush=True
            )
            await node.run(stop)
            log.info("fleet: stopping, %s, %s", dict(node.stats), table.counts())
    return 0


def main(args: argparse.Namespace) -> int:
    from service.cli.serve import apply_cli_overrides
    from service.runtime.bus import BusError
    from service.runtime.config import ConfigError, load_config

    try:
        cfg = apply_cli_overrides(load_config(args.config), args)
    except (ConfigError, ValueError) as exc:
        print(f"travmap fleet: {exc}", file=sys.stderr)
        return 2
    try:
        return asyncio.run(_run(args, cfg))
    except ValueError as exc:  # a --db that is not an SQLite file
        print(f"travmap fleet: {exc}", file=sys.stderr)
        return 2
    except BusError as exc:
        print(f"travmap fleet: {exc}", file=sys.stderr)
        return 1
