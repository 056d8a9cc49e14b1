"""The one hot loop of the conversions: keep a cloud's returns, as float32, in one pass.

:func:`compact_returns` reads x, y, z straight from the PointCloud2 buffer
(strided field views: any offset, any ``point_step``, padded rows), drops
"no return" points (NaN/inf or exactly ``(0, 0, 0)``) and writes the rest
contiguously as float32 — one pass, no temporaries, the GIL released (the
bag reader runs it in its own thread). :func:`compact_returns_reference`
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
def _compact(x, y, z, out):  # type: ignore[no-untyped-def]  # numba kernel
    m = 0
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            a = x[i, j]
            b = y[i, j]
            c = z[i, j]
            if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
                continue
            if a == 0.0 and b == 0.0 and c == 0.0:
                continue
            out[m, 0] = a
            out[m, 1] = b
            out[m, 2] = c
            m += 1
    return m


def compact_returns(
    x: npt.NDArray[np.floating[Any]],
    y: npt.NDArray[np.floating[Any]],
    z: npt.NDArray[np.floating[Any]],
) -> npt.NDArray[np.float32]:
    """(M, 3) float32 returns of (H, W) coordinate views (metres), in row-major order."""
    out = np.empty((x.size, 3), dtype=np.float32)
    m = int(_compact(x, y, z, out))
    return out[:m]


def compact_returns_reference(
    x: npt.NDArray[np.floating[Any]],
    y: npt.NDArray[np.floating[Any]],
    z: npt.NDArray[np.floating[Any]],
) -> npt.NDArray[np.float32]:
    """The numpy reference of :func:`compact_returns` (same result, several passes)."""
    xyz = np.stack([x.reshape(-1), y.reshape(-1), z.reshape(-1)], axis=1)
    finite = np.isfinite(xyz).all(axis=1)
    origin = (xyz == 0).all(axis=1)
    return np.ascontiguousarray(xyz[finite & ~origin], dtype=np.float32)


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
            compact_returns(rec["x"], rec["y"], rec["z"])
