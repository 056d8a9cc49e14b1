"""Size limits on decoded messages: what a hostile or broken publisher may not send.

A message can be well formed and still absurd: a 50-million-point cloud, a
100-megapixel image, a thousand prompts, a 1 MB frame name. Each would cost
the service memory and time before any kernel rejected it. :func:`check`
refuses such a message with :class:`LimitExceededError` naming the field,
the size and the limit; the consumer counts it and skips it, as for any
other bad message.

The defaults leave room for real sensors (an OS1-128 at 2048 columns is
262,144 points; a D455's depth is 1280x720) and stay far below what would
hurt a 2-core robot.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

from schemas.errors import SchemaError
from schemas.messages import (
    CameraInfo,
    DepthImage,
    GridMap,
    Health,
    Image,
    MaterialEstimate,
    Message,
    PointCloud,
    RecognizeRequest,
    RecognizeResult,
    SegmentationRequest,
    SegmentationResult,
    Transform,
)

__all__ = ["LimitExceededError", "MessageLimits", "check", "check_size"]

_MIB: Final = 1 << 20


class LimitExceededError(SchemaError):
    """A well-formed message larger than the configured limits allow."""


@dataclass(frozen=True, kw_only=True, slots=True)
class MessageLimits:
    """Upper bounds per message (all inclusive).

    max_bytes: encoded size of one message, bytes.
    max_points: points in one cloud.
    max_pixels: pixels (H*W) in one image or depth image.
    max_grid_cells: cells (H*W) of one grid layer.
    max_prompts: text prompts (and masks) in one segmentation request or reply.
    max_string: characters in any name, frame id, prompt or key.
    max_entries: entries in a health message's counters or gauges, or
        materials in one estimate.
    """

    max_bytes: int = 64 * _MIB
    max_points: int = 2_000_000
    max_pixels: int = 4096 * 4096
    max_grid_cells: int = 16_000_000
    max_prompts: int = 16
    max_string: int = 256
    max_entries: int = 512

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                msg = f"MessageLimits.{name} must be an int >= 1, got {value!r}"
                raise ValueError(msg)


def check_size(n_bytes: int, limits: MessageLimits, *, what: str = "message") -> None:
    """Refuse an encoded message before decoding it, if it is too large."""
    if n_bytes > limits.max_bytes:
        msg = f"{what} is {n_bytes} bytes, more than max_bytes = {limits.max_bytes}"
        raise LimitExceededError(msg)


def _over(what: str, value: int, limit_name: str, limit: int) -> None:
    if value > limit:
        msg = f"{what} is {value}, more than {limit_name} = {limit}"
        raise LimitExceededError(msg)


def _strings(where: str, limits: MessageLimits, **strings: str) -> None:
    for name, s in strings.items():
        _over(f"{where}.{name} length", len(s), "max_string", limits.max_string)


def check(msg: Message, limits: MessageLimits) -> Message:
    """``msg`` if it is within ``limits``; raises :class:`LimitExceededError` naming the field."""
    where = type(msg).__name__
    match msg:
        case PointCloud():
            _over(f"{where} points", msg.xyz.shape[0], "max_points", limits.max_points)
            _strings(where, limits, frame=msg.frame)
            _over(f"{where} fields", len(msg.fields), "max_entries", limits.max_entries)
        case Image() | DepthImage():
            h, w = msg.data.shape[:2]
            _over(f"{where} pixels ({h}x{w})", h * w, "max_pixels", limits.max_pixels)
            _strings(where, limits, frame=msg.frame)
        case CameraInfo():
            _over(f"{where} pixels", msg.width * msg.height, "max_pixels", limits.max_pixels)
            _strings(where, limits, frame=msg.frame)
        case Transform():
            _strings(where, limits, parent=msg.parent, child=msg.child)
        case GridMap():
            h, w = msg.spec.shape
            _over(f"{where} cells ({h}x{w})", h * w, "max_grid_cells", limits.max_grid_cells)
            _over(f"{where} layers", len(msg.layers), "max_entries", limits.max_entries)
        case MaterialEstimate():
            _over(f"{where} materials", len(msg.materials), "max_entries", limits.max_entries)
            _strings(where, limits, source=msg.source)
            for k, m in enumerate(msg.materials):
                _strings(f"{where}.materials[{k}]", limits, name=m.name)
        case SegmentationRequest():
            _over(f"{where} prompts", len(msg.prompts), "max_prompts", limits.max_prompts)
            _strings(where, limits, request_id=msg.request_id)
            for k, p in enumerate(msg.prompts):
                _strings(f"{where}.prompts[{k}]", limits, prompt=p)
            if msg.image is not None:
                check(msg.image, limits)
            else:  # a JPEG frame: its announced size (decoding checks it matches)
                h, w = msg.frame_size
                _over(f"{where} JPEG pixels ({h}x{w})", h * w, "max_pixels", limits.max_pixels)
        case SegmentationResult():
            _over(f"{where} prompts", len(msg.prompts), "max_prompts", limits.max_prompts)
            _strings(where, limits, request_id=msg.request_id)
            for k, p in enumerate(msg.prompts):
                _strings(f"{where}.prompts[{k}]", limits, prompt=p)
            if msg.masks.ndim == 3:
                h, w = msg.masks.shape[1:]
                _over(f"{where} mask pixels ({h}x{w})", h * w, "max_pixels", limits.max_pixels)
        case RecognizeRequest() | RecognizeResult():
            _strings(where, limits, request_id=msg.request_id)
            items = msg.hints if isinstance(msg, RecognizeRequest) else msg.materials
            _over(f"{where} materials", len(items), "max_entries", limits.max_entries)
            for k, m in enumerate(items):
                _strings(f"{where}.materials[{k}]", limits, name=m.name)
        case Health():
            n = len(msg.counters) + len(msg.gauges)
            _over(f"{where} counters and gauges", n, "max_entries", limits.max_entries)
            _strings(where, limits, node=msg.node)
            for key in (*msg.counters, *msg.gauges):
                _strings(f"{where} key", limits, name=key)
        case _:
            pass
    return msg
