"""The ``travmap`` command line: one entry point, a subcommand per module.

Each subcommand lives in its own module that exposes
``add_parser(subparsers) -> argparse.ArgumentParser`` (which sets
``func=main``) and ``main(args) -> int``. Modules are imported only to build
the parser, so ``travmap --help`` stays fast; heavy imports sit inside
``main``. Exit status: 0 success, 1 runtime failure, 2 bad input or usage.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

__all__ = ["main"]

# (module, one-line help). Order is the order of `travmap --help`.
COMMANDS: tuple[tuple[str, str], ...] = (
    ("service.cli.demo", "run the whole system on the simulated arena and score it"),
    ("service.cli.experiment", "the paper's tables and paper vs improved, on a virtual clock"),
    ("service.cli.serve", "run the traversability service on a Zenoh network"),
    ("service.cli.worker", "run one perception worker (segmentation or VLM) for the pool"),
    ("service.cli.grid", "batch geometric layers (slope, step, roughness) from a point cloud"),
    ("service.cli.map", "map a rosbag2 / ROS 1 bag offline (slope, friction, traversability)"),
    ("service.cli.replay", "publish a rosbag2 / ROS 1 bag onto travmap's Zenoh keys (live serve)"),
    ("service.cli.sim", "the simulated arena: record to MCAP, ground truth, random scenes"),
    ("service.cli.monitor", "watch a running service: maps, health, counters (live)"),
    ("service.cli.explain", "ask the service why a cell has its cost"),
    (
        "service.cli.plan",
        "plan a least-cost path between two points, on a saved map or the live one",
    ),
    ("service.cli.fleet", "keep the fleet's material table: every robot's slip evidence, durable"),
    ("service.cli.router", "run a Zenoh router (for edge/cloud deployments without zenohd)"),
    ("service.cli.bench", "benchmarks against named peers, printed side by side"),
    ("service.cli.soak", "replay the arena in a loop against the service; RSS, drops, latency"),
    ("service.runtime.config", "print or check the configuration"),
)

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The full parser, or (``only``) one with just that subcommand, which imports less."""
    parser = argparse.ArgumentParser(
        prog="travmap",
        description=(
            "Traversability maps for sloped, material-diverse terrain: slope from LiDAR, "
            "friction from RGB-D through a VLM and a segmenter, fused as "
            "T = mu*cos(alpha) - sin(alpha) and published over Zenoh."
        ),
    )
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module_name, _help in COMMANDS:
        if only is not None and module_name != only:
            continue
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            continue
        module.add_parser(sub)
    return parser


def _command_module(argv: Sequence[str]) -> str | None:
    """The module of the subcommand named first in ``argv``, if any."""
    for arg in argv:
        if arg.startswith("-"):
            continue
        for module_name, _help in COMMANDS:
            if module_name.rsplit(".", 1)[-1].removesuffix("_cmd") == arg:
                return module_name
        return None
    return None


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(_command_module(argv))
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from workers.secrets import RedactingFilter

    for handler in logging.getLogger().handlers:
        # API keys never reach a log line, whoever logged them.
        handler.addFilter(RedactingFilter())
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    try:
        rc: int = args.func(args)
    except KeyboardInterrupt:
        return 130
    return rc


if __name__ == "__main__":
    sys.exit(main())
