"""``travmap bench bag``: ``travmap map`` over a synthetic 128-beam LiDAR bag, vs real time.

Writes (untimed) a rosbag2 MCAP with an organised Ouster-layout PointCloud2
(``--beams`` x ``--columns``, 48-byte points, 8 % NaN no-returns) at
``--hz``, TF at 20 Hz, for ``--duration`` seconds of a robot driving over a
ramp (:mod:`service.ros2.synthetic`), then runs the same code path as
``travmap map`` over it — bag reading, conversion, pose lookup, geometry
and fusion after every scan — and reports the wall time as a multiple of
real time. The peer is real time itself (the target is >= 10x on 2 cores).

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

TARGET_X = 10.0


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


def run(args: argparse.Namespace) -> dict[str, Any]:
    from service.bag_mapper import BagMapper
    from service.config import load_config
    from service.ros2.bag import Bag
    from service.ros2.synthetic import write_ramp_bag

    if not (args.duration > 0 and args.hz > 0 and args.beams > 0 and args.columns > 0):
        msg = "--duration, --hz, --beams and --columns must be > 0"
        raise ValueError(msg)
    with tempfile.TemporaryDirectory(prefix="travmap-bench-bag-") as tmp:
        base = args.keep if args.keep is not None else Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        path = base / ("bench.mcap" if args.storage == "mcap" else "bench_bag")
        t0 = time.perf_counter()
        written = write_ramp_bag(
            path, storage=args.storage, duration_s=args.duration, lidar_hz=args.hz,
            beams=args.beams, columns=args.columns, camera=args.camera, compress=args.compress,
        )  # fmt: skip
        write_s = time.perf_counter() - t0
        size = (
            path.stat().st_size if path.is_file() else sum(p.stat().st_size for p in path.iterdir())
        )
        cfg = load_config(None)
        with Bag(path) as bag:
            choice = bag.choose()
            mapper = BagMapper(cfg, world_frame="map")
            result = mapper.run(bag, choice)
    scans = result.stats["scans"]
    speed = result.bag_s / result.wall_s if result.wall_s > 0 else float("inf")
    return {
        "bag_s": result.bag_s,
        "scans": scans,
        "points_per_scan": written.points_per_scan,
        "bag_mb": size / 1e6,
        "write_s": write_s,
        "map_wall_s": result.wall_s,
        "ms_per_scan": 1e3 * result.wall_s / scans if scans else None,
        "speed_x_real_time": speed,
        "map_cpu_s": result.cpu_s,
        "cpu_ms_per_scan": 1e3 * result.cpu_s / scans if scans else None,
        # Bag time over CPU time: the speed with one core to itself doing all of it
        # (reader and kernels), i.e. a floor for two free cores; the wall-clock speed
        # depends on what else the machine runs.
        "speed_x_real_time_cpu": result.bag_s / result.cpu_s if result.cpu_s > 0 else None,
        # The CPU times of the two serial streams of work (reading; mapping, whose
        # kernels run in worker threads one call at a time): with two free cores the
        # busier bounds the wall time, so bag time over it is what two idle cores give.
        "cpu_main_s": result.cpu_main_s,
        "cpu_reader_s": result.cpu_reader_s,
        "speed_x_real_time_2_free_cores": (
            result.bag_s / max(result.cpu_main_s, result.cpu_reader_s)
            if max(result.cpu_main_s, result.cpu_reader_s) > 0
            else None
        ),
        "target_x": TARGET_X,
        "meets_target": speed >= TARGET_X,
        "no_pose": result.stats["no_pose"],
        "storage": args.storage + (" zstd" if args.compress else ""),
    }


def format_table(r: dict[str, Any]) -> str:
    from service.cli.bench.common import table

    real_ms = 1e3 * r["bag_s"] / max(r["scans"], 1)
    cpu_x = r["speed_x_real_time_cpu"] or float("nan")
    rows = [
        ("travmap map, wall", f"{r['map_wall_s']:.2f}", f"{r['ms_per_scan']:.1f}",
         f"{r['speed_x_real_time']:.1f}x"),
        ("travmap map, CPU", f"{r['map_cpu_s']:.2f}", f"{r['cpu_ms_per_scan']:.1f}",
         f"{cpu_x:.1f}x"),
        ("  mapping CPU", f"{r['cpu_main_s']:.2f}",
         f"{1e3 * r['cpu_main_s'] / max(r['scans'], 1):.1f}", ""),
        ("  reader CPU", f"{r['cpu_reader_s']:.2f}",
         f"{1e3 * r['cpu_reader_s'] / max(r['scans'], 1):.1f}", ""),
        ("real time", f"{r['bag_s']:.2f}", f"{real_ms:.1f}", "1.0x"),
    ]  # fmt: skip
    head = (
        f"{r['scans']} scans of {r['points_per_scan']:,} points, {r['bag_mb']:.0f} MB "
        f"{r['storage']} bag (written in {r['write_s']:.1f} s, untimed)"
    )
    verdict = "meets" if r["meets_target"] else "MISSES"
    return "\n".join([
        head,
        table(rows, header=("", "s", "ms/scan", "speed")),
        f"wall clock {verdict} the >= {r['target_x']:g}x target on this machine now; "
        f"CPU time alone: {cpu_x:.1f}x on one core, "
        f"{r['speed_x_real_time_2_free_cores'] or float('nan'):.1f}x on two free cores "
        "(bag time / the busier stream's CPU time)",
    ])  # fmt: skip
