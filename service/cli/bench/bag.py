"""``travmap bench bag``: ``travmap map`` over a synthetic 128-beam LiDAR bag, vs real time.

Writes (untimed) a rosbag2 MCAP with an organised Ouster-layout PointCloud2
(``--beams`` x ``--columns``, 48-byte points, 8 % NaN no-returns) at
``--hz``, TF at 20 Hz, for ``--duration`` seconds of a robot driving over a
ramp (:mod:`service.ros2.synthetic`), then runs the same code path as
``travmap map`` over it — bag reading, conversion, pose lookup, geometry
and fusion after every scan — then writes the map as ``travmap map --out``
does (:func:`service.store.map_export.export_map`, into a temporary folder),
and reports the wall time as a multiple of real time (the target: >= 20x,
issue 22, with one core for the mapping and one for the reader).

It prints the CPU time per scan of each stage, from the threads' own CPU
clocks (``time.thread_time``: a busy machine slows them less than the wall
clock): the reader's ``read`` (bag I/O and decompression), ``decode`` (CDR to
message), ``convert`` (no-return drop, range gate, TF); the mapping thread's
``transform`` (sensor to world), ``geometry`` (vertical filter, moments,
plane fits), ``fusion`` (friction, eqs. 4-10: none without perception),
``traversability`` (eqs. 11-18, step rule), ``other`` (pipelines, pose
look-ups, the loop); ``output`` (the export, once, per scan of the bag).
``--baseline`` maps the bag a second time with rosbags' full deserialiser for
the PointCloud2 (the path before :mod:`service.ros2.cdr_cloud`) and prints it
beside, from the same bag in the same run.

Unlike the kernel benchmarks this one is not pinned to one thread: the map
reads the bag in a second thread, as ``travmap map`` does.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["add_arguments", "format_table", "run"]

TARGET_X = 20.0
STAGES = ("read", "decode", "convert", "transform", "geometry", "fusion",
          "traversability", "other", "output")  # fmt: skip
READER_STAGES = frozenset({"read", "decode", "convert"})


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=30.0, help="bag length, s (default 30)")
    parser.add_argument("--hz", type=float, default=10.0, help="LiDAR rate (default 10)")
    parser.add_argument("--beams", type=int, default=128, help="LiDAR rows (default 128)")
    parser.add_argument("--columns", type=int, default=1024, help="LiDAR columns (default 1024)")
    parser.add_argument(
        "--storage", choices=("mcap", "sqlite3"), default="mcap", help="rosbag2 storage"
    )
    parser.add_argument(
        "--compress", action="store_true", help="zstd-compress the bag (MCAP chunks / sqlite file)"
    )
    parser.add_argument(
        "--camera", action="store_true", help="also record a 64x48 RGB-D camera at 5 Hz"
    )
    parser.add_argument(
        "--keep", type=Path, default=None, metavar="DIR", help="write the bag here and keep it"
    )
    parser.add_argument(
        "--bag", type=Path, default=None, metavar="PATH",
        help="map this bag (e.g. one written by --keep) instead of writing a new one",
    )  # fmt: skip
    parser.add_argument(
        "--baseline", action="store_true",
        help="map it again with rosbags' full PointCloud2 deserialiser and print both",
    )  # fmt: skip


def _map_once(path: Path, *, cloud_views: bool) -> dict[str, Any]:
    """Map the bag at ``path`` and export it (timed apart); the figures of one run."""
    from service.bag_mapper import BagMapper
    from service.ros2.bag import Bag
    from service.runtime.config import load_config
    from service.store.map_export import export_map

    cfg = load_config(None)
    with Bag(path) as bag:
        choice = bag.choose()
        mapper = BagMapper(cfg, world_frame="map", cloud_views=cloud_views)
        result = mapper.run(bag, choice)
    with tempfile.TemporaryDirectory(prefix="travmap-bench-bag-out-") as out:
        t0, c0 = time.perf_counter(), time.thread_time()
        export_map(mapper.map, Path(out))
        out_wall, out_cpu = time.perf_counter() - t0, time.thread_time() - c0
    scans = max(result.stats["scans"], 1)
    stages = dict(result.stages, output=out_cpu)
    wall = result.wall_s + out_wall
    reader = sum(stages[k] for k in READER_STAGES)
    mapping = sum(v for k, v in stages.items() if k not in READER_STAGES)
    return {
        "scans": result.stats["scans"],
        "bag_s": result.bag_s,
        "map_wall_s": result.wall_s,
        "output_wall_s": out_wall,
        "wall_s": wall,
        "ms_per_scan": 1e3 * wall / scans,
        "speed_x_real_time": result.bag_s / wall if wall > 0 else float("inf"),
        "map_cpu_s": result.cpu_s + out_cpu,
        "cpu_ms_per_scan": 1e3 * (result.cpu_s + out_cpu) / scans,
        "cpu_main_s": result.cpu_main_s,
        "cpu_reader_s": result.cpu_reader_s,
        "cpu_ms_per_scan_by_stage": {k: 1e3 * stages.get(k, 0.0) / scans for k in STAGES},
        "cpu_ms_per_scan_mapping": 1e3 * mapping / scans,
        "cpu_ms_per_scan_reader": 1e3 * reader / scans,
        # One core for the mapping (and output), one for the reader: the busier
        # bounds the wall time on two free cores.
        "speed_x_real_time_2_free_cores": (
            result.bag_s / max(mapping, reader) if max(mapping, reader) > 0 else None
        ),
        "speed_x_real_time_1_core": (
            result.bag_s / (mapping + reader) if mapping + reader > 0 else None
        ),
        "no_pose": result.stats["no_pose"],
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    from service.ros2.synthetic import write_ramp_bag

    if not (args.duration > 0 and args.hz > 0 and args.beams > 0 and args.columns > 0):
        msg = "--duration, --hz, --beams and --columns must be > 0"
        raise ValueError(msg)
    with tempfile.TemporaryDirectory(prefix="travmap-bench-bag-") as tmp:
        points_per_scan: int | None = args.beams * args.columns
        write_s: float | None = None
        if args.bag is not None:
            path = args.bag
            if not path.exists():
                msg = f"--bag {path}: no such file or directory"
                raise ValueError(msg)
            points_per_scan = None
        else:
            base = args.keep if args.keep is not None else Path(tmp)
            base.mkdir(parents=True, exist_ok=True)
            path = base / ("bench.mcap" if args.storage == "mcap" else "bench_bag")
            t0 = time.perf_counter()
            written = write_ramp_bag(
                path, storage=args.storage, duration_s=args.duration, lidar_hz=args.hz,
                beams=args.beams, columns=args.columns, camera=args.camera,
                compress=args.compress,
            )  # fmt: skip
            write_s = time.perf_counter() - t0
            points_per_scan = written.points_per_scan
        size = (
            path.stat().st_size if path.is_file() else sum(p.stat().st_size for p in path.iterdir())
        )
        now = _map_once(path, cloud_views=True)
        before = _map_once(path, cloud_views=False) if args.baseline else None
    speed = now["speed_x_real_time"]
    return {
        **now,
        "points_per_scan": points_per_scan,
        "bag_mb": size / 1e6,
        "write_s": write_s,
        "target_x": TARGET_X,
        "meets_target": speed >= TARGET_X,
        "storage": "bag " + str(args.bag) if args.bag is not None
        else args.storage + (" zstd" if args.compress else ""),
        "baseline": before,
    }  # fmt: skip


def format_table(r: dict[str, Any]) -> str:
    from service.cli.bench.common import table

    base = r.get("baseline")
    head_cols: tuple[str, ...] = ("CPU ms/scan", "rosbags decode") if base else ("CPU ms/scan",)
    rows: list[tuple[str, ...]] = []

    def row(name: str, now: float, was: float | None) -> None:
        cells = [name, f"{now:.2f}"]
        if base is not None:
            cells.append(f"{was:.2f}" if was is not None else "")
        rows.append(tuple(cells))

    for k in STAGES:
        row(f"  {k}", r["cpu_ms_per_scan_by_stage"][k],
            base["cpu_ms_per_scan_by_stage"][k] if base else None)  # fmt: skip
    row("reader thread (read+decode+convert)", r["cpu_ms_per_scan_reader"],
        base["cpu_ms_per_scan_reader"] if base else None)  # fmt: skip
    row("mapping thread (the rest)", r["cpu_ms_per_scan_mapping"],
        base["cpu_ms_per_scan_mapping"] if base else None)  # fmt: skip
    real_ms = 1e3 * r["bag_s"] / max(r["scans"], 1)
    row("real time", real_ms, real_ms if base else None)

    def x(d: dict[str, Any], key: str) -> str:
        v = d.get(key)
        return f"{v:.1f}x" if v is not None else "n/a"

    speeds = [
        ("wall clock, this machine now", "speed_x_real_time"),
        ("CPU, one free core per thread", "speed_x_real_time_2_free_cores"),
        ("CPU, all on one core", "speed_x_real_time_1_core"),
    ]
    speed_rows = [(name, x(r, key), *((x(base, key),) if base else ())) for name, key in speeds]
    npts = r.get("points_per_scan")
    pts = f" of {npts:,} points" if npts else ""
    written = f" (written in {r['write_s']:.1f} s, untimed)" if r.get("write_s") else ""
    head = f"{r['scans']} scans{pts}, {r['bag_mb']:.0f} MB {r['storage']} bag{written}"
    verdict = "meets" if r["meets_target"] else "MISSES"
    return "\n".join([
        head,
        table(rows, header=("stage", *head_cols)),
        "",
        table(speed_rows, header=("speed (bag time / time)", "now",
                                  *(("rosbags decode",) if base else ()))),
        f"wall clock {verdict} the >= {r['target_x']:g}x target on this machine now "
        f"(map {r['map_wall_s']:.2f} s + output {r['output_wall_s']:.2f} s for "
        f"{r['bag_s']:.1f} s of bag)",
    ])  # fmt: skip
