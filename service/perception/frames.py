"""Camera frames in segmentation requests: JPEG for an uplink, raw for loopback.

A raw 848x480 rgb8 frame is 1.22 MB on the wire; as JPEG at quality 90 it is
~20x smaller for a few milliseconds of OpenCV on the robot (``travmap bench
pool`` measures both). The worker decodes it back to ``(H, W, 3) uint8`` RGB
before its segmenter sees it, and checks the decoded size against the size
the request announced.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np
import numpy.typing as npt

from schemas.messages import Image, SegmentationRequest
from workers.perception.protocols import check_rgb

__all__ = ["FrameTransport", "decode_jpeg", "encode_jpeg", "request_frame", "segmentation_request"]

FrameTransport = Literal["jpeg", "raw"]


def encode_jpeg(rgb: npt.NDArray[np.uint8], quality: int) -> bytes:
    """JPEG bytes of an ``(H, W, 3) uint8`` RGB image at ``quality`` (1..100)."""
    check_rgb(rgb)
    if not 1 <= quality <= 100:
        msg = f"JPEG quality must be in [1, 100], got {quality}"
        raise ValueError(msg)
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)  # OpenCV encodes BGR
    ok, buf = cv2.imencode(".jpg", bgr, [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:
        msg = f"OpenCV could not JPEG-encode an image of shape {rgb.shape}"
        raise ValueError(msg)
    return bytes(buf.tobytes())


def decode_jpeg(data: bytes) -> npt.NDArray[np.uint8]:
    """``(H, W, 3) uint8`` RGB of JPEG bytes; ValueError if they are not a colour JPEG."""
    buf = np.frombuffer(data, dtype=np.uint8)
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    if bgr is None:
        msg = f"not a decodable JPEG ({len(data)} bytes)"
        raise ValueError(msg)
    return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))


def segmentation_request(
    request_id: str,
    rgb: npt.NDArray[np.uint8],
    prompts: tuple[str, ...],
    *,
    stamp_ns: int,
    transport: FrameTransport = "jpeg",
    quality: int = 90,
) -> SegmentationRequest:
    """A request carrying ``rgb`` as JPEG (``transport="jpeg"``) or raw rgb8."""
    if transport == "jpeg":
        return SegmentationRequest(
            request_id=request_id,
            stamp_ns=stamp_ns,
            prompts=prompts,
            jpeg=encode_jpeg(rgb, quality),
            jpeg_size=(int(rgb.shape[0]), int(rgb.shape[1])),
        )
    if transport != "raw":
        msg = f"frame transport must be 'jpeg' or 'raw', got {transport!r}"
        raise ValueError(msg)
    image = Image(stamp_ns=stamp_ns, frame="camera", encoding="rgb8", data=check_rgb(rgb))
    return SegmentationRequest(
        request_id=request_id, stamp_ns=stamp_ns, prompts=prompts, image=image
    )


def request_frame(req: SegmentationRequest) -> npt.NDArray[np.uint8]:
    """The request's frame as ``(H, W, 3) uint8`` RGB (decoded, BGR swapped, size checked)."""
    if req.image is not None:
        data = req.image.data
        rgb = data if req.image.encoding == "rgb8" else data[..., ::-1]
        return np.ascontiguousarray(rgb)
    assert req.jpeg is not None  # the message guarantees one of the two
    rgb = decode_jpeg(req.jpeg)
    if rgb.shape[:2] != req.frame_size:
        msg = f"JPEG decodes to {rgb.shape[:2]}, the request says {req.frame_size}"
        raise ValueError(msg)
    return rgb
