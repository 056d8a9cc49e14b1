"""The one hot loop of the conversions: keep a cloud's returns, as float32, in one pass.

:func:`compact_returns` reads x, y, z straight from the PointCloud2 buffer
(strided field views: any offset, any ``point_step``, padded rows), drops
"no return" points (NaN/inf or exactly ``(0, 0, 0)``) and, optionally, the
points outside the map's range gate (the same test as
``workers.geometry.sensor_to_world``, so the map is unchanged), and writes
the rest contiguously as float32 — one pass, no temporaries, the GIL
released (the bag reader runs it in its own thread, so the mapping thread
gets only the points it will use). :func:`compact_returns_reference`
is the plain numpy version it is tested against.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt
from numba import njit

__all__ = ["compact_returns", "compact_returns_reference", "warm_up"]


@njit(cache=True, nogil=True, boundscheck=False)
def _compact(x, y, z, min_r2, max_r2, out):  # type: ignore[no-untyped-def]  # noqa: PLR0917 - numba kernel
    m = 0
    returns = 0
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            a = x[i, j]
            b = y[i, j]
            c = z[i, j]
            if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
                continue
            if a == 0.0 and b == 0.0 and c == 0.0:
                continue
            returns += 1
            # The range gate of workers.geometry.sensor_to_world, computed the same way
            # (float64 of the float32 values), so the same points pass it.
            fa = float(a)
            fb = float(b)
            fc = float(c)
            r2 = fa * fa + fb * fb + fc * fc
            if r2 < min_r2 or r2 > max_r2:
                continue
            out[m, 0] = a
            out[m, 1] = b
            out[m, 2] = c
            m += 1
    return m, returns


def compact_returns(
    x: npt.NDArray[np.floating[Any]],
    y: npt.NDArray[np.floating[Any]],
    z: npt.NDArray[np.floating[Any]],
    *,
    min_range: float = 0.0,
    max_range: float = math.inf,
) -> tuple[npt.NDArray[np.float32], int]:
    """The returns of (H, W) coordinate views (metres) within ``[min_range, max_range]``
    of the sensor, (M, 3) float32 in row-major order, and how many returns there were
    before the range gate."""
    out = np.empty((x.size, 3), dtype=np.float32)
    m, returns = _compact(x, y, z, min_range * min_range, max_range * max_range, out)
    return out[: int(m)], int(returns)


def compact_returns_reference(
    x: npt.NDArray[np.floating[Any]],
    y: npt.NDArray[np.floating[Any]],
    z: npt.NDArray[np.floating[Any]],
    *,
    min_range: float = 0.0,
    max_range: float = math.inf,
) -> tuple[npt.NDArray[np.float32], int]:
    """The numpy reference of :func:`compact_returns` (same result, several passes)."""
    xyz = np.stack([x.reshape(-1), y.reshape(-1), z.reshape(-1)], axis=1)
    finite = np.isfinite(xyz).all(axis=1)
    origin = (xyz == 0).all(axis=1)
    ret = finite & ~origin
    with np.errstate(invalid="ignore", over="ignore"):
        r2 = np.einsum("ij,ij->i", xyz.astype(np.float64), xyz.astype(np.float64))
    keep = ret & (r2 >= min_range * min_range) & (r2 <= max_range * max_range)
    return np.ascontiguousarray(xyz[keep], dtype=np.float32), int(ret.sum())


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernel for the layouts a bag delivers.

    Field views of a PointCloud2 buffer are strided, read-only (bytes from a
    bag) or writable (built locally), float32 or float64: four signatures.
    """
    for dt in ("<f4", "<f8"):
        size = np.dtype(dt).itemsize
        rec_dt = np.dtype(
            {"names": ["x", "y", "z"], "formats": [dt] * 3, "offsets": [0, size, 2 * size],
             "itemsize": 32}
        )  # fmt: skip
        writable = np.zeros((1, 2), dtype=rec_dt)
        readonly = np.frombuffer(writable.tobytes(), dtype=rec_dt).reshape(1, 2)
        for rec in (writable, readonly):
            compact_returns(rec["x"], rec["y"], rec["z"], max_range=10.0)
