"""Checks at the seam: a worker's reply is checked before it touches the map.

Pure functions over decoded messages. Each returns None for a good reply or
one line saying what is wrong, so the pool client can count the reply, log
it once per worker and skip it. The segmentation rules (prompts and their
order, mask count and size, confidences in [0, 1]) are those of
:func:`workers.perception.validate.check_segmentation`, which the pipelines
apply again to whatever segmenter they hold; here the request id is checked
as well, which only the wire message carries.
"""

from __future__ import annotations

import math
from typing import cast

from schemas.messages import RecognizeResult, SegmentationResult
from workers.perception import validate
from workers.perception.protocols import SegmentationOutput

__all__ = ["check_recognition", "check_segmentation"]


def check_segmentation(
    res: SegmentationResult,
    *,
    request_id: str,
    prompts: tuple[str, ...],
    frame_size: tuple[int, int],
) -> str | None:
    """Why ``res`` cannot answer the request ``request_id``; None if it can.

    Checked: the request id, the prompts and their order, one mask per prompt
    of the frame's (height, width), confidences finite and in [0, 1].
    """
    if res.request_id != request_id:
        return f"reply is for request {res.request_id!r}, not {request_id!r}"
    try:
        # The result has the output's fields (prompts, masks, confidences); building a
        # SegmentationOutput first would reject bad confidences with a different message.
        validate.check_segmentation(cast("SegmentationOutput", res), prompts, frame_size)
    except validate.SegmentationReplyError as exc:
        return str(exc)
    return None


def check_recognition(
    res: RecognizeResult, *, request_id: str, max_materials: int, mu_max: float
) -> str | None:
    """Why ``res`` cannot answer the recognize request ``request_id``; None if it can."""
    if res.request_id != request_id:
        return f"reply is for request {res.request_id!r}, not {request_id!r}"
    if not 1 <= len(res.materials) <= max_materials:
        return f"reply names {len(res.materials)} materials, expected 1 to {max_materials}"
    for m in res.materials:
        if not m.name.strip():
            return "a material has an empty name"
        if not (math.isfinite(m.mu) and 0.0 <= m.mu <= mu_max):
            return f"material {m.name!r}: mu {m.mu} outside [0, {mu_max:g}]"
    return None
