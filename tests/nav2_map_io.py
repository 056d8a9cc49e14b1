"""A faithful Python model of Nav2's map loader, for tests (no ROS needed).

Models ``nav2_map_server/src/map_io.cpp`` of ros-navigation/navigation2:

* ``loadMapYaml``: the keys ``image`` (relative to the yaml's folder),
  ``resolution``, ``origin`` (3 elements, else an error), ``free_thresh``,
  ``occupied_thresh`` (both required, as ``yaml_get_value`` throws when
  one is missing), ``mode`` (default trinary; ``map_mode_from_string``,
  case-insensitive) and ``negate`` (int, else bool);
* ``loadMapFromFile``, two versions:

  - ``"jazzy"``: the Eigen version on the jazzy, kilted and main branches
    (jazzy f4108e5, main a3a9704): grey ``I`` channel as uint8, ``normalized
    = gray / 255.0f`` (float32), ``1 - normalized`` unless negate; trinary
    and scale: occupied where ``>= occupied_thresh``, free where ``<=
    free_thresh``, else unknown, scale rounding ``(n - free) / (occ - free) *
    100`` in between (float32, ``round``: half away from zero), any alpha
    below 255 unknown; raw: ``gray.cast<int8_t>()``, values outside [0, 100]
    unknown; then ``result.colwise().reverse()`` (the image's top row is the
    map's last row);
  - ``"humble"``: the per-pixel loop on the humble branch (3c3db59): ``shade``
    the mean of the R, G, B quanta (trinary averages in ``MaxRGB - alpha``
    too when the image has alpha), ``occ = negate ? shade : 1 - shade`` in
    double; trinary: occupied where ``occupied_thresh < occ``, free where
    ``occ < free_thresh``; scale: unknown where the pixel is not opaque, then
    the same strict tests, ``std::rint`` in between; raw ``round(shade *
    255)`` kept when in [0, 100]; row ``y`` goes to ``height - y - 1``.

Images are decoded with OpenCV (libpng and OpenCV's PxM reader), standing in
for GraphicsMagick; an 8-bit grey pixel ``v`` is the Magick quantum ``v /
255`` of full scale either way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

__all__ = ["LoadedMap", "load_map_from_yaml"]

OCC_GRID_UNKNOWN, OCC_GRID_FREE, OCC_GRID_OCCUPIED = -1, 0, 100  # nav2_util/occ_grid_values.hpp


@dataclass(frozen=True)
class LoadedMap:
    """nav_msgs/OccupancyGrid as map_io fills it: ``data`` (height, width), row 0 at
    ``origin`` (the bottom of the image), values -1..100."""

    data: npt.NDArray[np.int8]
    resolution: float
    origin: tuple[float, float, float]
    width: int
    height: int


class MapLoadError(Exception):
    """What loadMapFromYaml reports as INVALID_MAP_METADATA / INVALID_MAP_DATA."""


def _yaml(path: Path) -> dict[str, Any]:
    from ruamel.yaml import YAML  # YAML 1.2, as yaml-cpp

    doc = YAML(typ="safe").load(path.read_text())
    if not isinstance(doc, dict):
        msg = f"{path}: not a YAML map"
        raise MapLoadError(msg)
    return doc


def load_map_yaml(path: Path) -> dict[str, Any]:
    """``loadMapYaml``: the load parameters."""
    doc = _yaml(path)
    for key in ("image", "resolution", "origin", "free_thresh", "occupied_thresh", "negate"):
        if key not in doc:  # yaml_get_value: "Failed to parse YAML tag '<key>'"
            msg = f"Failed to parse YAML tag '{key}'"
            raise MapLoadError(msg)
    image = str(doc["image"])
    if not image:
        msg = "The image tag was empty."
        raise MapLoadError(msg)
    if not image.startswith("/"):
        image = str(path.parent / image)
    origin = [float(v) for v in doc["origin"]]
    if len(origin) != 3:
        msg = f"value of the 'origin' tag should have 3 elements, not {len(origin)}"
        raise MapLoadError(msg)
    mode = str(doc.get("mode", "trinary")).lower()
    if mode not in ("trinary", "scale", "raw"):
        raise MapLoadError("map_mode_name")
    negate = doc["negate"]
    return {
        "image": Path(image),
        "resolution": float(doc["resolution"]),
        "origin": (origin[0], origin[1], origin[2]),
        "free_thresh": float(doc["free_thresh"]),
        "occupied_thresh": float(doc["occupied_thresh"]),
        "mode": mode,
        "negate": bool(int(negate)) if not isinstance(negate, bool) else negate,
    }


def _decode(image: Path) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8] | None]:
    """(grey, alpha or None), 8-bit: what GraphicsMagick gives map_io for our files."""
    img = cv2.imread(str(image), cv2.IMREAD_UNCHANGED)
    if img is None:
        msg = f"Failed to load image file {image}"
        raise MapLoadError(msg)
    if img.dtype != np.uint8:
        msg = f"{image}: expected an 8-bit image, got {img.dtype}"
        raise MapLoadError(msg)
    if img.ndim == 2:
        return img, None
    if img.shape[2] == 2:  # grey + alpha (not what OpenCV returns, kept for clarity)
        return img[..., 0], img[..., 1]
    if img.shape[2] == 4:
        b, g, r, a = (img[..., k] for k in range(4))
        if not ((b == g).all() and (g == r).all()):
            msg = f"{image}: a colour image; this model covers grey maps only"
            raise MapLoadError(msg)
        return r, a
    b, g, r = (img[..., k] for k in range(3))
    if not ((b == g).all() and (g == r).all()):
        msg = f"{image}: a colour image; this model covers grey maps only"
        raise MapLoadError(msg)
    return r, None


def _jazzy(p: dict[str, Any], grey: npt.NDArray[np.uint8], alpha: Any) -> npt.NDArray[np.int8]:
    mode = p["mode"]
    if mode in ("trinary", "scale"):
        n = grey.astype(np.float32) / np.float32(255.0)
        if not p["negate"]:
            n = np.float32(1.0) - n
        occ_t, free_t = p["occupied_thresh"], p["free_thresh"]
        # An Eigen float array against a double scalar: the scalar becomes a float.
        occ_f, free_f = np.float32(occ_t), np.float32(free_t)
        result = np.full(grey.shape, OCC_GRID_UNKNOWN, np.int8)
        result[n >= occ_f] = OCC_GRID_OCCUPIED
        result[n <= free_f] = OCC_GRID_FREE
        if mode == "scale":
            between = (n > free_f) & (n < occ_f)
            if between.any():
                # ((normalized - free) / (occ - free)) * 100.0f: float32 Eigen arrays.
                scaled = ((n - free_f) / np.float32(occ_t - free_t)) * np.float32(100.0)
                # Eigen's round(): half away from zero; cast<int8_t> truncates.
                rounded = np.sign(scaled) * np.floor(np.abs(scaled) + np.float32(0.5))
                result[between] = rounded[between].astype(np.int8)
        if alpha is not None:
            result[alpha < 255] = OCC_GRID_UNKNOWN
    else:  # raw
        result = grey.view(np.int8).copy()
        result[(result < OCC_GRID_FREE) | (result > OCC_GRID_OCCUPIED)] = OCC_GRID_UNKNOWN
    return result[::-1].copy()


def _humble(p: dict[str, Any], grey: npt.NDArray[np.uint8], alpha: Any) -> npt.NDArray[np.int8]:
    h, w = grey.shape
    out = np.zeros((h, w), np.int8)
    mode, occ_t, free_t = p["mode"], p["occupied_thresh"], p["free_thresh"]
    for y in range(h):
        for x in range(w):
            channels = [float(grey[y, x])] * 3  # red, green, blue quanta of a grey pixel
            opaque = alpha is None or alpha[y, x] == 255
            if mode == "trinary" and alpha is not None:
                channels.append(float(alpha[y, x]))  # MaxRGB - opacity
            shade = sum(channels) / len(channels) / 255.0
            occ = shade if p["negate"] else 1.0 - shade
            if mode == "trinary":
                if occ_t < occ:
                    cell = OCC_GRID_OCCUPIED
                elif occ < free_t:
                    cell = OCC_GRID_FREE
                else:
                    cell = OCC_GRID_UNKNOWN
            elif mode == "scale":
                if not opaque:
                    cell = OCC_GRID_UNKNOWN
                elif occ_t < occ:
                    cell = OCC_GRID_OCCUPIED
                elif occ < free_t:
                    cell = OCC_GRID_FREE
                else:
                    # std::rint: the current rounding mode, to nearest even.
                    cell = int(np.rint((occ - free_t) / (occ_t - free_t) * 100.0))
            else:
                pct = math.floor(shade * 255 + 0.5)  # std::round: half away from zero
                cell = pct if OCC_GRID_FREE <= pct <= OCC_GRID_OCCUPIED else OCC_GRID_UNKNOWN
            out[h - y - 1, x] = cell
    return out


def load_map_from_yaml(path: Path, version: str = "jazzy") -> LoadedMap:
    """``loadMapFromYaml`` (``version``: ``"jazzy"`` or ``"humble"``, see the module)."""
    p = load_map_yaml(Path(path))
    grey, alpha = _decode(p["image"])
    data = _jazzy(p, grey, alpha) if version == "jazzy" else _humble(p, grey, alpha)
    return LoadedMap(
        data=data,
        resolution=p["resolution"],
        origin=p["origin"],
        width=grey.shape[1],
        height=grey.shape[0],
    )
