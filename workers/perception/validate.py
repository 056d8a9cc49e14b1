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

__all__ = ["CameraFrameError", "SegmentationReplyError", "check_camera_frame", "check_segmentation"]

#: Colour encodings perception can use (the VLM and the segmenter need colour).
COLOUR_ENCODINGS = ("rgb8", "bgr8")


class SegmentationReplyError(SegmenterError):
    """A segmenter answered, but the answer does not fit the request."""


class CameraFrameError(ValueError):
    """A colour + depth pair that perception cannot use; the message says why."""


def check_camera_frame(
    encoding: str,
    colour_shape: tuple[int, ...],
    depth_shape: tuple[int, ...],
    info_wh: tuple[int, int],
) -> None:
    """Check one colour + depth pair before perception sees it.

    encoding: the colour image's encoding; colour_shape: its array shape,
    (H, W, 3) pixels; depth_shape: the depth image's (H, W); info_wh: the
    camera info's (width, height) pixels.

    Raises:
        CameraFrameError: mono8 or another non-colour encoding, an empty
            image, depth at another size than colour, or intrinsics for
            another size.
    """
    if encoding not in COLOUR_ENCODINGS:
        msg = f"colour image is {encoding!r}; perception needs one of {list(COLOUR_ENCODINGS)}"
        raise CameraFrameError(msg)
    if len(colour_shape) != 3 or colour_shape[2] != 3 or min(colour_shape[:2]) < 1:
        msg = f"colour image must be (H, W, 3) with H, W >= 1, got shape {colour_shape}"
        raise CameraFrameError(msg)
    if tuple(depth_shape) != tuple(colour_shape[:2]):
        msg = f"depth is {tuple(depth_shape)} (H, W), colour is {tuple(colour_shape[:2])}"
        raise CameraFrameError(msg)
    w, h = info_wh
    if (h, w) != tuple(colour_shape[:2]):
        msg = f"camera info is for {w}x{h} pixels, the image is {colour_shape[1]}x{colour_shape[0]}"
        raise CameraFrameError(msg)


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
