"""Nav2 ``map_server`` maps: ``map.yaml`` and its image from a traversability grid.

The grid is an occupancy layer on the conventions of :mod:`workers.grid`
(int8, row ``i`` along world +y, column ``j`` along +x, ``origin`` the lower-
left corner of cell (0, 0); 0 free .. 100 lethal, -1 unknown). The files are
what ``nav2_map_server`` loads as they are (``map_server`` with
``yaml_filename``, or ``nav2_map_server/src/map_io.cpp``'s
``loadMapFromYaml``), read against that code on the humble, jazzy and
rolling branches:

* the image's top row is the map's last row (max y): ``loadMapFromFile``
  flips the image (``result.colwise().reverse()``; humble writes row ``y``
  to ``height - y - 1``), so rows are written from the top of the map down;
* ``origin: [x, y, yaw]`` is the pose of the lower-left corner of cell
  (0, 0), ``resolution`` metres per cell; ``negate: 0``.

Modes (the yaml's ``mode``):

``raw`` (default; ``map.pgm``)
    The pixel *is* the value: 0..100, and 255 for unknown (``loadMapFromFile``
    raw: ``gray.cast<int8_t>()``, values outside [0, 100] become -1; Nav2's
    own ``saveMapToFile`` writes unknown as ``MaxRGB``). Exact, every cell.
``scale`` (``map.png``)
    Grey ``round(255 * (100 - v) / 100)`` (white free, black lethal), unknown
    fully transparent. ``free_thresh: 0.0`` and ``occupied_thresh: 1.0`` make
    the loader's ramp ``(occ - free) / (occupied - free) * 100`` give back
    every value 0..100 exactly (the grey step is 100/255 < 0.5 of a unit).
    A PGM has no transparency, so unknown needs a PNG: Nav2's
    ``checkSaveParameters`` warns the same ("Map mode 'scale' requires
    transparency") and its saver defaults to PNG in this mode.
``trinary`` (``map.pgm``)
    Three classes, as ``map_saver`` writes them: values ``<= free_thresh * 100``
    free (254), ``>= occupied_thresh * 100`` lethal (0), the rest and unknown
    205 (unknown); the yaml gets Nav2's fixed 0.65 / 0.196, which separate
    those three pixels. Lossy by design: the grades between become unknown.

Nav2's ``map_server`` stamps the map with its ``frame_id`` parameter
(default ``map``); a grid in another frame says so in a yaml comment.

:class:`Nav2MapWriter` streams the image band by band (top of the map
first), so a map much larger than memory can be written; the yaml is
written last, so it never names a half-written image.
"""

from __future__ import annotations

import math
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Literal, get_args

import numpy as np
import numpy.typing as npt

__all__ = [
    "NAV2_MODES",
    "Nav2Map",
    "Nav2MapWriter",
    "Nav2Mode",
    "encode_pixels",
    "write_nav2_map",
]

Nav2Mode = Literal["raw", "scale", "trinary"]
NAV2_MODES: tuple[str, ...] = get_args(Nav2Mode)

RAW_UNKNOWN = 255
"""Raw pixel of an unknown cell (Nav2's saver: ``MaxRGB``; the loader: out of [0, 100])."""
TRINARY_FREE, TRINARY_OCCUPIED, TRINARY_UNKNOWN = 254, 0, 205
"""Trinary pixels, as ``saveMapToFile`` writes them."""
_CHUNK_CELLS = 16384  # cells encoded at once
# The thresholds ``saveMapToFile`` writes for trinary maps: they separate 254, 205 and 0.
TRINARY_YAML_OCCUPIED, TRINARY_YAML_FREE = 0.65, 0.196


@dataclass(frozen=True, slots=True)
class Nav2Map:
    """The files written: the yaml to give ``map_server`` and the image it names."""

    yaml: Path
    image: Path
    mode: str


def _check_thresholds(free_thresh: float, occupied_thresh: float) -> None:
    if not (
        math.isfinite(free_thresh)
        and math.isfinite(occupied_thresh)
        and 0.0 <= free_thresh < occupied_thresh <= 1.0
    ):
        msg = (
            "Nav2 thresholds need 0 <= free_thresh < occupied_thresh <= 1, got "
            f"free_thresh={free_thresh!r}, occupied_thresh={occupied_thresh!r}"
        )
        raise ValueError(msg)


def encode_pixels(
    occupancy: npt.NDArray[Any],
    mode: str,
    *,
    free_thresh: float = 0.25,
    occupied_thresh: float = 0.65,
) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8] | None]:
    """The (grey, alpha) pixels of occupancy values (int8, -1 or 0..100); alpha only in scale.

    Same shape as ``occupancy``; no row flip (the writer flips). ValueError
    for a value outside {-1, 0..100} or an unknown mode.
    """
    occ = np.asarray(occupancy)
    if occ.dtype.kind not in "iu":
        msg = f"occupancy must be an integer array (-1, 0..100), got dtype {occ.dtype}"
        raise ValueError(msg)
    bad = (occ != -1) & ((occ < 0) | (occ > 100))
    if bad.any():
        msg = f"occupancy values must be -1 or 0..100, got e.g. {int(occ[bad][0])}"
        raise ValueError(msg)
    unknown = occ < 0
    v = occ.astype(np.int16)
    if mode == "raw":
        return np.where(unknown, RAW_UNKNOWN, v).astype(np.uint8), None
    if mode == "scale":
        # np.rint: half to even; the loader's round trip holds either way (error <= 0.2 unit).
        grey = np.rint(255.0 * (100 - v) / 100.0)
        grey = np.where(unknown, 128, grey).astype(np.uint8)
        alpha = np.where(unknown, 0, 255).astype(np.uint8)
        return grey, alpha
    if mode == "trinary":
        _check_thresholds(free_thresh, occupied_thresh)
        free = ~unknown & (v <= round(free_thresh * 100))
        lethal = ~unknown & (v >= round(occupied_thresh * 100))
        grey = np.full(occ.shape, TRINARY_UNKNOWN, np.uint8)
        grey[free] = TRINARY_FREE
        grey[lethal] = TRINARY_OCCUPIED
        return grey, None
    msg = f"Nav2 map mode must be one of {', '.join(NAV2_MODES)}, got {mode!r}"
    raise ValueError(msg)


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


class Nav2MapWriter:
    """Writes a Nav2 map band by band, from the top of the map (max y) down.

    ``write_band(rows)`` takes ``(n, width)`` occupancy rows in grid order (row
    0 the lowest y of the band); call it for consecutive bands from the
    highest down, ``height`` rows in all, then :meth:`close`.
    """

    def __init__(
        self,
        out_dir: Path,
        *,
        width: int,
        height: int,
        origin_x: float,
        origin_y: float,
        resolution: float,
        frame: str = "map",
        mode: str = "raw",
        free_thresh: float = 0.25,
        occupied_thresh: float = 0.65,
        name: str = "map",
    ) -> None:
        if mode not in NAV2_MODES:
            msg = f"Nav2 map mode must be one of {', '.join(NAV2_MODES)}, got {mode!r}"
            raise ValueError(msg)
        if width <= 0 or height <= 0:
            msg = f"a Nav2 map needs width and height > 0, got {width} x {height}"
            raise ValueError(msg)
        if not (math.isfinite(resolution) and resolution > 0):
            msg = f"resolution must be > 0 m, got {resolution!r}"
            raise ValueError(msg)
        if not (math.isfinite(origin_x) and math.isfinite(origin_y)):
            msg = f"origin must be finite, got ({origin_x!r}, {origin_y!r})"
            raise ValueError(msg)
        _check_thresholds(free_thresh, occupied_thresh)
        self.width, self.height, self.mode = width, height, mode
        self.origin = (float(origin_x), float(origin_y))
        self.resolution = float(resolution)
        self.frame = frame
        self.free_thresh, self.occupied_thresh = free_thresh, occupied_thresh
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        self.image = out_dir / f"{name}.{'png' if mode == 'scale' else 'pgm'}"
        self.yaml = out_dir / f"{name}.yaml"
        self._partial = self.image.with_name(self.image.name + ".partial")
        self._rows = 0
        self._f: IO[bytes] = self._partial.open("wb")
        self._z: Any = None
        if mode == "scale":
            self._f.write(b"\x89PNG\r\n\x1a\n")
            # 8-bit greyscale with alpha (colour type 4), no interlace.
            ihdr = struct.pack(">IIBBBBB", width, height, 8, 4, 0, 0, 0)
            self._f.write(_png_chunk(b"IHDR", ihdr))
            self._z = zlib.compressobj(6)
        else:
            self._f.write(f"P5\n{width} {height}\n255\n".encode("ascii"))

    def write_band(self, rows: npt.NDArray[Any]) -> None:
        """Rows ``(n, width)`` of the map, lowest y first; bands go from the top down."""
        rows = np.asarray(rows)
        if rows.ndim != 2 or rows.shape[1] != self.width:
            msg = f"a band must be (n, {self.width}), got {rows.shape}"
            raise ValueError(msg)
        if self._rows + rows.shape[0] > self.height:
            msg = f"more rows than the map's height {self.height}"
            raise ValueError(msg)
        # A few rows at a time, the highest first (the image's top row is the map's
        # highest y): the encoding's temporaries stay small whatever the band.
        step = max(1, _CHUNK_CELLS // self.width)
        for top in range(rows.shape[0], 0, -step):
            chunk = rows[max(0, top - step) : top]
            grey, alpha = encode_pixels(
                chunk, self.mode, free_thresh=self.free_thresh,
                occupied_thresh=self.occupied_thresh,
            )  # fmt: skip
            grey = grey[::-1]
            if self._z is None:
                self._f.write(np.ascontiguousarray(grey).tobytes())
            else:
                assert alpha is not None
                px = np.empty((grey.shape[0], 1 + 2 * self.width), np.uint8)
                px[:, 0] = 0  # PNG filter type None
                px[:, 1::2] = grey
                px[:, 2::2] = alpha[::-1]
                data = self._z.compress(px.tobytes())
                if data:
                    self._f.write(_png_chunk(b"IDAT", data))
        self._rows += rows.shape[0]

    def close(self) -> Nav2Map:
        """Finish the image, then write the yaml; every row must have been written."""
        if self._rows != self.height:
            self.abort()
            msg = f"the map got {self._rows} of {self.height} rows"
            raise ValueError(msg)
        if self._z is not None:
            self._f.write(_png_chunk(b"IDAT", self._z.flush()))
            self._f.write(_png_chunk(b"IEND", b""))
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        os.replace(self._partial, self.image)
        if self.mode == "scale":
            free, occupied = 0.0, 1.0
        elif self.mode == "trinary":
            free, occupied = TRINARY_YAML_FREE, TRINARY_YAML_OCCUPIED
        else:  # raw: the loader reads both keys (and ignores them)
            free, occupied = self.free_thresh, self.occupied_thresh
        lines = [
            "# travmap traversability for nav2_map_server: 0 free .. 100 lethal, -1 unknown",
            f"# grid frame {self.frame!r}"
            + ("" if self.frame == "map" else f": set map_server's frame_id to {self.frame!r}"),
            f"image: {self.image.name}",
            f"mode: {self.mode}",
            f"resolution: {self.resolution!r}",
            f"origin: [{self.origin[0]!r}, {self.origin[1]!r}, 0.0]",
            "negate: 0",
            f"occupied_thresh: {float(occupied)!r}",
            f"free_thresh: {float(free)!r}",
        ]
        tmp = self.yaml.with_name(self.yaml.name + ".partial")
        tmp.write_text("\n".join(lines) + "\n")
        os.replace(tmp, self.yaml)
        return Nav2Map(yaml=self.yaml, image=self.image, mode=self.mode)

    def abort(self) -> None:
        """Drop the half-written image."""
        if not self._f.closed:
            self._f.close()
        self._partial.unlink(missing_ok=True)


def write_nav2_map(
    out_dir: Path,
    occupancy: npt.NDArray[Any],
    *,
    origin_x: float,
    origin_y: float,
    resolution: float,
    frame: str = "map",
    mode: str = "raw",
    free_thresh: float = 0.25,
    occupied_thresh: float = 0.65,
    name: str = "map",
) -> Nav2Map:
    """``map.yaml`` + ``map.pgm`` (``map.png`` in scale mode) of a whole (H, W) occupancy grid."""
    occ = np.asarray(occupancy)
    if occ.ndim != 2:
        msg = f"occupancy must be (H, W), got shape {occ.shape}"
        raise ValueError(msg)
    w = Nav2MapWriter(
        out_dir, width=occ.shape[1], height=occ.shape[0], origin_x=origin_x, origin_y=origin_y,
        resolution=resolution, frame=frame, mode=mode, free_thresh=free_thresh,
        occupied_thresh=occupied_thresh, name=name,
    )  # fmt: skip
    try:
        w.write_band(occ)
    except BaseException:
        w.abort()
        raise
    return w.close()
