"""Standard DEM practice, for checking the slope fit: a gridded DEM and Horn's slope.

The yardstick for ``workers.geometry.fit_slope`` on coarse cells of real
terrain (survey resolutions, 1-5 m): interpolate a DEM from the same points
with inverse-distance weighting of the ``k`` nearest points (lidR's
``knnidw(k=10, p=2)``, GDAL's ``invdist:max_points``), then take Horn's
(1981) 3x3 finite-difference slope, the method ``gdaldem slope`` uses.

Grid conventions of ``schemas.grid.GridSpec``: arrays ``[i, j]``, row i along
+y. Metres, radians. Pure numpy, no I/O.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec

__all__ = ["horn_slope", "idw_dem"]

F64 = npt.NDArray[np.float64]


def idw_dem(
    points_w: npt.ArrayLike,
    spec: GridSpec,
    *,
    k: int = 10,
    power: float = 2.0,
    max_dist: float = math.inf,
    chunk: int = 256,
) -> F64:
    """Height at every cell centre of ``spec``: IDW of the ``k`` nearest points (m).

    points_w: (N, 3+) metres, world frame. A cell whose nearest point is
    farther than ``max_dist`` (m) is NaN (outside the survey). A point that
    coincides with a centre gives its own height. Brute force over the
    points, ``chunk`` cells at a time (fine for the ~10^4 cells and points of
    a survey tile).
    """
    p = np.asarray(points_w, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 3 or p.shape[0] == 0:
        msg = f"points_w must be a non-empty (N, 3+) array, got shape {p.shape}"
        raise ValueError(msg)
    if not (k >= 1 and power > 0):
        msg = f"idw_dem needs k >= 1 and power > 0, got k={k}, power={power}"
        raise ValueError(msg)
    k = min(k, p.shape[0])
    cx, cy = spec.cell_centers()
    qx, qy = cx.ravel(), cy.ravel()
    out = np.empty(qx.size)
    for s in range(0, qx.size, chunk):
        d2 = (qx[s : s + chunk, None] - p[None, :, 0]) ** 2 + (
            qy[s : s + chunk, None] - p[None, :, 1]
        ) ** 2
        idx = np.argpartition(d2, k - 1, axis=1)[:, :k]
        dk = np.take_along_axis(d2, idx, axis=1)
        zk = p[idx, 2]
        with np.errstate(divide="ignore"):
            w = dk ** (-power / 2)
        exact = np.isinf(w)
        w = np.where(exact.any(axis=1, keepdims=True), exact.astype(np.float64), w)
        z = (w * zk).sum(axis=1) / w.sum(axis=1)
        z[np.sqrt(dk.min(axis=1)) > max_dist] = np.nan
        out[s : s + chunk] = z
    return out.reshape(spec.shape)


def horn_slope(dem: npt.ArrayLike, resolution: float) -> F64:
    """Horn's slope angle (rad) of a DEM (m) of square cells of ``resolution`` m.

    ``dz/dx = ((c + 2f + i) - (a + 2d + g)) / (8 res)`` over the 3x3 window
    ``a b c / d e f / g h i``, likewise in y; slope ``atan(|grad z|)``. The
    border ring, and any cell with a NaN in its window, is NaN (gdaldem's
    default without ``-compute_edges``).
    """
    z = np.asarray(dem, dtype=np.float64)
    if z.ndim != 2:
        msg = f"dem must be a 2-D array, got shape {z.shape}"
        raise ValueError(msg)
    if not (math.isfinite(resolution) and resolution > 0):
        msg = f"resolution must be > 0 m, got {resolution!r}"
        raise ValueError(msg)
    out = np.full(z.shape, np.nan)
    if z.shape[0] < 3 or z.shape[1] < 3:
        return out

    def sh(di: int, dj: int) -> F64:
        h, w = z.shape
        return z[1 + di : h - 1 + di, 1 + dj : w - 1 + dj]

    # Row i runs along +y, column j along +x.
    dzdx = (sh(-1, 1) + 2 * sh(0, 1) + sh(1, 1) - sh(-1, -1) - 2 * sh(0, -1) - sh(1, -1)) / (
        8 * resolution
    )
    dzdy = (sh(1, -1) + 2 * sh(1, 0) + sh(1, 1) - sh(-1, -1) - 2 * sh(-1, 0) - sh(-1, 1)) / (
        8 * resolution
    )
    out[1:-1, 1:-1] = np.arctan(np.hypot(dzdx, dzdy))
    return out
