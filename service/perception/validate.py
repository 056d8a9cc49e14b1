"""Checks at the seam: a worker's reply is checked before it touches the map.

Pure functions over decoded messages. Each returns None for a good reply or
one line saying what is wrong, so the pool client can count the reply, log
it once per worker and skip it. (The lead's ``workers/perception/validate.py``
supersedes this once it is on main; the rules are the same.)
"""

from __future__ import annotations

import math

import numpy as np

from schemas.messages import RecognizeResult, SegmentationResult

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
    if tuple(res.prompts) != tuple(prompts):
        return f"reply prompts {list(res.prompts)} != requested {list(prompts)}"
    want = (len(prompts), *frame_size)
    if res.masks.shape != want:
        return f"masks have shape {res.masks.shape}, the request needs {want}"
    conf = np.asarray(res.confidences, dtype=np.float64)
    if conf.shape != (len(prompts),):
        return f"{conf.shape[0]} confidences for {len(prompts)} prompts"
    if not bool(np.all(np.isfinite(conf) & (conf >= 0.0) & (conf <= 1.0))):
        return f"confidences {conf.round(3).tolist()} are not all in [0, 1]"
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
