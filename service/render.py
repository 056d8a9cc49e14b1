"""Pictures of grids: one colour map and legend per layer, shared by every picture.

Every command that draws a layer (``demo``, ``map``, ``grid``, ``monitor
--png``, the live web page of ``monitor --web`` and its Foxglove grids) goes
through :data:`LAYERS`, so a colour means the same thing wherever it is seen.
The web page does not copy the tables: it loads :func:`colormaps_json` from
the monitor, so the two cannot drift.

Quantisation is part of the contract: a finite value ``v`` of a continuous
layer becomes the code ``1 + round(clip((v - vmin) / (vmax - vmin), 0, 1) * 254)``
and code 0 means unknown (NaN); a code's colour is ``lut[code]``. Python
(:func:`codes`, :func:`colorize_layer`) and the page's JavaScript do exactly
this, so a cell has the same RGB in a PNG and on screen. Categorical layers
(material ids) use ``1 + id % len(palette)``, code 0 for "none" (id < 0).

Images are drawn north-up: grid row 0 (lowest y) is the bottom of the image.
Unknown cells are grey. Colours are RGB here and converted to BGR only when
a file is written.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import cv2
import numpy as np
import numpy.typing as npt

__all__ = [
    "LAYERS",
    "UNKNOWN_RGB",
    "LayerStyle",
    "codes",
    "colorize",
    "colorize_layer",
    "colormaps_json",
    "label",
    "layer_legend",
    "layer_picture",
    "legend",
    "lut",
    "nice_length",
    "panel",
    "scale_bar",
    "stack",
    "truth_comparison",
    "write_png",
]

UNKNOWN_RGB: Final = (90, 90, 90)
#: Number of colour steps of a continuous map (codes 1..255; 0 is unknown).
STEPS: Final = 255

# Traversability: green (easy) -> yellow -> red (lethal), as costmaps are usually drawn.
_TRAV_STOPS = np.array([[40, 170, 60], [240, 220, 40], [220, 40, 30]], dtype=np.float64)
# Materials: Okabe-Ito and a few more, distinguishable with the common colour blindnesses.
_PALETTE: Final = (
    (230, 159, 0), (86, 180, 233), (0, 158, 115), (240, 228, 66), (0, 114, 178),
    (213, 94, 0), (204, 121, 167), (255, 255, 255), (150, 75, 0), (120, 200, 120),
    (170, 120, 230), (0, 0, 0),
)  # fmt: skip

_CV_MAPS: Final = {
    "viridis": cv2.COLORMAP_VIRIDIS,
    "turbo": cv2.COLORMAP_TURBO,
    "cividis": cv2.COLORMAP_CIVIDIS,
}


@functools.cache
def lut(cmap: str) -> npt.NDArray[np.uint8]:
    """(256, 3) RGB of codes 0..255 for a continuous map: row 0 unknown, rows 1..255 the ramp."""
    t = np.linspace(0.0, 1.0, STEPS)
    if cmap == "trav":
        k = t * (len(_TRAV_STOPS) - 1)
        i = np.minimum(k.astype(np.int64), len(_TRAV_STOPS) - 2)
        f = (k - i)[:, None]
        ramp = np.rint(_TRAV_STOPS[i] * (1 - f) + _TRAV_STOPS[i + 1] * f).astype(np.uint8)
    elif cmap in _CV_MAPS:
        g = np.rint(t * 255).astype(np.uint8)[:, None]
        ramp = np.asarray(cv2.applyColorMap(g, _CV_MAPS[cmap])[:, 0, ::-1], dtype=np.uint8)
    else:
        msg = f"unknown colour map {cmap!r} (one of trav, {', '.join(_CV_MAPS)})"
        raise ValueError(msg)
    out = np.empty((STEPS + 1, 3), dtype=np.uint8)
    out[0] = UNKNOWN_RGB
    out[1:] = ramp
    out.setflags(write=False)
    return out


@dataclass(frozen=True, kw_only=True, slots=True)
class LayerStyle:
    """How one layer is drawn.

    topic/field: where the monitor finds it (``map/<topic>``, layer ``field``).
    scale: multiplies the wire value before colouring (radians -> degrees).
    vmin, vmax: the colour range in display units (``unit``); values beyond are clipped.
    categorical: ids (>= 0) coloured from a palette, -1 none.
    """

    name: str
    title: str
    topic: str
    field: str
    unit: str
    vmin: float = 0.0
    vmax: float = 1.0
    cmap: str = "viridis"
    scale: float = 1.0
    categorical: bool = False

    def __post_init__(self) -> None:
        if not self.categorical:
            lut(self.cmap)  # ValueError naming an unknown map
            if not self.vmax > self.vmin:
                msg = f"LayerStyle {self.name!r}: vmax must be > vmin, got {self.vmin}..{self.vmax}"
                raise ValueError(msg)

    def values(self, raw: npt.NDArray[Any]) -> npt.NDArray[np.float64]:
        """Wire values -> display units, NaN for unknown (occupancy -1, label < 0)."""
        v = np.asarray(raw, dtype=np.float64)
        if raw.dtype == np.int8 or self.categorical:
            v = np.where(v < 0, np.nan, v)
        return v * self.scale if self.scale != 1.0 else v

    def colors(self) -> npt.NDArray[np.uint8]:
        """(n, 3) RGB of codes 0..n-1 (0 = unknown)."""
        if self.categorical:
            pal = np.array([UNKNOWN_RGB, *_PALETTE], dtype=np.uint8)
            pal.setflags(write=False)
            return pal
        return lut(self.cmap)


#: Every layer a picture may show, by name. The web page's layer switch lists these.
LAYERS: Final[Mapping[str, LayerStyle]] = {
    s.name: s
    for s in (
        LayerStyle(name="traversability", title="O_trav", topic="map/traversability",
                   field="occupancy", unit="cost", vmin=0.0, vmax=100.0, cmap="trav"),
        LayerStyle(name="slope", title="slope", topic="map/slope", field="alpha", unit="deg",
                   vmin=0.0, vmax=30.0, cmap="viridis", scale=180.0 / math.pi),
        LayerStyle(name="friction", title="friction mu", topic="map/friction", field="mu",
                   unit="mu", vmin=0.0, vmax=1.0, cmap="turbo"),
        LayerStyle(name="material", title="material", topic="map/friction", field="material",
                   unit="", categorical=True),
        LayerStyle(name="confidence", title="confidence", topic="map/confidence",
                   field="confidence", unit="", vmin=0.0, vmax=1.0, cmap="cividis"),
        LayerStyle(name="step", title="step", topic="map/slope", field="step", unit="m",
                   vmin=0.0, vmax=0.5, cmap="viridis"),
        LayerStyle(name="roughness", title="roughness", topic="map/slope", field="roughness",
                   unit="m", vmin=0.0, vmax=0.1, cmap="viridis"),
    )
}  # fmt: skip


def _style(layer: str | LayerStyle) -> LayerStyle:
    if isinstance(layer, LayerStyle):
        return layer
    try:
        return LAYERS[layer]
    except KeyError:
        msg = f"unknown layer {layer!r} (one of {', '.join(LAYERS)})"
        raise ValueError(msg) from None


def codes(layer: str | LayerStyle, values: npt.ArrayLike) -> npt.NDArray[np.uint8]:
    """Display values (NaN unknown) -> colour codes, same shape (see the module docstring)."""
    s = _style(layer)
    v = np.asarray(values, dtype=np.float64)
    known = np.isfinite(v)
    out = np.zeros(v.shape, dtype=np.uint8)
    if s.categorical:
        n = len(_PALETTE)
        out[known] = 1 + (v[known].astype(np.int64) % n)
        return out
    t = np.clip((v[known] - s.vmin) / (s.vmax - s.vmin), 0.0, 1.0)
    out[known] = 1 + np.rint(t * (STEPS - 1)).astype(np.uint8)
    return out


def colorize_layer(layer: str | LayerStyle, values: npt.ArrayLike) -> npt.NDArray[np.uint8]:
    """(H, W) display values (NaN unknown) -> (H, W, 3) RGB, north-up (row 0 at the bottom)."""
    s = _style(layer)
    rgb = s.colors()[codes(s, values)]
    return np.ascontiguousarray(rgb[::-1])


def colorize(
    values: npt.ArrayLike, vmin: float, vmax: float, *, cmap: str = "trav"
) -> npt.NDArray[np.uint8]:
    """(H, W) floats (NaN = unknown) -> (H, W, 3) RGB, north-up, with any range and map."""
    style = LayerStyle(name="-", title="-", topic="-", field="-", unit="", vmin=vmin, vmax=vmax,
                       cmap=cmap)  # fmt: skip
    return colorize_layer(style, values)


def colormaps_json(material_names: Mapping[int, str] | None = None) -> dict[str, Any]:
    """The registry as JSON for the web page: per layer its range, unit and colours by code."""
    layers = {}
    for name, s in LAYERS.items():
        layers[name] = {
            "title": s.title,
            "topic": s.topic,
            "field": s.field,
            "unit": s.unit,
            "vmin": s.vmin,
            "vmax": s.vmax,
            "categorical": s.categorical,
            "colors": s.colors().tolist(),
        }
    return {
        "steps": STEPS,
        "unknown": list(UNKNOWN_RGB),
        "palette_size": len(_PALETTE),
        "layers": layers,
        "materials": {str(k): v for k, v in (material_names or {}).items()},
    }


def label(img: npt.NDArray[np.uint8], text: str, *, scale: int = 4) -> npt.NDArray[np.uint8]:
    """Upscale (nearest) and add a title bar above."""
    big = cv2.resize(
        img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST
    )
    bar = np.full((28, big.shape[1], 3), 255, dtype=np.uint8)
    cv2.putText(bar, text, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([bar, big])


def layer_legend(
    layer: str | LayerStyle, *, width: int = 256, material_names: Mapping[int, str] | None = None
) -> npt.NDArray[np.uint8]:
    """The layer's legend: a colour bar with its range and unit, or material swatches."""
    s = _style(layer)
    font = cv2.FONT_HERSHEY_SIMPLEX
    if s.categorical:
        names = sorted((material_names or {}).items())
        canvas = np.full((22 * max(1, len(names)) + 8, width + 120, 3), 255, dtype=np.uint8)
        cv2.putText(canvas, "none", (2, 16), font, 0.32, UNKNOWN_RGB, 1, cv2.LINE_AA)
        pal = s.colors()
        for k, (mid, mname) in enumerate(names):
            y = 4 + 22 * k
            code = int(codes(s, np.array([mid]))[0])
            canvas[y : y + 14, 60:74] = pal[code]
            cv2.putText(canvas, mname, (80, y + 12), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        return canvas
    ramp = np.tile(np.linspace(s.vmin, s.vmax, width), (14, 1))
    bar = colorize_layer(s, ramp)
    canvas = np.full((40, width + 120, 3), 255, dtype=np.uint8)
    canvas[4:18, 60 : 60 + width] = bar
    cv2.putText(canvas, f"{s.vmin:g}", (60, 34), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(
        canvas, f"{s.vmax:g} {s.unit}", (60 + width - 20, 34), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA
    )
    cv2.putText(canvas, "unknown", (2, 16), font, 0.32, UNKNOWN_RGB, 1, cv2.LINE_AA)
    return canvas


def legend(
    vmin: float, vmax: float, unit: str, *, cmap: str = "trav", width: int = 256
) -> npt.NDArray[np.uint8]:
    """A horizontal colour bar with its range (any range and map; prefer :func:`layer_legend`)."""
    style = LayerStyle(name="-", title="-", topic="-", field="-", unit=unit, vmin=vmin,
                       vmax=vmax, cmap=cmap)  # fmt: skip
    return layer_legend(style, width=width)


def nice_length(x: float) -> float:
    """The largest of 1, 2, 5 x 10^k not above x (x > 0)."""
    decade = 10.0 ** math.floor(math.log10(x))
    for m in (5.0, 2.0, 1.0):
        if m * decade <= x:
            return m * decade
    return decade


def scale_bar(img: npt.NDArray[np.uint8], *, resolution: float, scale: int) -> None:
    """Draw a scale bar (a round number of metres, ~1/5 of the width) at the bottom left, in place.

    resolution: metres per cell; scale: image pixels per cell.
    """
    width_m = img.shape[1] / scale * resolution
    if width_m <= 0:
        return
    bar_m = nice_length(width_m / 5)
    bar_px = round(bar_m / resolution * scale)
    if bar_px < 8:
        return
    y = img.shape[0] - 10
    cv2.line(img, (10, y), (10 + bar_px, y), (255, 255, 255), 3)
    cv2.line(img, (10, y), (10 + bar_px, y), (0, 0, 0), 1)
    cv2.putText(
        img, f"{bar_m:g} m", (10, y - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
        cv2.LINE_AA,
    )  # fmt: skip


def layer_picture(
    layer: str | LayerStyle,
    values: npt.ArrayLike,
    *,
    resolution: float,
    title: str | None = None,
    max_side_px: int = 800,
    max_scale: int = 8,
    material_names: Mapping[int, str] | None = None,
) -> npt.NDArray[np.uint8]:
    """A whole picture of one layer: title, map (north-up, unknown grey), scale bar, legend.

    values: (H, W) in display units (:meth:`LayerStyle.values` of the wire layer), NaN unknown.
    resolution: metres per cell.
    """
    s = _style(layer)
    v = np.asarray(values, dtype=np.float64)
    h, w = v.shape
    scale = max(1, min(max_scale, max_side_px // max(h, w, 1)))
    name = title if title is not None else (f"{s.title} ({s.unit})" if s.unit else s.title)
    img = label(colorize_layer(s, v), name, scale=scale)
    scale_bar(img, resolution=resolution, scale=scale)
    return stack([img, layer_legend(s, material_names=material_names)])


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


def truth_comparison(
    est: npt.NDArray[np.float64],
    truths: Sequence[tuple[str, npt.NDArray[np.float64], float | None]],
) -> npt.NDArray[np.uint8]:
    """The estimate against each ground truth: one row per truth, RGB.

    Each row: the estimate, the truth (titled by its name) and ``|est - truth|``
    where both are known (titled with the RMSE given beside it, if any). All
    traversability layers (O_trav 0..100, NaN unknown), one legend below.
    """
    est_img = label(colorize_layer("traversability", est), "estimate")
    rows = []
    for name, truth, rmse in truths:
        err = np.where(np.isfinite(est) & np.isfinite(truth), np.abs(est - truth), np.nan)
        title = f"|error| vs {name}" + (f" (RMSE {rmse:.1f})" if rmse is not None else "")
        rows.append(
            panel([
                est_img,
                label(colorize_layer("traversability", truth), f"{name} truth"),
                label(colorize_layer("traversability", err), title),
            ])
        )  # fmt: skip
    return stack([*rows, layer_legend("traversability")])
