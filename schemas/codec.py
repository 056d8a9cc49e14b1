"""Pure encode/decode of travmap messages: msgpack envelopes with raw numpy payloads.

Wire format (version 1 of every schema; ``SegmentationRequest`` is at v2, which
adds ``jpeg`` / ``jpeg_size`` beside the nested raw ``image``, either nil)::

    {"schema": "travmap/<Name>", "v": 1, <field>: <value>, ...}   # a msgpack map

* scalars and strings are msgpack ints, floats (float64), strings and nil;
* an array is ``{"dtype": "<f4", "shape": [N, 3], "data": <bin>}``: numpy's
  little-endian dtype string, the shape, the C-order bytes;
* bool masks of :class:`SegmentationResult` are ``{"shape": [K, H, W],
  "bits": <bin>}``, ``np.packbits`` in C order, big bit order (8x smaller);
* a nested message (``SegmentationRequest.image``) is a nested envelope;
* a :class:`GridSpec` is the map of :meth:`GridSpec.to_dict`.

Decoding is tolerant of unknown extra fields (ignored) and strict about
everything else. A version newer than the class's ``VERSION`` is rejected
with :class:`UnsupportedVersionError`; every other failure is a
:class:`MalformedMessageError` or :class:`UnknownSchemaError`, never a
msgpack, numpy or ``KeyError`` escaping to the consumer.

Copies: decoded arrays are read-only ``np.frombuffer`` views of the ``bin``
objects msgpack hands back (no copy by numpy); msgpack-python itself copies
each ``bin`` out of the input buffer once, as it has no zero-copy mode
(measured: 0.24 ms to unpack a 3 MiB point cloud here). Packed masks are
unpacked into a fresh array.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from typing import Any, Final, TypeVar, cast, overload

import msgpack
import numpy as np
import numpy.typing as npt

from schemas.errors import (
    MalformedMessageError,
    SchemaError,
    UnexpectedSchemaError,
    UnknownSchemaError,
    UnsupportedVersionError,
)
from schemas.grid import GridSpec
from schemas.messages import (
    MESSAGE_TYPES,
    WIRE_DTYPES,
    CameraInfo,
    CellExplanationMsg,
    CellQuery,
    DepthImage,
    GridMap,
    GridWindow,
    Health,
    Image,
    MaterialEstimate,
    MaterialInfo,
    Message,
    PointCloud,
    RecognizeRequest,
    RecognizeResult,
    SegmentationRequest,
    SegmentationResult,
    Transform,
    Twist,
)

__all__ = ["decode", "encode", "peek_header", "publish_time", "read_publish_time"]

M = TypeVar("M", bound=Message)

# Little-endian dtype string -> dtype, for the whitelist of wire dtypes.
_DTYPE_BY_STR: Final[dict[str, np.dtype[np.generic]]] = {
    d.newbyteorder("<").str: d.newbyteorder("<") for d in WIRE_DTYPES
}
# A real array never has more axes than this; bounds the work a hostile shape can cause.
_MAX_NDIM: Final = 8
_BY_SCHEMA: Final[dict[str, type[Message]]] = {cls.SCHEMA: cls for cls in MESSAGE_TYPES}


# --- publish-time attachment ------------------------------------------------------

_PUB_TIME: Final = struct.Struct("<q")


def publish_time(ns: int) -> bytes:
    """The 8-byte attachment (int64 LE, wall-clock ns) a publisher adds at ``put``.

    Latency "from a scan being published to a grid that includes it being
    published" is then measured between the two attachments, whoever listens.
    """
    return _PUB_TIME.pack(ns)


def read_publish_time(attachment: bytes | None) -> int | None:
    """The publish time of a sample, or None if it carries no such attachment."""
    if attachment is None or len(attachment) != _PUB_TIME.size:
        return None
    value: int = _PUB_TIME.unpack(attachment)[0]
    return value


# --- peeking ----------------------------------------------------------------------


def peek_header(data: bytes | memoryview) -> tuple[str, int, int | None]:
    """``(schema, version, stamp_ns)`` of a message without decoding its arrays.

    Monitors and latency probes need only the stamp of a 1.5 MB point cloud:
    this reads the envelope's leading keys and stops before the payload.
    ``stamp_ns`` is None for messages without one.
    """
    try:
        up = msgpack.Unpacker(raw=False, max_buffer_size=len(data))
        up.feed(data)
        n = up.read_map_header()
        head: dict[str, Any] = {}
        # Every schema puts its scalars (stamp_ns among them) before its arrays.
        for _ in range(min(n, 4)):
            key = up.unpack()
            head[key] = up.unpack()
            if key == "stamp_ns":
                break
    except (msgpack.UnpackException, ValueError, TypeError) as exc:
        msg = f"not a travmap message: {exc}"
        raise MalformedMessageError(msg) from None
    schema, version, stamp = head.get("schema"), head.get("v"), head.get("stamp_ns")
    if not isinstance(schema, str) or not isinstance(version, int):
        msg = "not a travmap message: the envelope has no schema and version"
        raise MalformedMessageError(msg)
    return schema, version, stamp if isinstance(stamp, int) else None


# --- encoding ---------------------------------------------------------------------


def encode(msg: Message) -> bytes:
    """The wire bytes of ``msg`` (see the module docstring for the layout)."""
    return msgpack.packb(_envelope(msg), use_bin_type=True, default=_numpy_scalar)  # type: ignore[no-any-return]


def _numpy_scalar(obj: object) -> object:
    # Counters and gauges computed with numpy arrive as numpy scalars.
    if isinstance(obj, np.generic):
        return obj.item()
    msg = f"cannot encode a {type(obj).__name__} on the wire"
    raise TypeError(msg)


def _envelope(msg: Message) -> dict[str, Any]:
    return {"schema": msg.SCHEMA, "v": msg.VERSION, **_fields_of(msg)}


def _array(a: npt.NDArray[np.generic]) -> dict[str, Any]:
    le = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
    # A flat uint8 view lets msgpack pack the array's own memory (no tobytes() copy).
    return {
        "dtype": le.dtype.str,
        "shape": list(le.shape),
        "data": le.reshape(-1).view(np.uint8).data,
    }


def _material_list(materials: tuple[MaterialInfo, ...]) -> list[dict[str, Any]]:
    return [{"name": m.name, "mu": m.mu, "confidence": m.confidence} for m in materials]


def _packed_masks(masks: npt.NDArray[np.bool_]) -> dict[str, Any]:
    return {"shape": list(masks.shape), "bits": np.packbits(masks, axis=None).tobytes()}


def _fields_of(msg: Message) -> dict[str, Any]:
    match msg:
        case PointCloud():
            return {
                "stamp_ns": msg.stamp_ns,
                "frame": msg.frame,
                "xyz": _array(msg.xyz),
                "fields": {k: _array(v) for k, v in msg.fields.items()},
            }
        case Image():
            return {
                "stamp_ns": msg.stamp_ns,
                "frame": msg.frame,
                "encoding": msg.encoding,
                "seq": msg.seq,
                "data": _array(msg.data),
            }
        case DepthImage():
            return {
                "stamp_ns": msg.stamp_ns,
                "frame": msg.frame,
                "scale": msg.scale,
                "seq": msg.seq,
                "data": _array(msg.data),
            }
        case CameraInfo():
            return {
                "stamp_ns": msg.stamp_ns,
                "frame": msg.frame,
                "width": msg.width,
                "height": msg.height,
                "K": _array(msg.K),
                "distortion_model": msg.distortion_model,
                "D": _array(msg.D),
            }
        case Transform():
            return {
                "stamp_ns": msg.stamp_ns,
                "parent": msg.parent,
                "child": msg.child,
                "matrix": _array(msg.matrix),
            }
        case Twist():
            return {
                "stamp_ns": msg.stamp_ns,
                "frame": msg.frame,
                "linear": _array(msg.linear),
                "angular": _array(msg.angular),
            }
        case GridMap():
            return {
                "stamp_ns": msg.stamp_ns,
                "spec": msg.spec.to_dict(),
                "seq": msg.seq,
                "window": None if msg.window is None else list(msg.window),
                "kinds": dict(msg.kinds),
                "layers": {k: _array(v) for k, v in msg.layers.items()},
            }
        case GridWindow():
            return {
                "stamp_ns": msg.stamp_ns,
                "spec": msg.spec.to_dict(),
                "seq": msg.seq,
                "window": list(msg.window),
                "kinds": dict(msg.kinds),
                "layers": {k: _array(v) for k, v in msg.layers.items()},
            }
        case MaterialEstimate():
            return {
                "stamp_ns": msg.stamp_ns,
                "source": msg.source,
                "latency_s": msg.latency_s,
                "materials": _material_list(msg.materials),
            }
        case SegmentationRequest():
            return {
                "request_id": msg.request_id,
                "stamp_ns": msg.stamp_ns,
                "prompts": list(msg.prompts),
                "image": None if msg.image is None else _envelope(msg.image),
                "jpeg": msg.jpeg,
                "jpeg_size": None if msg.jpeg_size is None else list(msg.jpeg_size),
            }
        case RecognizeRequest():
            return {
                "request_id": msg.request_id,
                "stamp_ns": msg.stamp_ns,
                "jpeg": msg.jpeg,
                "hints": _material_list(msg.hints),
            }
        case RecognizeResult():
            return {
                "request_id": msg.request_id,
                "stamp_ns": msg.stamp_ns,
                "model": msg.model,
                "latency_s": msg.latency_s,
                "materials": _material_list(msg.materials),
            }
        case SegmentationResult():
            return {
                "request_id": msg.request_id,
                "stamp_ns": msg.stamp_ns,
                "prompts": list(msg.prompts),
                "latency_s": msg.latency_s,
                "masks": _packed_masks(msg.masks),
                "confidences": _array(msg.confidences),
            }
        case Health():
            return {
                "node": msg.node,
                "stamp_ns": msg.stamp_ns,
                "status": msg.status,
                "counters": dict(msg.counters),
                "gauges": dict(msg.gauges),
            }
        case CellQuery():
            return {"x": msg.x, "y": msg.y}
        case CellExplanationMsg():
            return {"fields": dict(msg.fields)}
    msg_ = f"not a travmap message: {type(msg).__name__}"
    raise TypeError(msg_)


# --- decoding ---------------------------------------------------------------------


@overload
def decode(data: bytes | bytearray | memoryview, expect: None = None) -> Message: ...
@overload
def decode(data: bytes | bytearray | memoryview, expect: type[M]) -> M: ...
def decode(data: bytes | bytearray | memoryview, expect: type[M] | None = None) -> Message | M:
    """The message in ``data``; with ``expect``, it must be of that type.

    Raises a :class:`~schemas.errors.SchemaError` subclass for anything that is
    not a valid message this build understands, and nothing else.
    """
    if expect is not None and expect not in MESSAGE_TYPES:
        msg = f"expect must be a travmap message type, got {expect!r}"
        raise TypeError(msg)
    if not isinstance(data, bytes | bytearray | memoryview):
        # e.g. the None payload of a query sent without one
        msg = f"expected message bytes, got {type(data).__name__}"
        raise MalformedMessageError(msg)
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except (msgpack.UnpackException, ValueError, TypeError, OverflowError) as exc:
        # ExtraData, FormatError, StackError, UnicodeDecodeError, "incomplete input", ...
        msg = f"not a msgpack message ({len(data)} bytes): {exc}"
        raise MalformedMessageError(msg) from None
    # _message checked that the class is ``expect`` when one was given.
    return cast("M", _message(obj, cast("type[Message] | None", expect), where="message"))


def _message(obj: object, expect: type[Message] | None, *, where: str) -> Message:
    if not isinstance(obj, dict):
        msg = f"{where}: expected a msgpack map envelope, got {type(obj).__name__}"
        raise MalformedMessageError(msg)
    schema = obj.get("schema")
    if not isinstance(schema, str):
        msg = f"{where}: envelope has no 'schema' string"
        raise MalformedMessageError(msg)
    cls = _BY_SCHEMA.get(schema)
    if cls is None:
        known = ", ".join(sorted(_BY_SCHEMA))
        msg = f"{where}: unknown schema {schema!r} (this build knows: {known})"
        raise UnknownSchemaError(msg)
    if expect is not None and cls is not expect:
        msg = f"{where}: expected {expect.SCHEMA}, got {schema}"
        raise UnexpectedSchemaError(msg)
    version = obj.get("v")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        msg = f"{where}: {schema} envelope needs a version 'v' >= 1, got {version!r}"
        raise MalformedMessageError(msg)
    if version > cls.VERSION:
        msg = (
            f"{where}: {schema} v{version} is newer than this build understands "
            f"(up to v{cls.VERSION}); upgrade travmap on the receiving side"
        )
        raise UnsupportedVersionError(msg)
    reader = _Reader(f"{schema} v{version}", obj, version)
    try:
        decoded: Message = _DECODERS[cls](reader)
    except (TypeError, ValueError, OverflowError) as exc:  # OverflowError: int(inf) in GridSpec
        if isinstance(exc, SchemaError):  # a nested message's own error, already precise
            raise
        # The constructors' validation errors name the field; say which message it was.
        msg = f"{where}: {schema} v{version}: {exc}"
        raise MalformedMessageError(msg) from None
    return decoded


class _Reader:
    """Field access on one decoded envelope, raising MalformedMessageError that names the field."""

    def __init__(self, where: str, obj: dict[str, Any], version: int = 1) -> None:
        self.where = where
        self.obj = obj
        self.version = version

    def __getitem__(self, name: str) -> Any:
        try:
            return self.obj[name]
        except KeyError:
            msg = f"{self.where}: missing field {name!r}"
            raise MalformedMessageError(msg) from None

    def map(self, name: str) -> dict[str, Any]:
        value = self[name]
        if not isinstance(value, dict):
            msg = f"{self.where}: field {name!r} must be a map, got {type(value).__name__}"
            raise MalformedMessageError(msg)
        return value

    def seq(self, name: str) -> list[Any]:
        value = self[name]
        if not isinstance(value, list):
            msg = f"{self.where}: field {name!r} must be an array, got {type(value).__name__}"
            raise MalformedMessageError(msg)
        return value

    def array(self, name: str) -> npt.NDArray[Any]:
        return _unpack_array(f"{self.where}: field {name!r}", self[name])

    def arrays(self, name: str) -> dict[str, npt.NDArray[Any]]:
        return {
            k: _unpack_array(f"{self.where}: field {name}[{k!r}]", v)
            for k, v in self.map(name).items()
        }

    def masks(self, name: str) -> npt.NDArray[np.bool_]:
        where = f"{self.where}: field {name!r}"
        obj = self.map(name)
        shape = _shape(where, obj.get("shape"))
        bits = obj.get("bits")
        if not isinstance(bits, bytes):
            msg = f"{where}: 'bits' must be bin, got {type(bits).__name__}"
            raise MalformedMessageError(msg)
        n = math.prod(shape)
        if len(bits) != (n + 7) // 8:
            msg = f"{where}: {shape} masks need {(n + 7) // 8} packed bytes, got {len(bits)}"
            raise MalformedMessageError(msg)
        flat = np.unpackbits(np.frombuffer(bits, dtype=np.uint8), count=n)
        return flat.reshape(shape).view(np.bool_)


def _shape(where: str, shape: object) -> tuple[int, ...]:
    if (
        not isinstance(shape, list)
        or len(shape) > _MAX_NDIM
        or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)
    ):
        msg = f"{where}: 'shape' must be a list of at most {_MAX_NDIM} ints >= 0, got {shape!r}"
        raise MalformedMessageError(msg)
    return tuple(shape)


def _unpack_array(where: str, obj: object) -> npt.NDArray[Any]:
    if not isinstance(obj, dict):
        msg = f"{where}: expected an array map, got {type(obj).__name__}"
        raise MalformedMessageError(msg)
    dtype_str = obj.get("dtype")
    dtype = _DTYPE_BY_STR.get(dtype_str) if isinstance(dtype_str, str) else None
    if dtype is None:
        msg = f"{where}: dtype {dtype_str!r} is not a wire dtype ({sorted(_DTYPE_BY_STR)})"
        raise MalformedMessageError(msg)
    shape = _shape(where, obj.get("shape"))
    data = obj.get("data")
    if not isinstance(data, bytes):
        msg = f"{where}: 'data' must be bin, got {type(data).__name__}"
        raise MalformedMessageError(msg)
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        msg = f"{where}: {dtype_str}{list(shape)} needs {expected} bytes, got {len(data)}"
        raise MalformedMessageError(msg)
    # Read-only view of msgpack's bin object: no copy.
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _materials(r: _Reader, field: str = "materials") -> tuple[MaterialInfo, ...]:
    out = []
    for k, m in enumerate(r.seq(field)):
        if not isinstance(m, dict) or "name" not in m or "mu" not in m:
            msg = f"{r.where}: {field}[{k}] must be a map with 'name' and 'mu'"
            raise MalformedMessageError(msg)
        out.append(MaterialInfo(name=m["name"], mu=m["mu"], confidence=m.get("confidence")))
    return tuple(out)


def _image(r: _Reader) -> Image:
    image = _message(r["image"], Image, where=f"{r.where}: field 'image'")
    assert isinstance(image, Image)  # _message checked the schema
    return image


def _segmentation_request(r: _Reader) -> SegmentationRequest:
    # v1: the raw frame only. v2: the raw frame or a JPEG (the other one nil).
    v2 = r.version >= 2
    image = _image(r) if not v2 or r["image"] is not None else None
    jpeg: bytes | None = None
    size: tuple[int, int] | None = None
    if v2 and r["jpeg"] is not None:
        jpeg = r["jpeg"]
        if not isinstance(jpeg, bytes):
            msg = f"{r.where}: field 'jpeg' must be bin or nil, got {type(jpeg).__name__}"
            raise MalformedMessageError(msg)
        s = r["jpeg_size"]
        if not isinstance(s, list) or len(s) != 2:
            msg = f"{r.where}: field 'jpeg_size' must be [height, width], got {s!r}"
            raise MalformedMessageError(msg)
        size = (s[0], s[1])
    return SegmentationRequest(
        request_id=r["request_id"],
        stamp_ns=r["stamp_ns"],
        prompts=r.seq("prompts"),  # type: ignore[arg-type]  # list -> tuple in __post_init__
        image=image,
        jpeg=jpeg,
        jpeg_size=size,
    )


def _grid_spec(r: _Reader) -> GridSpec:
    return GridSpec.from_dict(r.map("spec"))


def _window(r: _Reader) -> tuple[int, int, int, int] | None:
    w = r["window"]
    if w is None:
        return None
    if not isinstance(w, list) or len(w) != 4:
        msg = f"{r.where}: field 'window' must be nil or [i0, i1, j0, j1], got {w!r}"
        raise MalformedMessageError(msg)
    return (w[0], w[1], w[2], w[3])


def _required_window(r: _Reader) -> tuple[int, int, int, int]:
    w = _window(r)
    if w is None:
        msg = f"{r.where}: field 'window' must be [i0, i1, j0, j1], got nil"
        raise MalformedMessageError(msg)
    return w


# One decoder per schema. Each takes the envelope of any supported version
# (v1 everywhere; SegmentationRequest v1 and v2) and builds the message; the
# constructor validates it.
_DECODERS: Final[dict[type[Message], Callable[[_Reader], Any]]] = {
    PointCloud: lambda r: PointCloud(
        stamp_ns=r["stamp_ns"], frame=r["frame"], xyz=r.array("xyz"), fields=r.arrays("fields")
    ),
    Image: lambda r: Image(
        stamp_ns=r["stamp_ns"],
        frame=r["frame"],
        encoding=r["encoding"],
        seq=r["seq"],
        data=r.array("data"),
    ),
    DepthImage: lambda r: DepthImage(
        stamp_ns=r["stamp_ns"],
        frame=r["frame"],
        scale=r["scale"],
        seq=r["seq"],
        data=r.array("data"),
    ),
    CameraInfo: lambda r: CameraInfo(
        stamp_ns=r["stamp_ns"],
        frame=r["frame"],
        width=r["width"],
        height=r["height"],
        K=r.array("K"),
        distortion_model=r["distortion_model"],
        D=r.array("D"),
    ),
    Transform: lambda r: Transform(
        stamp_ns=r["stamp_ns"], parent=r["parent"], child=r["child"], matrix=r.array("matrix")
    ),
    Twist: lambda r: Twist(
        stamp_ns=r["stamp_ns"],
        frame=r["frame"],
        linear=r.array("linear"),
        angular=r.array("angular"),
    ),
    GridMap: lambda r: GridMap(
        stamp_ns=r["stamp_ns"],
        spec=_grid_spec(r),
        seq=r["seq"],
        window=_window(r),
        kinds=r.map("kinds"),
        layers=r.arrays("layers"),
    ),
    GridWindow: lambda r: GridWindow(
        stamp_ns=r["stamp_ns"],
        spec=_grid_spec(r),
        seq=r["seq"],
        window=_required_window(r),
        kinds=r.map("kinds"),
        layers=r.arrays("layers"),
    ),
    MaterialEstimate: lambda r: MaterialEstimate(
        stamp_ns=r["stamp_ns"],
        source=r["source"],
        latency_s=r["latency_s"],
        materials=_materials(r),
    ),
    SegmentationRequest: _segmentation_request,
    RecognizeRequest: lambda r: RecognizeRequest(
        request_id=r["request_id"],
        stamp_ns=r["stamp_ns"],
        jpeg=r["jpeg"],
        hints=_materials(r, "hints"),
    ),
    RecognizeResult: lambda r: RecognizeResult(
        request_id=r["request_id"],
        stamp_ns=r["stamp_ns"],
        model=r["model"],
        latency_s=r["latency_s"],
        materials=_materials(r, "materials"),
    ),
    SegmentationResult: lambda r: SegmentationResult(
        request_id=r["request_id"],
        stamp_ns=r["stamp_ns"],
        prompts=r.seq("prompts"),  # type: ignore[arg-type]
        latency_s=r["latency_s"],
        masks=r.masks("masks"),
        confidences=r.array("confidences"),
    ),
    Health: lambda r: Health(
        node=r["node"],
        stamp_ns=r["stamp_ns"],
        status=r["status"],
        counters=r.map("counters"),
        gauges=r.map("gauges"),
    ),
    CellQuery: lambda r: CellQuery(x=r["x"], y=r["y"]),
    CellExplanationMsg: lambda r: CellExplanationMsg(fields=r.map("fields")),
}
