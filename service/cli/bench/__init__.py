"""``travmap bench NAME``: our kernels and components beside named peers (see ``BENCHES``).

Each benchmark is a module of this package exposing
``add_arguments(parser)`` and ``run(args) -> dict`` (the JSON result), and,
optionally, ``format_table(result) -> str`` for the readable table (a plain
key/value listing otherwise). ``main`` prints the table, then the JSON object
as the last stdout line; ``--json`` prints only that line.

The modules are imported only when their benchmark runs (they pull in numba,
OpenCV, Open3D), so ``travmap --help`` stays fast; a module that is not
installed gives a "not available" message and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from types import ModuleType
from typing import Any

__all__ = ["BENCHES", "add_parser", "main"]

EXIT_OK = 0
EXIT_USAGE = 2

# name -> one-line help
BENCHES: dict[str, str] = {
    "geometry": "slope kernels (moments + plane fit) on a LiDAR scan vs Open3D normals",
    "projection": "mask -> grid projection of one RGB-D frame vs the reference",
    "fusion": "traversability + interpolation over a grid vs the references",
    "sam3": "sam3-onnx pre/post-processing of an 848x480 frame, 3 prompts, vs the references",
    "pool": "perception pool dispatch, VLM client overhead, JPEG vs raw frames vs direct",
    "bag": "travmap map over a synthetic 128-beam LiDAR bag, as a multiple of real time",
    "live": "monitor CPU and page latency (publication -> drawn) vs a bare subscriber",
    "dem": "slope on coarse cells of the real airborne tile vs Horn / gdaldem slope",
    "map": "a synthetic 2 km drive: memory, time per scan, publish bytes vs distance",
    "ros2": "OccupancyGrid CDR encoding vs rosbags and pure Python; bytes per window update",
    "plan": "A* on a 400x400 traversability grid vs scikit-image's MCP_Geometric",
    "traction": "the slip estimator's cost per odometry message vs a plain scipy likelihood",
}


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "bench",
        help="benchmarks against named peers, printed side by side",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    sub = p.add_subparsers(dest="bench", metavar="BENCH")
    for name, text in BENCHES.items():
        # The benchmark's own options are only known once its module is
        # imported, which waits for ``main``: until then its arguments are
        # collected verbatim (no option prefix, no -h of its own).
        b = sub.add_parser(name, help=text, add_help=False, prefix_chars="\0")
        b.add_argument("bench_argv", nargs="*")
    p.set_defaults(func=main, bench=None, bench_argv=[])
    return p


def _load(name: str) -> ModuleType | None:
    module_name = f"{__name__}.{name}"
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name != module_name:
            raise
        return None


def _build_parser(name: str, module: ModuleType) -> argparse.ArgumentParser:
    # "resolve": a module that defines --json itself wins over ours.
    parser = argparse.ArgumentParser(
        prog=f"travmap bench {name}", description=BENCHES.get(name), conflict_handler="resolve"
    )
    parser.add_argument(
        "--json", action="store_true", help="print only the JSON result line, no table"
    )
    module.add_arguments(parser)
    return parser


def _format_plain(result: dict[str, Any]) -> str:
    width = max((len(k) for k in result), default=0)
    return "\n".join(f"{k.ljust(width)}  {v}" for k, v in result.items())


def main(args: argparse.Namespace) -> int:
    from service.cli.bench.common import print_json_last, single_thread

    name = args.bench
    if name is None:
        names = ", ".join(BENCHES)
        print(f"travmap bench: choose a benchmark: {names}", file=sys.stderr)
        return EXIT_USAGE
    single_thread()  # before the benchmark imports numba / Open3D
    module = _load(name)
    if module is None:
        print(
            f"travmap bench {name}: not available "
            f"(module service.cli.bench.{name} is not installed)",
            file=sys.stderr,
        )
        return EXIT_USAGE
    parser = _build_parser(name, module)
    opts = parser.parse_args(args.bench_argv)  # exits 2 on bad options, 0 on --help
    try:
        result: dict[str, Any] = module.run(opts)
    except ValueError as exc:
        print(f"travmap bench {name}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if not opts.json:
        formatter = getattr(module, "format_table", None)
        print(formatter(result) if formatter is not None else _format_plain(result))
    print_json_last(result)
    return EXIT_OK
