"""``travmap bench geometry``: the per-scan slope update on a real LiDAR scan.

Times, on one thread, on an 80 m x 80 m grid of 0.25 m cells centred on the
sensor:

* **ours**: ``accumulate_moments`` (one numba pass over the points, pose
  applied inside) + ``fit_slope`` over the touched cells grown by the
  neighbour radius, without the normals the map does not keep: the whole
  update the service runs per scan. The cloud is checked for non-finite
  points once, where it is read (``load_points``), as the service checks
  each scan once (``sensor_to_world``), not again in the accumulation
  (``assume_finite``);
* **reference**: ``accumulate_moments_reference`` (ten ``np.bincount``) +
  ``fit_slope_reference`` (``np.linalg.eigh`` cell by cell), the slow,
  obviously correct path, on the same scan; their agreement is reported;
* **Open3D** (the peer, if ``open3d`` imports): ``estimate_normals`` with
  ``KDTreeSearchParamHybrid(radius=0.5, max_nn=30)``, then the normal angle
  binned per cell (mean), the usual way to get a slope grid from a cloud.
  Timed twice: on all cores, as a user gets it out of the box (Open3D
  ignores ``OMP_NUM_THREADS``; ``speedup_vs_open3d`` is against this one),
  and on one thread like ours (``open3d.utility.set_max_threads``). Each row
  reports the CPU time it used per wall second (its threads, measured), so
  the table shows what it compares.

The scan: the real Ouster OS1-128 scan ``ouster_os1_128/scan_000000.npz``
from the shared data folder (``$TRAVMAP_DATA`` or ``../shared/data`` beside
the repository), else a synthetic 128-ring scan of 262,144 points
(``--synthetic N`` forces one of about N points; ``--scan FILE`` any cloud).
Every timed run starts from an empty map (the reset is not timed).
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec
from service.cli.bench.common import median_ms, table
from workers.geometry import (
    N_MOMENTS,
    SlopeFit,
    SlopeParams,
    accumulate_moments,
    accumulate_moments_reference,
    fit_slope,
    fit_slope_reference,
    refit_window,
)
from workers.grid import Window
from workers.pointcloud_io import load_points

__all__ = ["add_arguments", "format_table", "run", "synthetic_scan"]

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

REAL_SCAN = Path("ouster_os1_128") / "scan_000000.npz"
SYNTHETIC_POINTS = 128 * 2048
O3D_RADIUS_M = 0.5
O3D_MAX_NN = 30
AGREE_RAD = 1e-5
"""Ours and the reference agree when every alpha is within this (and NaN alike)."""


def data_dir() -> Path:
    """``$TRAVMAP_DATA``, else ``shared/data`` beside the repository (``../shared/data``)."""
    env = os.environ.get("TRAVMAP_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[4] / "shared" / "data"


def synthetic_scan(n_points: int, *, seed: int = 0) -> F32:
    """A 128-ring LiDAR scan, sensor frame (z up), of about ``n_points`` points.

    The sensor is 1.7 m above flat ground; a 16 deg ramp rises from 8 to 14 m
    range over 30 deg of azimuth; a cylindrical wall stands at 30 m. Beams at
    -22.5 to +22.5 deg elevation, 1 cm range noise.
    """
    if n_points < 128:
        msg = f"a synthetic scan needs at least 128 points (one per ring), got {n_points}"
        raise ValueError(msg)
    rng = np.random.default_rng(seed)
    cols = max(1, round(n_points / 128))
    elev = np.radians(np.linspace(-22.5, 22.5, 128))[:, None]
    azim = np.linspace(0.0, 2 * np.pi, cols, endpoint=False)[None, :]
    te = np.broadcast_to(np.tan(elev), (128, cols))
    h, wall, ramp_t = 1.7, 30.0, math.tan(math.radians(16.0))
    # Horizontal distance of the hit: wall unless the ground (or ramp) comes first.
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = np.where(te < 0, -h / te, np.inf)
        on_ramp_az = np.broadcast_to((azim >= 0) & (azim < np.radians(30)), (128, cols))
        rho_ramp = (-h - 8.0 * ramp_t) / (te - ramp_t)
    ramp_hit = on_ramp_az & (rho_ramp >= 8.0) & (rho_ramp <= 14.0)
    rho = np.where(ramp_hit, rho_ramp, rho)
    rho = np.minimum(rho, wall)
    rng_3d = rho * np.sqrt(1 + te**2) + rng.normal(0.0, 0.01, rho.shape)
    ce = 1 / np.sqrt(1 + te**2)
    x = rng_3d * ce * np.cos(azim)
    y = rng_3d * ce * np.sin(azim)
    z = rng_3d * ce * te
    return np.column_stack([x.ravel(), y.ravel(), z.ravel()]).astype(np.float32)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--repeat", type=int, default=20, help="timed runs of ours (default 20)")
    parser.add_argument(
        "--warmup",
        type=int,
        default=10,
        help="untimed runs first: numba cache load, allocator and caches settling (default 10)",
    )
    parser.add_argument(
        "--reference-repeat", type=int, default=1, help="timed runs of the reference (default 1)"
    )
    parser.add_argument(
        "--peer-repeat", type=int, default=3, help="timed runs of Open3D (default 3)"
    )
    parser.add_argument(
        "--no-peer", dest="peer", action="store_false", help="skip Open3D even if installed"
    )
    src = parser.add_mutually_exclusive_group()
    src.add_argument(
        "--synthetic",
        type=int,
        metavar="N",
        default=None,
        help="time a synthetic 128-ring scan of about N points instead of the real one",
    )
    src.add_argument("--scan", type=Path, metavar="FILE", help="time this cloud (sensor frame)")
    parser.add_argument(
        "--extent", type=float, default=80.0, help="grid side, m, centred on the sensor (80)"
    )
    parser.add_argument("--resolution", type=float, default=0.25, help="cell edge, m (0.25)")


@dataclass(slots=True)
class _Map:
    """An empty map of the benchmark's grid; ``reset`` empties it again."""

    spec: GridSpec
    moments: F64
    zmin: F32
    zmax: F32

    @classmethod
    def empty(cls, spec: GridSpec) -> _Map:
        return cls(
            spec,
            np.zeros((*spec.shape, N_MOMENTS)),
            np.full(spec.shape, np.inf, dtype=np.float32),
            np.full(spec.shape, -np.inf, dtype=np.float32),
        )

    def reset(self) -> None:
        self.moments.fill(0.0)
        self.zmin.fill(np.inf)
        self.zmax.fill(-np.inf)


def _scan(args: argparse.Namespace) -> tuple[F32, str]:
    """The cloud and what it is; every point finite (load_points drops the
    others), which the timed accumulation then relies on."""
    if args.scan is not None:
        pts, source = load_points(args.scan).xyz, str(args.scan)
    elif args.synthetic is None and (data_dir() / REAL_SCAN).is_file():
        pts, source = load_points(data_dir() / REAL_SCAN).xyz, f"real OS1-128 scan {REAL_SCAN}"
    else:
        n = args.synthetic if args.synthetic is not None else SYNTHETIC_POINTS
        pts, source = synthetic_scan(n), f"synthetic 128-ring scan ({n} points asked)"
    if not np.isfinite(pts).all():  # not timed: the check a reader makes once
        msg = f"{source}: the cloud holds non-finite points"
        raise ValueError(msg)
    return pts, source


@dataclass(frozen=True, slots=True)
class _PeerTiming:
    """One Open3D configuration: median wall ms and CPU seconds per wall second."""

    ms: float
    cpu_per_wall: float


def _open3d_threads(n: int | None) -> None:
    """Set Open3D's thread count (None: every core, its default), where this
    Open3D can; the measured CPU per wall second says what it did."""
    import open3d as o3d

    utility = o3d.utility
    if hasattr(utility, "set_max_threads"):
        utility.set_max_threads(n if n is not None else (os.cpu_count() or 1))


def _cpu_per_wall(
    fn: Callable[[], object], runs: int = 1, setup: Callable[[], object] | None = None
) -> float:
    """Process CPU seconds per wall second over ``runs`` calls of ``fn`` (setup
    untimed): about the number of cores it kept busy."""
    wall = cpu = 0.0
    for _ in range(runs):
        if setup is not None:
            setup()
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall += time.perf_counter() - w0
        cpu += time.process_time() - c0
    return cpu / wall if wall > 0 else math.nan


def _time_peer(peer: Callable[[], F64], repeat: int, threads: int | None) -> _PeerTiming:
    _open3d_threads(threads)
    ms = median_ms(peer, repeat=repeat, warmup=1)
    return _PeerTiming(ms, _cpu_per_wall(peer))


def _open3d_peer(pts: F32, spec: GridSpec) -> Callable[[], F64] | None:
    """Open3D normals binned per cell (mean normal angle, rad), or None if absent."""
    try:
        import open3d as o3d
    except ImportError:
        return None
    p64 = pts.astype(np.float64)
    i, j = spec.world_to_cell(p64)
    inside = spec.contains(i, j)
    p64 = np.ascontiguousarray(p64[inside])  # the peer gets only the grid's points
    flat = (i * spec.width + j)[inside]
    size = spec.width * spec.height
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=O3D_RADIUS_M, max_nn=O3D_MAX_NN)

    def peer() -> F64:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p64))
        cloud.estimate_normals(search)
        nz = np.abs(np.asarray(cloud.normals)[:, 2])
        alpha = np.arccos(np.clip(nz, 0.0, 1.0))
        total = np.bincount(flat, weights=alpha, minlength=size)
        count = np.bincount(flat, minlength=size)
        out = np.full(size, np.nan)
        np.divide(total, count, out=out, where=count > 0)
        return out.reshape(spec.shape)

    return peer


def _check(args: argparse.Namespace) -> None:
    for name in ("repeat", "peer_repeat", "reference_repeat"):
        if getattr(args, name) < 1:
            msg = f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}"
            raise ValueError(msg)
    if args.warmup < 0:
        msg = f"--warmup must be >= 0, got {args.warmup}"
        raise ValueError(msg)
    if not (args.resolution > 0 and args.extent >= args.resolution):
        msg = f"need 0 < --resolution <= --extent, got {args.resolution}, {args.extent}"
        raise ValueError(msg)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Time ours, the reference and Open3D on one scan; the dict is the JSON result."""
    _check(args)
    pts, source = _scan(args)
    res = float(args.resolution)
    cells_side = round(args.extent / res)
    half = cells_side * res / 2
    spec = GridSpec(
        origin_x=-half, origin_y=-half, resolution=res, width=cells_side, height=cells_side
    )
    params = SlopeParams()
    T_w_l = np.eye(4)  # the scan is in the sensor frame; the pose path is still taken
    m = _Map.empty(spec)

    def accumulate() -> Window:
        # The cloud was checked where it came in (load_points drops non-finite
        # points; synthetic scans have none), as the service checks each scan
        # once in sensor_to_world: accumulate_moments does not check it again.
        return accumulate_moments(
            m.moments, m.zmin, m.zmax, spec, pts, max_weight=params.max_weight, T_w_l=T_w_l,
            assume_finite=True,
        )  # fmt: skip

    # No normals: the map keeps alpha, step and roughness (TerrainMap asks
    # for none either).
    def ours() -> SlopeFit:
        window = refit_window(accumulate(), spec.shape, params)
        return fit_slope(m.moments, m.zmin, m.zmax, window, params, resolution=res, normals=False)

    ours_ms = median_ms(ours, repeat=args.repeat, warmup=args.warmup, setup=m.reset)
    # process_time ticks coarsely (~1 ms on some kernels): many runs.
    ours_cpu = _cpu_per_wall(ours, runs=max(args.repeat, 50), setup=m.reset)
    acc_ms = median_ms(accumulate, repeat=args.repeat, warmup=args.warmup, setup=m.reset)
    m.reset()
    window = refit_window(accumulate(), spec.shape, params)

    def fit_only() -> SlopeFit:
        return fit_slope(m.moments, m.zmin, m.zmax, window, params, resolution=res, normals=False)

    fit_ms = median_ms(fit_only, repeat=args.repeat, warmup=args.warmup)
    fast = fit_only()

    ref_out: list[SlopeFit] = []

    def reference() -> None:
        w = accumulate_moments_reference(
            m.moments, m.zmin, m.zmax, spec, pts, max_weight=params.max_weight, T_w_l=T_w_l
        )
        window = refit_window(w, spec.shape, params)
        ref_out[:] = [
            fit_slope_reference(m.moments, m.zmin, m.zmax, window, params, resolution=res)
        ]

    ref_ms = median_ms(reference, repeat=args.reference_repeat, warmup=0, setup=m.reset)
    ref = ref_out[0]
    same_mask = ref.window == fast.window and bool(
        np.array_equal(np.isnan(ref.alpha), np.isnan(fast.alpha))
    )
    both = np.isfinite(ref.alpha) & np.isfinite(fast.alpha)
    max_diff = float(np.max(np.abs(ref.alpha[both] - fast.alpha[both]), initial=0.0))

    one: _PeerTiming | None = None
    every: _PeerTiming | None = None
    o3d_diff_deg: float | None = None
    peer = _open3d_peer(pts, spec) if args.peer else None
    if peer is not None:
        one = _time_peer(peer, args.peer_repeat, 1)
        every = _time_peer(peer, args.peer_repeat, None)
        _open3d_threads(1)  # back to the bench's one thread
        peer_alpha = peer()[fast.window.slices]
        common = np.isfinite(peer_alpha) & np.isfinite(fast.alpha)
        if common.any():
            o3d_diff_deg = float(
                np.degrees(np.median(np.abs(peer_alpha[common] - fast.alpha[common])))
            )

    known = int(np.isfinite(fast.alpha).sum())
    return {
        "peer": _peer_status(args.peer, peer is not None),
        "points": int(pts.shape[0]),
        "cells": known,
        "ours_ms_median": round(ours_ms, 3),
        "ours_cpu_per_wall": round(ours_cpu, 2),
        # Open3D as a user gets it (every core: the yardstick), and
        # on one thread like ours.
        "open3d_ms_median": None if every is None else round(every.ms, 1),
        "reference_ms_median": round(ref_ms, 1),
        "speedup_vs_open3d": None if every is None else round(every.ms / ours_ms, 1),
        "open3d_cpu_per_wall": None if every is None else round(every.cpu_per_wall, 2),
        "open3d_one_thread_ms_median": None if one is None else round(one.ms, 1),
        "speedup_vs_open3d_one_thread": None if one is None else round(one.ms / ours_ms, 1),
        "open3d_one_thread_cpu_per_wall": None if one is None else round(one.cpu_per_wall, 2),
        "cores": os.cpu_count(),
        "speedup_vs_reference": round(ref_ms / ours_ms, 1),
        "accumulate_ms_median": round(acc_ms, 3),
        "fit_ms_median": round(fit_ms, 3),
        "window_cells": fast.window.shape[0] * fast.window.shape[1],
        "touched_window": list(fast.window.shape),
        "grid": f"{spec.width}x{spec.height} cells of {res} m",
        "source": source,
        "agrees_with_reference": same_mask and max_diff <= AGREE_RAD,
        "alpha_max_abs_diff_vs_reference_rad": max_diff,
        "alpha_median_abs_diff_vs_open3d_deg": (
            None if o3d_diff_deg is None else round(o3d_diff_deg, 2)
        ),
        "threads": 1,
        "repeat": args.repeat,
    }


PEER_INSTALL = "make bench, or pip install -e '.[bench]'"
"""How a user gets the Open3D peer (the ``bench`` extra: open3d-cpu)."""


def _peer_status(asked: bool, present: bool) -> str:
    """What the Open3D rows show: its version, or why they are empty."""
    if not asked:
        return "skipped (--no-peer)"
    if not present:
        return f"Open3D not installed ({PEER_INSTALL})"
    import open3d as o3d

    return f"Open3D {getattr(o3d, '__version__', '(version unknown)')}"


def format_table(r: dict[str, Any]) -> str:
    """The side-by-side table ``main`` prints above the JSON line."""

    def ms(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.3f}"

    def x(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.1f}x"

    def cpu(v: float | None) -> str:
        return "" if v is None else f"{v:.2f}"

    ref, o3d = "reference (bincount + eigh per cell)", "Open3D estimate_normals + binning"
    rows = [
        ("ours: accumulate + fit (per scan)", ms(r["ours_ms_median"]), "1.0x",
         cpu(r["ours_cpu_per_wall"])),
        ("  of which accumulate_moments", ms(r["accumulate_ms_median"]), "", ""),
        ("  of which fit_slope", ms(r["fit_ms_median"]), "", ""),
        (ref, ms(r["reference_ms_median"]), x(r["speedup_vs_reference"]), ""),
        (f"{o3d}, all {r['cores']} cores", ms(r["open3d_ms_median"]),
         x(r["speedup_vs_open3d"]), cpu(r["open3d_cpu_per_wall"])),
        (f"{o3d}, 1 thread", ms(r["open3d_one_thread_ms_median"]),
         x(r["speedup_vs_open3d_one_thread"]), cpu(r["open3d_one_thread_cpu_per_wall"])),
    ]  # fmt: skip
    head = (
        f"geometry bench: {r['source']}, {r['points']} points, {r['grid']}, "
        f"{r['cells']} cells with a slope, ours on one thread, median of {r['repeat']}"
    )
    agree = (
        f"ours vs reference: {'agree' if r['agrees_with_reference'] else 'DISAGREE'} "
        f"(max |d alpha| {r['alpha_max_abs_diff_vs_reference_rad']:.2e} rad)"
    )
    if r["alpha_median_abs_diff_vs_open3d_deg"] is not None:
        agree += f"; vs Open3D: median |d alpha| {r['alpha_median_abs_diff_vs_open3d_deg']} deg"
    body = table(rows, header=("", "ms", "ours faster by", "CPU s / s"))
    return f"{head}\n{body}\n{agree}\npeer: {r['peer']}"
