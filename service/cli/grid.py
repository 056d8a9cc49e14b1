"""``travmap grid``: the geometric layers (slope, step, roughness) of one point cloud.

A batch run of the slope pipeline (workers/geometry.py, eqs. 1-3) over a
single cloud: read it, move it into the world with ``--pose``, bin it into a
grid that covers it, fit every cell, and write

* ``slope_deg.npy``, ``step_m.npy``, ``roughness_m.npy``: float32 (H, W),
  NaN where unknown; row i, column j is the cell centred at
  ``x = origin_x + (j + 0.5) * resolution``, ``y = origin_y + (i + 0.5) * resolution``;
* ``grid.json``: ``{origin_x, origin_y, resolution, width, height, frame}``;
* ``slope_deg.png``, ``step_m.png``, ``roughness_m.png``: north-up previews,
  unknown in grey, with a colour legend and a scale bar.

Exit status 2, with a message on stderr, for an unreadable or malformed file
or bad options.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

__all__ = ["add_parser", "main", "pose_matrix"]

EXIT_OK = 0
EXIT_USAGE = 2

MAX_CELLS = 16_000_000
"""Refuse grids larger than this (~1.8 GB of layers): a km-wide cloud at 5 cm."""

# Preview styles (service.render.LAYERS): fixed ranges, so two previews compare by eye.
_PREVIEWS = (("slope_deg", "slope"), ("step_m", "step"), ("roughness_m", "roughness"))


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "grid",
        help="batch geometric layers (slope, step, roughness) from a point cloud",
        description=(
            "Bin one point cloud into a grid and fit a plane per cell over its 3x3 "
            "neighbourhood: writes slope (deg), step (m) and roughness (m) as .npy, "
            "grid.json and PNG previews."
        ),
    )
    p.add_argument(
        "points", type=Path, metavar="POINTS", help="cloud: .npy, .npz (xyz), .pcd, .ply"
    )
    p.add_argument(
        "--resolution", type=_positive_float, required=True, metavar="R", help="cell edge, m"
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory")
    p.add_argument(
        "--pose",
        type=pose_matrix,
        default=None,
        metavar="x,y,z,roll,pitch,yaw",
        help=(
            "sensor pose in the world: position in metres, angles in DEGREES, "
            "R = Rz(yaw) Ry(pitch) Rx(roll) (ZYX); default: identity (world = cloud frame)"
        ),
    )
    p.add_argument(
        "--max-range",
        type=_positive_float,
        default=None,
        metavar="M",
        help="drop points farther than M metres from the sensor (default: keep all)",
    )
    p.add_argument(
        "--min-points",
        type=int,
        default=6,
        metavar="K",
        help="points needed in a cell's 3x3 neighbourhood for a fit (default 6)",
    )
    p.add_argument("--frame", default="map", help="frame id written to grid.json (default map)")
    p.set_defaults(func=main)
    return p


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        msg = f"not a number: {text!r}"
        raise argparse.ArgumentTypeError(msg) from None
    if not (math.isfinite(v) and v > 0):
        msg = f"must be a finite number > 0, got {text!r}"
        raise argparse.ArgumentTypeError(msg)
    return v


def pose_matrix(text: str) -> Any:
    """``"x,y,z,roll,pitch,yaw"`` (m, degrees) -> 4x4 ``T_w_l``, R = Rz(yaw) Ry(pitch) Rx(roll)."""
    import numpy as np

    parts = text.split(",")
    if len(parts) != 6:
        msg = f"--pose needs 6 comma-separated numbers x,y,z,roll,pitch,yaw, got {text!r}"
        raise argparse.ArgumentTypeError(msg)
    try:
        x, y, z, roll, pitch, yaw = (float(v) for v in parts)
    except ValueError:
        msg = f"--pose values must be numbers, got {text!r}"
        raise argparse.ArgumentTypeError(msg) from None
    if not all(math.isfinite(v) for v in (x, y, z, roll, pitch, yaw)):
        msg = f"--pose values must be finite, got {text!r}"
        raise argparse.ArgumentTypeError(msg)
    r, p, w = (math.radians(v) for v in (roll, pitch, yaw))
    cr, sr, cp, sp, cw, sw = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(w),
        math.sin(w),
    )
    Rz = np.array([[cw, -sw, 0.0], [sw, cw, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Ry @ Rx
    T[:3, 3] = (x, y, z)
    return T


class _UsageError(Exception):
    """Bad input: the message goes to stderr and the exit status is 2."""


def main(args: argparse.Namespace) -> int:
    try:
        print(_run(args))
    except _UsageError as exc:
        print(f"travmap grid: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return EXIT_OK


def _run(args: argparse.Namespace) -> str:
    """Do the work; returns the summary to print."""
    import numpy as np

    from schemas.grid import GridSpec
    from workers.geometry import (
        N_MOMENTS,
        SlopeParams,
        accumulate_moments,
        fit_slope,
        transform_points,
    )
    from workers.grid import Window
    from workers.pointcloud_io import PointCloudFormatError, load_points

    try:
        params = SlopeParams(min_points=args.min_points)
    except ValueError as exc:
        raise _UsageError(f"--min-points: {exc}") from None
    try:
        cloud = load_points(args.points)
    except PointCloudFormatError as exc:
        raise _UsageError(str(exc)) from None
    except OSError as exc:
        raise _UsageError(f"cannot read {args.points}: {exc.strerror or exc}") from None

    pts = cloud.xyz
    if args.max_range is not None:
        # Range from the sensor: the origin of the cloud's own frame.
        pts = pts[np.einsum("ij,ij->i", pts, pts, dtype=np.float64) <= args.max_range**2]
    dropped_range = cloud.xyz.shape[0] - pts.shape[0]
    if pts.shape[0] == 0:
        raise _UsageError(f"{args.points}: no point within --max-range {args.max_range} m")
    points_w = transform_points(pts, args.pose if args.pose is not None else np.eye(4))

    res = float(args.resolution)
    lo = points_w[:, :2].min(axis=0)
    hi = points_w[:, :2].max(axis=0)
    # from_bounds covers [lo, hi); pad hi so a point on the last lattice line is inside.
    pad = 1e-3 * res
    spec = GridSpec.from_bounds(
        (float(lo[0]), float(lo[1])), (float(hi[0]) + pad, float(hi[1]) + pad), res, args.frame
    )
    cells = spec.width * spec.height
    if cells > MAX_CELLS:
        raise _UsageError(
            f"the cloud spans {spec.size_m[0]:.0f} x {spec.size_m[1]:.0f} m: "
            f"{spec.width} x {spec.height} cells at {res} m is over {MAX_CELLS:,}; "
            "use a coarser --resolution or --max-range"
        )
    moments = np.zeros((*spec.shape, N_MOMENTS))
    zmin = np.full(spec.shape, np.inf, dtype=np.float32)
    zmax = np.full(spec.shape, -np.inf, dtype=np.float32)
    accumulate_moments(moments, zmin, zmax, spec, points_w, max_weight=params.max_weight)
    fit = fit_slope(moments, zmin, zmax, Window.full(spec.shape), params, resolution=res)

    layers = {
        "slope_deg": np.degrees(fit.alpha).astype(np.float32),
        "step_m": fit.step,
        "roughness_m": fit.rough,
    }
    try:
        _write_outputs(args.out, spec.to_dict(), layers, res=res)
    except OSError as exc:
        raise _UsageError(f"cannot write to {args.out}: {exc.strerror or exc}") from None

    known = np.isfinite(fit.alpha)
    slope = layers["slope_deg"][known]
    median = float(np.median(slope)) if slope.size else math.nan
    p95 = float(np.percentile(slope, 95)) if slope.size else math.nan
    invalid = cloud.dropped_nonfinite + cloud.dropped_zero
    return (
        f"{args.points}: {cloud.total} points, {invalid} invalid (NaN/inf or no-return), "
        f"{dropped_range} beyond --max-range, {pts.shape[0]} used\n"
        f"grid {spec.width} x {spec.height} cells of {res} m at "
        f"({spec.origin_x:.2f}, {spec.origin_y:.2f}) in {spec.frame!r}: "
        f"{int(known.sum())} of {cells} known ({100.0 * known.sum() / cells:.1f} %)\n"
        f"slope median {median:.2f} deg, p95 {p95:.2f} deg\n"
        f"wrote {args.out}/{{slope_deg,step_m,roughness_m}}.{{npy,png}} and grid.json"
    )


def _write_outputs(out: Path, grid: dict[str, Any], layers: dict[str, Any], *, res: float) -> None:
    import numpy as np

    from service.render import layer_picture, write_png

    out.mkdir(parents=True, exist_ok=True)
    for name, arr in layers.items():
        np.save(out / f"{name}.npy", np.ascontiguousarray(arr, dtype=np.float32))
    (out / "grid.json").write_text(json.dumps(grid, indent=2) + "\n")
    for name, layer in _PREVIEWS:
        write_png(out / f"{name}.png", layer_picture(layer, layers[name], resolution=res))
