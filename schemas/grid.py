"""The grid spec: where a grid lies in the world. Shared by messages and kernels.

Cell (i, j) (row i along world +y, column j along world +x) is centred at
``x = origin_x + (j + 0.5) * resolution``, ``y = origin_y + (i + 0.5) * resolution``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["GridSpec"]


@dataclass(frozen=True, slots=True, kw_only=True)
class GridSpec:
    """Where a grid lies in the world.

    origin_x, origin_y: metres, world frame, lower-left corner of cell (0, 0).
    resolution: metres per cell edge. width: columns (along +x). height: rows (along +y).
    """

    origin_x: float
    origin_y: float
    resolution: float
    width: int
    height: int
    frame: str = "map"

    def __post_init__(self) -> None:
        for name in ("origin_x", "origin_y", "resolution"):
            if not math.isfinite(getattr(self, name)):
                msg = f"GridSpec.{name} must be finite, got {getattr(self, name)!r}"
                raise ValueError(msg)
        if self.resolution <= 0:
            msg = f"GridSpec.resolution must be > 0 m, got {self.resolution!r}"
            raise ValueError(msg)
        if self.width < 0 or self.height < 0:
            msg = f"GridSpec width/height must be >= 0, got {self.width}x{self.height}"
            raise ValueError(msg)
        if not self.frame:
            msg = "GridSpec.frame must be a non-empty frame id"
            raise ValueError(msg)

    @classmethod
    def from_bounds(
        cls,
        xy_min: tuple[float, float],
        xy_max: tuple[float, float],
        resolution: float,
        frame: str = "map",
    ) -> GridSpec:
        """The smallest grid on the ``resolution`` lattice that covers the box."""
        if xy_max[0] <= xy_min[0] or xy_max[1] <= xy_min[1]:
            msg = f"bounds are empty or inverted: min={xy_min}, max={xy_max}"
            raise ValueError(msg)
        ox = math.floor(xy_min[0] / resolution) * resolution
        oy = math.floor(xy_min[1] / resolution) * resolution
        width = math.ceil((xy_max[0] - ox) / resolution - 1e-9)
        height = math.ceil((xy_max[1] - oy) / resolution - 1e-9)
        return cls(
            origin_x=ox,
            origin_y=oy,
            resolution=resolution,
            width=width,
            height=height,
            frame=frame,
        )

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)``: the numpy shape of a layer."""
        return (self.height, self.width)

    @property
    def size_m(self) -> tuple[float, float]:
        return (self.width * self.resolution, self.height * self.resolution)

    def world_to_cell(
        self, xy: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """Rows and columns of world points ``xy`` (..., 2+), metres. Not clipped."""
        a = np.asarray(xy, dtype=np.float64)
        j = np.floor((a[..., 0] - self.origin_x) / self.resolution).astype(np.int64)
        i = np.floor((a[..., 1] - self.origin_y) / self.resolution).astype(np.int64)
        return i, j

    def cell_center(
        self, i: npt.ArrayLike, j: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """World x, y (metres) of the centres of cells (i, j)."""
        x = self.origin_x + (np.asarray(j, dtype=np.float64) + 0.5) * self.resolution
        y = self.origin_y + (np.asarray(i, dtype=np.float64) + 0.5) * self.resolution
        return x, y

    def cell_centers(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """``(H, W)`` arrays of every cell centre's world x and y."""
        jj, ii = np.meshgrid(np.arange(self.width), np.arange(self.height))
        return self.cell_center(ii, jj)

    def contains(self, i: npt.ArrayLike, j: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        ia, ja = np.asarray(i), np.asarray(j)
        return (ia >= 0) & (ia < self.height) & (ja >= 0) & (ja < self.width)

    def offset_of(self, other: GridSpec) -> tuple[int, int]:
        """``(di, dj)`` such that cell (i, j) of ``other`` is cell (i+di, j+dj) here."""
        di = round((other.origin_y - self.origin_y) / self.resolution)
        dj = round((other.origin_x - self.origin_x) / self.resolution)
        return di, dj

    def to_dict(self) -> dict[str, Any]:
        return {
            "origin_x": self.origin_x,
            "origin_y": self.origin_y,
            "resolution": self.resolution,
            "width": self.width,
            "height": self.height,
            "frame": self.frame,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GridSpec:
        try:
            return cls(
                origin_x=float(d["origin_x"]),
                origin_y=float(d["origin_y"]),
                resolution=float(d["resolution"]),
                width=int(d["width"]),
                height=int(d["height"]),
                frame=str(d.get("frame", "map")),
            )
        except KeyError as exc:
            msg = f"grid spec is missing field {exc.args[0]!r}"
            raise ValueError(msg) from None
