"""A simulated text-prompted segmenter (SAM3's place in the simulator).

:class:`SimSegmenter` answers from the renderer's label image: a prompt names
a material by its name or an alias (a shared non-colour word, so "brown wood"
finds "osb" when "wood" is one of its alias words), and its mask is that
material's pixels with the boundary moved by a random 0..``boundary_px``
pixels (eroded or dilated), as a real segmenter's masks wander around edges.
Everything runs on the event loop: OpenCV erodes an 848x480 mask in well
under a millisecond, so no thread pool is needed.
"""

from __future__ import annotations

import asyncio
import math
import random
import time
from collections.abc import Callable, Sequence

import cv2
import numpy as np
import numpy.typing as npt

from workers.perception.errors import SegmenterError
from workers.perception.protocols import SegmentationOutput, check_prompts, check_rgb
from workers.sim.frames import FrameRegistry, MaterialTable

__all__ = ["LabelSource", "SimSegmenter", "registry_label_source"]

LabelSource = Callable[[int, npt.NDArray[np.uint8]], npt.NDArray[np.integer] | None]
"""``(stamp_ns, rgb) -> (H, W)`` integer material ids of that frame, or None if unknown."""


def registry_label_source(registry: FrameRegistry) -> LabelSource:
    """Labels by exact stamp, falling back to the image match (stamp 0, unknown stamps)."""

    def source(stamp_ns: int, rgb: npt.NDArray[np.uint8]) -> npt.NDArray[np.integer] | None:
        labels = registry.labels_for(stamp_ns)
        if labels is not None:
            return labels
        matched = registry.match(rgb)
        return None if matched is None else matched[1]

    return source


class SimSegmenter:
    """A :class:`~workers.perception.protocols.Segmenter` over rendered label images.

    Args:
        label_source: where the label image of a frame comes from
            (:func:`registry_label_source`, or any callable).
        table: the world's materials (names and aliases for prompt matching).
        latency_s: wall time of a call, seconds: fixed or ``(low, high)``
            uniform (SAM3 on a large GPU: ~40 ms + ~20 ms per prompt).
        boundary_px: largest boundary error, pixels; 0 gives exact masks.
        seed: seed of the boundary and confidence draws.
        base_confidence: mean confidence of a found material, in [0, 1].
        confidence_noise: half-width of the uniform confidence noise.
    """

    def __init__(
        self,
        label_source: LabelSource,
        table: MaterialTable,
        *,
        latency_s: float | tuple[float, float] = 0.15,
        boundary_px: int = 2,
        seed: int | None = None,
        base_confidence: float = 0.85,
        confidence_noise: float = 0.05,
    ) -> None:
        lo, hi = (latency_s, latency_s) if isinstance(latency_s, int | float) else latency_s
        if not (math.isfinite(hi) and 0.0 <= lo <= hi):
            msg = f"latency_s must be >= 0 or (low, high) with 0 <= low <= high, got {latency_s}"
            raise ValueError(msg)
        if boundary_px < 0:
            msg = f"boundary_px must be >= 0, got {boundary_px}"
            raise ValueError(msg)
        if not 0.0 <= base_confidence <= 1.0:
            msg = f"base_confidence must be in [0, 1], got {base_confidence}"
            raise ValueError(msg)
        if not confidence_noise >= 0.0:
            msg = f"confidence_noise must be >= 0, got {confidence_noise}"
            raise ValueError(msg)
        self.label_source = label_source
        self.table = table
        self.latency_s = (float(lo), float(hi))
        self.boundary_px = int(boundary_px)
        self.base_confidence = float(base_confidence)
        self.confidence_noise = float(confidence_noise)
        self._rng = random.Random(seed)
        self._closed = False
        self.calls = 0
        """Completed segment calls."""

    async def aclose(self) -> None:
        """Mark closed; later calls raise SegmenterError."""
        self._closed = True

    def _perturb(self, mask: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
        r = self._rng.randint(0, self.boundary_px)
        if r == 0:
            return mask
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        op = cv2.erode if self._rng.random() < 0.5 else cv2.dilate
        out = op(mask.view(np.uint8), kernel)
        return np.asarray(out, dtype=np.uint8).view(np.bool_)

    async def segment(
        self, rgb: npt.NDArray[np.uint8], prompts: Sequence[str], *, stamp_ns: int = 0
    ) -> SegmentationOutput:
        """One mask and confidence per prompt.

        A prompt that names no material of the table, or one absent from the
        frame, gets an empty mask and confidence 0.

        Raises:
            ValueError: ``rgb`` is not an RGB image.
            TypeError: a prompt is not a string.
            SegmenterError: closed, or no label image for the frame.
        """
        check_rgb(rgb)
        if self._closed:
            msg = "SimSegmenter is closed"
            raise SegmenterError(msg)
        check_prompts(prompts)
        t0 = time.monotonic()
        latency = self._rng.uniform(*self.latency_s)
        labels = self.label_source(stamp_ns, rgb)
        if labels is None:
            msg = f"no label image for the frame stamped {stamp_ns} ns"
            raise SegmenterError(msg)
        h, w = rgb.shape[:2]
        if labels.shape != (h, w):
            msg = f"label image has shape {labels.shape}, the frame {(h, w)}"
            raise SegmenterError(msg)
        masks = np.zeros((len(prompts), h, w), dtype=np.bool_)
        confidences = np.zeros(len(prompts), dtype=np.float32)
        for k, prompt in enumerate(prompts):
            material = self.table.lookup(prompt)
            if material is None:
                continue
            mask = self._perturb(labels == material)
            if not mask.any():
                continue  # not in view, or eroded away: SAM3 finds nothing either
            masks[k] = mask
            noise = self._rng.uniform(-self.confidence_noise, self.confidence_noise)
            confidences[k] = min(1.0, max(0.0, self.base_confidence + noise))
        # Sleep only what the work did not already take.
        await asyncio.sleep(max(0.0, latency - (time.monotonic() - t0)))
        self.calls += 1
        return SegmentationOutput(
            prompts=tuple(prompts),
            masks=masks,
            confidences=confidences,
            latency_s=time.monotonic() - t0,
        )
