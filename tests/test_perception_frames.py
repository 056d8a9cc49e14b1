"""JPEG and raw frames in segmentation requests, and the client's seam checks (pure)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from schemas.codec import decode, encode
from schemas.messages import MaterialInfo, RecognizeResult, SegmentationRequest, SegmentationResult
from service.perception.frames import (
    decode_jpeg,
    encode_jpeg,
    request_frame,
    segmentation_request,
)
from service.perception.validate import check_recognition, check_segmentation


def _frame(h: int = 48, w: int = 64) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    rgb = np.stack([xx * 4 % 256, yy * 5 % 256, (xx + yy) % 256], axis=-1)
    return rgb.astype(np.uint8)


def test_raw_request_round_trips_exactly_and_jpeg_closely() -> None:
    rgb = _frame()
    raw = decode(encode(segmentation_request("r", rgb, ("a",), stamp_ns=3, transport="raw")))
    assert isinstance(raw, SegmentationRequest)
    assert np.array_equal(request_frame(raw), rgb)
    jpg = decode(encode(segmentation_request("r", rgb, ("a",), stamp_ns=3, quality=95)))
    assert isinstance(jpg, SegmentationRequest)
    assert jpg.image is None
    assert jpg.frame_size == (48, 64)
    back = request_frame(jpg)
    assert back.shape == rgb.shape
    assert back.dtype == np.uint8
    assert float(np.abs(back.astype(int) - rgb).mean()) < 4.0  # JPEG, not a copy


def test_a_jpeg_that_lies_about_its_size_or_is_not_a_jpeg_is_refused() -> None:
    jpeg = encode_jpeg(_frame(), 90)
    lying = SegmentationRequest(
        request_id="r", stamp_ns=0, prompts=("a",), jpeg=jpeg, jpeg_size=(480, 848)
    )
    with pytest.raises(ValueError, match=r"decodes to \(48, 64\), the request says \(480, 848\)"):
        request_frame(lying)
    with pytest.raises(ValueError, match="not a decodable JPEG"):
        decode_jpeg(b"\xff\xd8 not really")
    with pytest.raises(ValueError, match="quality"):
        encode_jpeg(_frame(), 0)
    with pytest.raises(ValueError, match="transport"):
        segmentation_request("r", _frame(), ("a",), stamp_ns=0, transport="png")  # type: ignore[arg-type]


def _result(**kw: object) -> SegmentationResult:
    base: dict[str, object] = {
        "request_id": "r1", "stamp_ns": 0, "prompts": ("a", "b"),
        "masks": np.zeros((2, 4, 5), bool), "confidences": np.array([0.5, 0.0], np.float32),
        "latency_s": 0.0,
    }  # fmt: skip
    base.update(kw)
    return SegmentationResult(**base)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kw", "why"),
    [
        ({}, None),
        ({"request_id": "r2"}, "is for request 'r2'"),
        ({"prompts": ("b", "a")}, "reply is for prompts"),
        ({"masks": np.zeros((2, 2, 5), bool)}, "masks are"),
        (
            {
                "prompts": ("a",),
                "masks": np.zeros((1, 4, 5), bool),
                "confidences": np.array([0.5], np.float32),
            },
            "reply is for prompts",
        ),
        ({"confidences": np.array([1.2, 0.0], np.float32)}, r"in \[0, 1\]"),
        ({"confidences": np.array([np.nan, 0.0], np.float32)}, r"in \[0, 1\]"),
    ],
)
def test_segmentation_seam(kw: dict[str, object], why: str | None) -> None:
    got = check_segmentation(_result(**kw), request_id="r1", prompts=("a", "b"), frame_size=(4, 5))
    if why is None:
        assert got is None
    else:
        assert got is not None
        assert re.search(why, got), got


def test_recognition_seam() -> None:
    def res(*materials: MaterialInfo, rid: str = "q") -> RecognizeResult:
        return RecognizeResult(
            request_id=rid, stamp_ns=0, materials=materials, model="m", latency_s=0.1
        )

    ok = MaterialInfo(name="snow", mu=0.2)
    assert check_recognition(res(ok), request_id="q", max_materials=3, mu_max=1.5) is None
    assert "for request" in str(
        check_recognition(res(ok, rid="x"), request_id="q", max_materials=3, mu_max=1.5)
    )
    assert "names 0 materials" in str(
        check_recognition(res(), request_id="q", max_materials=3, mu_max=1.5)
    )
    assert "outside" in str(
        check_recognition(
            res(MaterialInfo(name="ice", mu=4.0)), request_id="q", max_materials=3, mu_max=1.5
        )
    )
