"""Segmentation replies are checked against their request before they touch the map."""

from __future__ import annotations

import numpy as np
import pytest

from workers.perception.protocols import SegmentationOutput
from workers.perception.validate import SegmentationReplyError, check_segmentation


def _out(prompts: tuple[str, ...], shape: tuple[int, int], conf: list[float]) -> SegmentationOutput:
    # Built without __post_init__, as a remote reply decoded field by field could be.
    out = object.__new__(SegmentationOutput)
    object.__setattr__(out, "prompts", prompts)
    object.__setattr__(out, "masks", np.zeros((len(conf), *shape), bool))
    object.__setattr__(out, "confidences", np.asarray(conf, np.float32))
    object.__setattr__(out, "latency_s", 0.0)
    return out


def test_a_fitting_reply_passes() -> None:
    out = _out(("snow", "wood"), (4, 6), [0.5, 1.0])
    assert check_segmentation(out, ["snow", "wood"], (4, 6)) is out


@pytest.mark.parametrize(
    ("out", "why"),
    [
        (_out(("wood", "snow"), (4, 6), [0.5, 0.5]), "prompts"),
        (_out(("snow",), (4, 6), [0.5]), "prompts"),
        (_out(("snow", "wood"), (3, 6), [0.5, 0.5]), "frame"),
        (_out(("snow", "wood"), (4, 6), [0.5, 1.0000001]), r"\[0, 1\]"),
        (_out(("snow", "wood"), (4, 6), [0.5, float("nan")]), r"\[0, 1\]"),
    ],
)
def test_a_reply_that_does_not_fit_is_refused(out: SegmentationOutput, why: str) -> None:
    with pytest.raises(SegmentationReplyError, match=why):
        check_segmentation(out, ["snow", "wood"], (4, 6))


def test_fewer_masks_than_prompts_is_refused() -> None:
    out = _out(("snow", "wood"), (4, 6), [0.5, 0.5])
    object.__setattr__(out, "masks", np.zeros((1, 4, 6), bool))
    with pytest.raises(SegmentationReplyError, match="masks"):
        check_segmentation(out, ["snow", "wood"], (4, 6))
