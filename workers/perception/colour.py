"""A segmenter that reads the pixels: each pixel to the nearest of a palette of colours.

For measuring what a lossy frame transport (JPEG) does to segmentation: a
segmenter that looks frames up by image match (the simulated one) returns
the same labels for any frame close enough, so equal masks would prove
nothing. This one decides every pixel from its colour, so each JPEG
artefact that moves a pixel across a boundary shows in the masks. Pure numpy.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = ["colour_masks", "mask_iou", "palette_of", "pixel_iou"]


def colour_masks(
    rgb: npt.NDArray[np.uint8], palette: npt.NDArray[np.floating], *, max_dist: float = 60.0
) -> npt.NDArray[np.bool_]:
    """(K, H, W) masks: pixel (i, j) belongs to colour k when k is its nearest palette
    colour (Euclidean in RGB, 0-255) and no farther than ``max_dist``."""
    img = np.asarray(rgb, dtype=np.float32)
    if img.ndim != 3 or img.shape[2] != 3:
        msg = f"colour_masks: expected an (H, W, 3) RGB image, got {img.shape}"
        raise ValueError(msg)
    pal = np.asarray(palette, dtype=np.float32).reshape(-1, 3)
    d2 = ((img[None, :, :, :] - pal[:, None, None, :]) ** 2).sum(axis=3)
    nearest = np.argmin(d2, axis=0)
    near_enough = np.take_along_axis(d2, nearest[None], axis=0)[0] <= max_dist**2
    masks: npt.NDArray[np.bool_] = (nearest[None] == np.arange(len(pal))[:, None, None]) & (
        near_enough[None]
    )
    return masks


def palette_of(rgb: npt.NDArray[np.uint8], k: int, *, seed: int = 0) -> npt.NDArray[np.float32]:
    """``k`` dominant colours of an image (k-means on a fixed sample of its pixels)."""
    px = np.asarray(rgb, dtype=np.float32).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    sample = px[rng.choice(len(px), size=min(len(px), 20000), replace=False)]
    centres = sample[rng.choice(len(sample), size=k, replace=False)]
    for _ in range(30):
        lab = np.argmin(((sample[:, None] - centres[None]) ** 2).sum(axis=2), axis=1)
        new = np.array(
            [sample[lab == c].mean(axis=0) if (lab == c).any() else centres[c] for c in range(k)]
        )
        if np.allclose(new, centres, atol=0.1):
            break
        centres = new
    return centres.astype(np.float32)


def mask_iou(a: npt.NDArray[np.bool_], b: npt.NDArray[np.bool_]) -> list[float]:
    """IoU of each pair of masks (K, H, W); masks empty in both are left out."""
    out = []
    for k in range(len(a)):
        union = int((a[k] | b[k]).sum())
        if union:
            out.append(float((a[k] & b[k]).sum()) / union)
    return out


def pixel_iou(a: npt.NDArray[np.bool_], b: npt.NDArray[np.bool_]) -> float:
    """IoU over all masks at once (K, H, W): every labelled pixel weighs the same, so a
    sliver of a material does not weigh as much as the ground (NaN when both are empty)."""
    union = int((a | b).sum())
    return float((a & b).sum()) / union if union else float("nan")
