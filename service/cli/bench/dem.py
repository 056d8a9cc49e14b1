"""``travmap bench dem``: slope on coarse cells of real terrain vs standard DEM practice.

The real airborne LiDAR tile ``airborne_topography/topography.npz`` (ground
class 2: 8,159 points over 286 x 286 m, ~0.1 points per m^2) at survey
resolution (``--resolution``, default 5 m):

* **ours**: ``accumulate_moments`` + ``fit_slope`` (step-aware fusion);
* **paper**: the same with the paper's plain fusion (``fusion_max_dz = inf``);
* **Horn (numpy)**: ``workers.dem``: an IDW DEM (10 nearest, power 2) of
  the same points at the cell centres, then Horn's 3x3 slope;
* **gdaldem slope** (Debian gdal-bin, the reference implementation of Horn)
  on the same DEM written as an ASCII grid; skipped, with the reason, where
  ``gdaldem`` is not installed (``make bench`` installs it best effort).

Printed per method: cells with a slope of the cells holding points, the
median and 90th percentile of |slope - Horn| (deg) over cells both know,
and the median time of 9 runs (ms).
"""

from __future__ import annotations

import argparse
import math
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from service.cli.bench.common import median_ms, table
from service.cli.bench.geometry import data_dir

__all__ = ["add_arguments", "format_table", "run"]

TILE = Path("airborne_topography") / "topography.npz"
GROUND = 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--resolution", type=float, default=5.0, help="cell edge, m (5)")
    parser.add_argument("--tile", type=Path, default=None, help="an .npz with xyz + classification")


def _gdaldem(dem: npt.NDArray[np.float64], spec: Any) -> tuple[npt.NDArray[np.float64] | None, str]:
    """Slope (rad) by ``gdaldem slope`` of ``dem``, or None and why not."""
    exe = shutil.which("gdaldem")
    if exe is None:
        return None, "gdaldem not installed (apt-get install gdal-bin)"
    nodata = -9999.0
    with tempfile.TemporaryDirectory(prefix="travmap-dem-") as tmp:
        src, out = Path(tmp) / "dem.asc", Path(tmp) / "slope.asc"
        z = np.where(np.isfinite(dem), dem, nodata)[::-1]  # AAIGrid rows run north to south
        header = (
            f"ncols {spec.width}\nnrows {spec.height}\nxllcorner {spec.origin_x!r}\n"
            f"yllcorner {spec.origin_y!r}\ncellsize {spec.resolution!r}\nNODATA_value {nodata}\n"
        )
        src.write_text(header + "\n".join(" ".join(f"{v:.4f}" for v in row) for row in z) + "\n")
        done = subprocess.run(
            [exe, "slope", str(src), str(out), "-of", "AAIGrid", "-q"],
            capture_output=True,
            text=True,
            check=False,
        )
        if done.returncode != 0:
            return None, f"gdaldem failed: {done.stderr.strip()[:200]}"
        lines = out.read_text().splitlines()
        body = np.array([[float(v) for v in ln.split()] for ln in lines[6:]])[::-1]
    body[body == nodata] = np.nan
    return np.radians(body), f"gdaldem ({shutil.which('gdaldem')})"


def run(args: argparse.Namespace) -> dict[str, Any]:
    from schemas.grid import GridSpec
    from workers.dem import horn_slope, idw_dem
    from workers.geometry import N_MOMENTS, SlopeParams, accumulate_moments, fit_slope
    from workers.grid import Window

    res = float(args.resolution)
    if not (math.isfinite(res) and res > 0):
        msg = f"--resolution must be a finite number > 0 m, got {res}"
        raise ValueError(msg)
    path = args.tile if args.tile is not None else data_dir() / TILE
    if not path.is_file():
        msg = f"airborne tile not found at {path} (set TRAVMAP_DATA or pass --tile)"
        raise ValueError(msg)
    d = np.load(path)
    g = d["xyz"][d["classification"] == GROUND].astype(np.float64)
    lo, hi = g[:, :2].min(axis=0), g[:, :2].max(axis=0) + 1e-3 * res
    spec = GridSpec.from_bounds((float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1])), res)
    mom = np.zeros((*spec.shape, N_MOMENTS))
    zmin = np.full(spec.shape, np.inf, np.float32)
    zmax = np.full(spec.shape, -np.inf, np.float32)
    accumulate_moments(mom, zmin, zmax, spec, g)
    own = int((mom[..., 0] > 0).sum())
    full = Window.full(spec.shape)

    def timed(fn: Any) -> tuple[Any, float]:
        return fn(), median_ms(fn, repeat=9, warmup=2)

    ours, ours_ms = timed(lambda: fit_slope(mom, zmin, zmax, full, SlopeParams(), resolution=res))
    paper, paper_ms = timed(
        lambda: fit_slope(
            mom, zmin, zmax, full, SlopeParams(fusion_max_dz=math.inf), resolution=res
        )
    )
    t = time.perf_counter()
    dem = idw_dem(g, spec, max_dist=2 * res)
    idw_ms = (time.perf_counter() - t) * 1e3
    horn, horn_ms = timed(lambda: horn_slope(dem, res))
    gdal, gdal_note = _gdaldem(dem, spec)

    def score(a: npt.NDArray[Any], ref: npt.NDArray[Any] | None) -> dict[str, Any]:
        if ref is None:
            return {"median_deg": None, "p90_deg": None, "cells_compared": 0}
        both = np.isfinite(a) & np.isfinite(ref)
        e = np.degrees(np.abs(a[both] - ref[both]))
        return {
            "median_deg": round(float(np.median(e)), 3) if e.size else None,
            "p90_deg": round(float(np.percentile(e, 90)), 3) if e.size else None,
            "cells_compared": int(both.sum()),
        }

    methods: dict[str, Any] = {}
    for name, a, ms in (
        ("ours", ours.alpha, ours_ms),
        ("paper", paper.alpha, paper_ms),
        ("horn", horn, horn_ms),
        ("gdaldem", gdal, None),
    ):
        if a is None:
            methods[name] = None
            continue
        methods[name] = {
            "cells_fitted": int(np.isfinite(a).sum()),
            "ms": None if ms is None else round(ms, 3),
            "vs_horn": score(a, horn),
            "vs_gdaldem": score(a, gdal),
        }
    return {
        "tile": str(path),
        "ground_points": int(g.shape[0]),
        "resolution_m": res,
        "grid": f"{spec.width}x{spec.height}",
        "cells_with_points": own,
        "idw_ms": round(idw_ms, 1),
        "gdaldem": gdal_note,
        "methods": methods,
    }


def format_table(r: dict[str, Any]) -> str:
    def f(v: Any) -> str:
        return "n/a" if v is None else f"{v}"

    names = {
        "ours": "ours: step-aware fusion (fit_slope)",
        "paper": "paper: plain 3x3 fusion",
        "horn": "Horn on IDW DEM (numpy)",
        "gdaldem": "gdaldem slope on the same DEM",
    }
    rows = []
    for key, label in names.items():
        m = r["methods"][key]
        if m is None:
            rows.append((label, "n/a", "n/a", "n/a", "n/a", "n/a"))
            continue
        rows.append(
            (
                label,
                f"{m['cells_fitted']} / {r['cells_with_points']}",
                f(m["vs_horn"]["median_deg"]),
                f(m["vs_horn"]["p90_deg"]),
                f(m["vs_gdaldem"]["median_deg"]),
                f(m["ms"]),
            )
        )
    head = (
        f"dem bench: {r['tile']}, {r['ground_points']} ground points, {r['grid']} cells of "
        f"{r['resolution_m']:g} m; peer: {r['gdaldem']}"
    )
    body = table(
        rows,
        header=(
            "", "cells with slope", "median |d| vs Horn deg", "p90 deg",
            "median |d| vs gdaldem deg", "ms",
        ),
    )  # fmt: skip
    return f"{head}\n{body}"
