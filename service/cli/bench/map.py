"""``travmap bench map``: a long synthetic drive through the real map code.

A LiDAR-only drive (``workers.sim.drive``: hills and 10 deg ramps, 10 Hz,
128 beams) of ``--distance-m`` metres goes scan by scan through
``TerrainMap.integrate_scan`` (range gate, vertical filter, moments, slope
fit) and ``update_traversability`` (traversability, interpolation), and the
rolling window around the robot is read as the service would publish it
(``TerrainMap.local_window``, the occupancy and interpolation layers).

Two runs, each in its own process so that their memory does not mix:

* **bounded**: the resident window capped at ``--resident-mb`` of layers;
  far tiles go to a ``DiskTileStore`` in a temporary folder (or ``--store``);
* **lifted**: no bound (the window grows over the whole drive), to show
  where memory would go.

Every ``--every-m`` metres it prints, per run: the process's RSS (MB; also
after ``malloc_trim``, without the C allocator's free pages), the map's
resident layers (MB), tiles in the store, the median time per scan
(ms, generation of the synthetic scan not included), the bytes of the
rolling window and of the changed window (what a publication of one update
carries), and, for comparison, the bytes of the whole resident map (what a
whole-map publication would carry). Flat in distance is the goal.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import queue
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from service.cli.bench.common import table

__all__ = ["add_arguments", "format_table", "run"]

PUBLISHED = ("trav", "interp")
"""The layers a traversability publication carries (occupancy and its mask)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--distance-m", type=float, default=2000.0, help="length of the drive, m (2000)"
    )
    parser.add_argument("--beams", type=int, default=128, help="LiDAR rings (128)")
    parser.add_argument(
        "--columns", type=int, default=512, help="azimuth columns per ring (512, an OS1 mode)"
    )
    parser.add_argument("--speed", type=float, default=10.0, help="robot speed, m/s (10)")
    parser.add_argument("--rate", type=float, default=10.0, help="LiDAR rate, Hz (10)")
    parser.add_argument("--resolution", type=float, default=0.25, help="cell edge, m (0.25)")
    parser.add_argument(
        "--resident-mb", type=float, default=64.0, help="bound on resident layers, MB (64)"
    )
    parser.add_argument(
        "--radius", type=float, default=20.0, help="half-side of the rolling window, m (20)"
    )
    parser.add_argument("--every-m", type=float, default=200.0, help="report every, m (200)")
    parser.add_argument(
        "--no-lifted", dest="lifted", action="store_false", help="skip the run without a bound"
    )
    parser.add_argument(
        "--store", type=Path, default=None, help="tile store folder (default: a temporary one)"
    )


def _check(args: argparse.Namespace) -> None:
    for name in ("distance_m", "speed", "rate", "resolution", "resident_mb", "radius", "every_m"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            msg = f"--{name.replace('_', '-')} must be a finite number > 0, got {v}"
            raise ValueError(msg)
    if args.beams < 2 or args.columns < 2:
        msg = f"--beams and --columns must be >= 2, got {args.beams}, {args.columns}"
        raise ValueError(msg)
    if args.every_m > args.distance_m:
        msg = f"--every-m ({args.every_m}) must not exceed --distance-m ({args.distance_m})"
        raise ValueError(msg)


def _rss_mb() -> float:
    """Resident set size of this process now (not the peak), MB."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def _trimmed_rss_mb() -> float | None:
    """RSS after the C allocator returns its free pages to the OS (glibc
    ``malloc_trim``): the memory in use, without the allocator's slack. None
    where there is no glibc."""
    import ctypes
    import ctypes.util
    import gc

    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        libc = ctypes.CDLL(name)
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    gc.collect()
    trim(0)
    return _rss_mb()


def _drive(args: argparse.Namespace, bounded: bool, store_dir: str | None) -> dict[str, Any]:
    """One run (in a child process): the per-checkpoint rows and the end checks."""
    import numpy as np

    from service.store.tiles import DiskTileStore
    from workers.sim.drive import DriveParams, drive
    from workers.terrain_map import MapParams, TerrainMap
    from workers.traversability import TravParams

    params = MapParams(
        resolution=args.resolution,
        max_extent_m=400.0 if bounded else math.inf,
        max_resident_mb=args.resident_mb if bounded else None,
        # LiDAR only: traversability from the slope with an assumed friction,
        # so update_traversability does its full work.
        trav=TravParams(mu_default=0.6),
    )
    store = None
    if bounded:
        assert store_dir is not None
        store = DiskTileStore(Path(store_dir), resolution=args.resolution, tile_cells=64)
    m = TerrainMap(params, store=store)
    dp = DriveParams(
        distance_m=args.distance_m,
        speed_mps=args.speed,
        rate_hz=args.rate,
        beams=args.beams,
        columns=args.columns,
    )
    rows: list[dict[str, Any]] = []
    times: list[float] = []
    changed_b: list[int] = []
    window_b = 0
    next_mark = args.every_m
    label = "bounded" if bounded else "lifted"
    per_cell = sum(m.layers[n].itemsize for n in PUBLISHED) if m.spec else 5
    t_start = time.perf_counter()
    for sc in drive(dp):
        t0 = time.perf_counter()
        m.integrate_scan(sc.points_s, sc.T_w_s, sc.stamp_s, min_range=0.5, max_range=20.0)
        changed = m.update_traversability(m.take_dirty())
        x, y = float(sc.T_w_s[0, 3]), float(sc.T_w_s[1, 3])
        window_b = m.local_window((x, y), args.radius, list(PUBLISHED)).nbytes
        times.append((time.perf_counter() - t0) * 1e3)
        changed_b.append(changed.shape[0] * changed.shape[1] * per_cell)
        if sc.distance_m + 1e-6 >= next_mark or sc.distance_m + dp.step_m > args.distance_m:
            st = m.tile_stats()
            full = sum(m.layers[n].nbytes for n in PUBLISHED)
            rss = _rss_mb()
            trimmed = _trimmed_rss_mb()
            rows.append(
                {
                    "distance_m": round(sc.distance_m, 1),
                    "rss_mb": round(rss, 1),
                    "rss_trimmed_mb": None if trimmed is None else round(trimmed, 1),
                    "resident_mb": round(st.resident_bytes / 2**20, 1),
                    "resident_tiles": st.resident_tiles,
                    "stored_tiles": st.stored_tiles,
                    "stored_mb": round(st.stored_bytes / 2**20, 1),
                    "scan_ms_median": round(statistics.median(times), 2),
                    "window_kb": round(window_b / 1024, 1),
                    "changed_kb_median": round(statistics.median(changed_b) / 1024, 1),
                    "whole_map_kb": round(full / 1024, 1),
                }
            )
            print(
                f"  {label}: {sc.distance_m:7.0f} m  rss {rows[-1]['rss_mb']} MB  "
                f"{rows[-1]['scan_ms_median']} ms/scan  "
                f"({time.perf_counter() - t_start:.0f} s)",
                file=sys.stderr,
                flush=True,
            )
            times.clear()
            changed_b.clear()
            next_mark += args.every_m
    # The far end is mapped: the cells around the last pose have a slope.
    end = m.local_window((x, y), 5.0, ["alpha"]).layers["alpha"]
    st = m.tile_stats()
    return {
        "rows": rows,
        "far_end_known_pct": round(100.0 * float(np.isfinite(end).mean()), 1),
        "evictions": st.evictions,
        "loads": st.loads,
        "load_errors": st.load_errors,
        "max_resident_tiles": st.max_resident_tiles,
    }


def _child(args: argparse.Namespace, bounded: bool, store_dir: str | None, q: Any) -> None:
    from service.runtime.children import die_with_parent

    die_with_parent()  # a killed bench leaves no drive running
    try:
        q.put(("ok", _drive(args, bounded, store_dir)))
    except Exception as exc:  # the parent reports it
        q.put(("error", f"{type(exc).__name__}: {exc}"))


def _in_process(args: argparse.Namespace, bounded: bool, store_dir: str | None) -> dict[str, Any]:
    # spawn, not fork: a fork of a process with threads (a Zenoh session's, a put
    # thread's) can inherit a lock some other thread held, and the child hangs on it
    # (seen under pytest-xdist). The child loads numba's kernels from the disk cache.
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(args, bounded, store_dir, q))
    p.start()
    while True:
        try:
            status, payload = q.get(timeout=1.0)
            break
        except queue.Empty:
            if not p.is_alive():  # died before it could say why (killed, out of memory)
                msg = f"the {'bounded' if bounded else 'lifted'} run's process exited {p.exitcode}"
                raise RuntimeError(msg) from None
    p.join()
    if status != "ok":
        msg = f"the {'bounded' if bounded else 'lifted'} run failed: {payload}"
        raise RuntimeError(msg)
    result: dict[str, Any] = payload
    return result


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Both runs; the dict is the JSON result."""
    _check(args)
    from workers.sim.drive import DriveParams

    dp = DriveParams(
        distance_m=args.distance_m, speed_mps=args.speed, rate_hz=args.rate,
        beams=args.beams, columns=args.columns,
    )  # fmt: skip
    print(
        f"bench map: {dp.scans} scans over {args.distance_m:g} m "
        f"({args.beams} beams x {args.columns} columns, {args.rate:g} Hz, {args.speed:g} m/s)",
        file=sys.stderr,
        flush=True,
    )
    with tempfile.TemporaryDirectory(prefix="travmap-tiles-") as tmp:
        store_dir = str(args.store) if args.store is not None else tmp
        bounded = _in_process(args, True, store_dir)
    lifted = _in_process(args, False, None) if args.lifted else None

    def growth(rows: list[dict[str, Any]], key: str) -> float | None:
        if len(rows) < 2 or rows[0][key] <= 0:
            return None
        return round(float(rows[-1][key]) / float(rows[0][key]), 3)

    b = bounded["rows"]
    return {
        "distance_m": args.distance_m,
        "scans": dp.scans,
        "beams": args.beams,
        "columns": args.columns,
        "resolution_m": args.resolution,
        "resident_mb_bound": args.resident_mb,
        "bounded": bounded,
        "lifted": lifted,
        "bounded_rss_growth_first_to_last": growth(b, "rss_mb"),
        "bounded_rss_trimmed_growth_first_to_last": (
            growth(b, "rss_trimmed_mb") if b and b[0]["rss_trimmed_mb"] is not None else None
        ),
        "bounded_scan_ms_growth_first_to_last": growth(b, "scan_ms_median"),
        "lifted_rss_growth_first_to_last": None
        if lifted is None
        else growth(lifted["rows"], "rss_mb"),
    }


def format_table(r: dict[str, Any]) -> str:
    """Distance down the side, the bounded run beside the lifted one."""
    b = r["bounded"]["rows"]
    lifted = r["lifted"]["rows"] if r["lifted"] is not None else [None] * len(b)
    rows = []
    for rb, rl in zip(b, lifted, strict=False):
        rows.append(
            (
                f"{rb['distance_m']:.0f}",
                f"{rb['rss_mb']:.0f}",
                "n/a" if rb["rss_trimmed_mb"] is None else f"{rb['rss_trimmed_mb']:.0f}",
                f"{rb['resident_mb']:.0f}",
                str(rb["stored_tiles"]),
                f"{rb['scan_ms_median']:.1f}",
                f"{rb['window_kb']:.0f}",
                f"{rb['changed_kb_median']:.0f}",
                "n/a" if rl is None else f"{rl['rss_mb']:.0f}",
                "n/a" if rl is None else f"{rl['resident_mb']:.0f}",
                "n/a" if rl is None else f"{rl['scan_ms_median']:.1f}",
                "n/a" if rl is None else f"{rl['whole_map_kb']:.0f}",
            )
        )
    head = (
        f"map bench: {r['scans']} scans over {r['distance_m']:g} m, {r['beams']} beams x "
        f"{r['columns']} columns, {r['resolution_m']} m cells; bounded = "
        f"{r['resident_mb_bound']:g} MB resident + disk tile store, lifted = no bound"
    )
    body = table(
        rows,
        header=(
            "m", "RSS MB", "trimmed", "resident MB", "stored tiles", "ms/scan", "window KB",
            "changed KB",
            "lifted RSS MB", "lifted resident MB", "lifted ms/scan", "whole-map KB",
        ),
    )  # fmt: skip
    foot = (
        f"bounded: RSS x{r['bounded_rss_growth_first_to_last']} "
        f"(trimmed x{r['bounded_rss_trimmed_growth_first_to_last']}) and ms/scan "
        f"x{r['bounded_scan_ms_growth_first_to_last']} from the first row to the last; "
        f"far end mapped {r['bounded']['far_end_known_pct']} %; "
        f"{r['bounded']['evictions']} tiles written, {r['bounded']['loads']} read back"
    )
    if r["lifted"] is not None:
        foot += f"; lifted: RSS x{r['lifted_rss_growth_first_to_last']}"
    return f"{head}\n{body}\n{foot}"
