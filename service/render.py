"""Pictures of grids: colour maps, legends and side-by-side panels (PNG via OpenCV).

Images are drawn north-up: grid row 0 (lowest y) is the bottom of the image.
Unknown cells are grey. Colours are RGB here and converted to BGR only when
a file is written.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

__all__ = ["colorize", "label", "panel", "write_png"]

UNKNOWN_RGB = (90, 90, 90)

# Traversability: green (easy) -> yellow -> red (lethal), as costmaps are usually drawn.
_TRAV_STOPS = np.array([[40, 170, 60], [240, 220, 40], [220, 40, 30]], dtype=np.float64)


def _ramp(t: npt.NDArray[np.float64], stops: npt.NDArray[np.float64]) -> npt.NDArray[np.uint8]:
    t = np.clip(t, 0.0, 1.0) * (len(stops) - 1)
    k = np.minimum(t.astype(np.int64), len(stops) - 2)
    f = (t - k)[..., None]
    out: npt.NDArray[np.uint8] = (stops[k] * (1 - f) + stops[k + 1] * f).astype(np.uint8)
    return out


def colorize(
    values: npt.ArrayLike, vmin: float, vmax: float, *, cmap: str = "trav"
) -> npt.NDArray[np.uint8]:
    """(H, W) floats (NaN = unknown) -> (H, W, 3) RGB, north-up."""
    v = np.asarray(values, dtype=np.float64)
    t = (v - vmin) / (vmax - vmin)
    rgb: npt.NDArray[np.uint8]
    if cmap == "trav":
        rgb = _ramp(np.nan_to_num(t), _TRAV_STOPS)
    else:
        cv_map = {"viridis": cv2.COLORMAP_VIRIDIS, "turbo": cv2.COLORMAP_TURBO}[cmap]
        g = (np.clip(np.nan_to_num(t), 0, 1) * 255).astype(np.uint8)
        rgb = np.asarray(cv2.applyColorMap(g, cv_map)[..., ::-1], dtype=np.uint8)
    rgb = rgb.copy()
    rgb[~np.isfinite(v)] = UNKNOWN_RGB
    return np.ascontiguousarray(rgb[::-1])


def label(img: npt.NDArray[np.uint8], text: str, *, scale: int = 4) -> npt.NDArray[np.uint8]:
    """Upscale (nearest) and add a title bar above."""
    big = cv2.resize(
        img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST
    )
    bar = np.full((28, big.shape[1], 3), 255, dtype=np.uint8)
    cv2.putText(bar, text, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([bar, big])


def legend(
    vmin: float, vmax: float, unit: str, *, cmap: str = "trav", width: int = 256
) -> npt.NDArray[np.uint8]:
    """A horizontal colour bar with its range."""
    ramp = np.tile(np.linspace(vmin, vmax, width), (14, 1))
    bar = colorize(ramp, vmin, vmax, cmap=cmap)
    canvas = np.full((40, width + 120, 3), 255, dtype=np.uint8)
    canvas[4:18, 60 : 60 + width] = bar
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(canvas, f"{vmin:g}", (60, 34), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(
        canvas, f"{vmax:g} {unit}", (60 + width - 20, 34), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA
    )
    cv2.putText(canvas, "unknown", (2, 16), font, 0.32, UNKNOWN_RGB, 1, cv2.LINE_AA)
    return canvas


def panel(images: Sequence[npt.NDArray[np.uint8]], *, gap: int = 8) -> npt.NDArray[np.uint8]:
    """Images side by side on white, top-aligned."""
    h = max(i.shape[0] for i in images)
    cols: list[npt.NDArray[np.uint8]] = []
    for k, img in enumerate(images):
        pad = np.full((h, img.shape[1], 3), 255, dtype=np.uint8)
        pad[: img.shape[0]] = img
        cols.append(pad)
        if k < len(images) - 1:
            cols.append(np.full((h, gap, 3), 255, dtype=np.uint8))
    return np.hstack(cols)


def stack(images: Sequence[npt.NDArray[np.uint8]]) -> npt.NDArray[np.uint8]:
    """Images one above the other on white, left-aligned."""
    w = max(i.shape[1] for i in images)
    rows = []
    for img in images:
        pad = np.full((img.shape[0], w, 3), 255, dtype=np.uint8)
        pad[:, : img.shape[1]] = img
        rows.append(pad)
    return np.vstack(rows)


def write_png(path: str | Path, rgb: npt.NDArray[np.uint8]) -> None:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(p), np.ascontiguousarray(rgb[..., ::-1])):
        msg = f"could not write {p}"
        raise OSError(msg)
