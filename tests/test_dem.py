"""workers/dem.py: the yardstick for coarse-cell slope (IDW DEM, Horn's slope)."""

from __future__ import annotations

import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from schemas.grid import GridSpec
from workers.dem import horn_slope, idw_dem


def test_idw_of_a_plane_is_the_plane_inside_and_nan_far_away() -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 50, (2000, 2))
    pts = np.column_stack([xy, 0.3 * xy[:, 0] - 0.1 * xy[:, 1] + 7.0])
    spec = GridSpec(origin_x=0.0, origin_y=0.0, resolution=5.0, width=14, height=10)
    dem = idw_dem(pts, spec, max_dist=10.0)
    cx, cy = spec.cell_centers()
    inside = (cx > 5) & (cx < 45) & (cy > 5) & (cy < 45)
    # IDW of a plane is a weighted mean of plane heights: off by the ten nearest
    # points' asymmetry around the centre (0.3 x their ~0.5 m spread).
    np.testing.assert_allclose(dem[inside], (0.3 * cx - 0.1 * cy + 7.0)[inside], atol=0.3)
    assert np.isnan(dem[cx > 60]).all()  # beyond the survey


def test_horn_slope_of_a_plane_is_exact_and_the_border_unknown() -> None:
    spec = GridSpec(origin_x=0.0, origin_y=0.0, resolution=2.0, width=6, height=5)
    cx, cy = spec.cell_centers()
    s = horn_slope(0.5 * cx + 0.2 * cy, 2.0)
    np.testing.assert_allclose(s[1:-1, 1:-1], math.atan(math.hypot(0.5, 0.2)), atol=1e-12)
    assert np.isnan(s[0]).all()
    assert np.isnan(s[:, -1]).all()
    with pytest.raises(ValueError, match="resolution"):
        horn_slope(np.zeros((3, 3)), 0.0)


def test_horn_matches_gdaldem_slope(tmp_path: Path) -> None:
    """Our numpy Horn is gdaldem's (Debian gdal-bin; `make bench` installs it)."""
    gdaldem = shutil.which("gdaldem")
    if gdaldem is None:
        pytest.skip("gdaldem not installed (apt-get install gdal-bin)")
    rng = np.random.default_rng(1)
    dem = np.cumsum(rng.normal(0, 1, (12, 15)), axis=1)
    res = 5.0
    src, out = tmp_path / "dem.asc", tmp_path / "slope.asc"
    header = f"ncols {dem.shape[1]}\nnrows {dem.shape[0]}\nxllcorner 0\nyllcorner 0\n"
    rows = "\n".join(" ".join(f"{v:.9f}" for v in row) for row in dem[::-1])  # north up
    src.write_text(header + f"cellsize {res}\nNODATA_value -9999\n{rows}\n")
    subprocess.run([gdaldem, "slope", str(src), str(out), "-of", "AAIGrid", "-q"], check=True)
    lines = out.read_text().splitlines()
    theirs = np.array([[float(v) for v in ln.split()] for ln in lines[6:]])[::-1]
    theirs[theirs == -9999] = np.nan
    ours = np.degrees(horn_slope(dem, res))
    np.testing.assert_allclose(ours[1:-1, 1:-1], theirs[1:-1, 1:-1], atol=1e-4)
