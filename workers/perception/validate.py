"""Checks on a segmentation reply before it touches the map.

A segmenter may be remote (a worker on another machine, another version,
another bug), so its reply is checked against the request at the seam: the
prompts in the order they were sent, one mask per prompt at the frame's
size, confidences in ``[0, 1]``. A reply that fails raises
:class:`SegmentationReplyError`; the caller counts it and skips the frame.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from workers.perception.errors import SegmenterError
from workers.perception.protocols import SegmentationOutput

__all__ = ["SegmentationReplyError", "check_segmentation"]


class SegmentationReplyError(SegmenterError):
    """A segmenter answered, but the answer does not fit the request."""


def check_segmentation(
    out: SegmentationOutput, prompts: Sequence[str], frame_hw: tuple[int, int]
) -> SegmentationOutput:
    """``out`` if it answers ``prompts`` on a frame of ``frame_hw`` (H, W) pixels.

    Raises:
        SegmentationReplyError: naming what does not fit.
    """
    want = tuple(prompts)
    if tuple(out.prompts) != want:
        msg = f"reply is for prompts {list(out.prompts)}, the request sent {list(want)}"
        raise SegmentationReplyError(msg)
    masks = np.asarray(out.masks)
    if masks.ndim != 3 or masks.shape[0] != len(want):
        msg = f"{len(want)} prompts need ({len(want)}, H, W) masks, got shape {masks.shape}"
        raise SegmentationReplyError(msg)
    if masks.shape[1:] != tuple(frame_hw):
        msg = f"masks are {masks.shape[1:]} (H, W), the frame is {tuple(frame_hw)}"
        raise SegmentationReplyError(msg)
    conf = np.asarray(out.confidences, dtype=np.float64)
    if conf.shape != (len(want),):
        msg = f"{len(want)} prompts need {len(want)} confidences, got shape {conf.shape}"
        raise SegmentationReplyError(msg)
    if not bool(np.all(np.isfinite(conf) & (conf >= 0.0) & (conf <= 1.0))):
        msg = f"confidences must be in [0, 1], got {conf.tolist()}"
        raise SegmentationReplyError(msg)
    return out
