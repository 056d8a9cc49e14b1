"""ROS messages <-> travmap messages: pure array math, no Zenoh, no files.

Inputs are messages as rosbags deserialises them (``typestore.deserialize_cdr``
or ``deserialize_ros1``), from any typestore: only the attribute layout is
used (``msg.header.stamp.sec``, ``msg.fields[k].offset``, ...), so ROS 2
Humble/Jazzy, ROS 1 Noetic and types read from a bag's own definitions all
work. The ROS 1 ``CameraInfo`` spells ``D, K, R, P`` in capitals; both
spellings are read.

Arrays are views of the message's buffer where the layout allows it:

* ``sensor_msgs/PointCloud2``: the points are a structured ``np.ndarray`` over
  ``data`` (``point_step`` bytes each, rows ``row_step`` apart), and ``x, y,
  z`` an ``(N, 3)`` strided view when they are three equal floats side by
  side. Only dropping "no return" points (NaN, or the Ouster driver's
  ``(0, 0, 0)``) copies, once, into the float32 ``(M, 3)`` the map takes.
* ``sensor_msgs/Image``: an ``(H, W[, C])`` view honouring ``step`` padding.

Frame ids lose a leading ``/`` (ROS 1's ``/base_link`` is ``base_link``).
Stamps are int64 nanoseconds. Bad input raises
:class:`~service.ros2.errors.ConversionError` (a ``ValueError``) naming what
was wrong.

The reverse (``*_to_ros``) builds ROS messages of a given typestore from
travmap arrays, for replay onto ROS topics and for tests.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from schemas.messages import CameraInfo, DepthImage, Image, PointCloud, Transform
from service.ros2.errors import ConversionError
from service.runtime.poses import PoseBuffer

__all__ = [
    "COLOR_ENCODINGS",
    "CONVERTIBLE",
    "DEPTH_ENCODINGS",
    "POINTFIELD_DTYPES",
    "CloudConversion",
    "add_tf_message",
    "camera_info_from_ros",
    "camera_info_to_ros",
    "cloud_from_ros",
    "compressed_image_from_ros",
    "frame_id",
    "from_ros",
    "image_from_ros",
    "image_to_ros",
    "is_depth_format",
    "pointcloud2_records",
    "pointcloud2_to_ros",
    "pointcloud2_xyz",
    "stamp_ns",
    "transforms_from_ros",
    "transforms_to_ros",
    "valid_points",
]

#: sensor_msgs/PointField datatype -> little-endian numpy dtype.
POINTFIELD_DTYPES: Final[dict[int, np.dtype[Any]]] = {
    1: np.dtype("<i1"),  # INT8
    2: np.dtype("<u1"),  # UINT8
    3: np.dtype("<i2"),  # INT16
    4: np.dtype("<u2"),  # UINT16
    5: np.dtype("<i4"),  # INT32
    6: np.dtype("<u4"),  # UINT32
    7: np.dtype("<f4"),  # FLOAT32
    8: np.dtype("<f8"),  # FLOAT64
}
_DATATYPE_OF: Final = {dt: code for code, dt in POINTFIELD_DTYPES.items()}

#: Image encodings read as colour (travmap Image) and as depth (DepthImage).
COLOR_ENCODINGS: Final = frozenset({"rgb8", "bgr8", "mono8", "rgba8", "bgra8"})
DEPTH_ENCODINGS: Final = frozenset({"16UC1", "mono16", "32FC1"})
_DEPTH_MM_SCALE: Final = 0.001  # 16UC1 depth is millimetres by REP 118


# --- header ------------------------------------------------------------------------


def _byte_view(data: Any) -> npt.NDArray[np.uint8]:
    """A message's ``data`` as a flat uint8 array: a view where it is one already, or
    of bytes / memoryview; a list of ints (hand-built messages) is copied once."""
    if isinstance(data, np.ndarray) and data.dtype == np.uint8:
        return data.reshape(-1)
    if isinstance(data, bytes | bytearray | memoryview):
        return np.frombuffer(data, dtype=np.uint8)
    try:
        return np.asarray(data, dtype=np.uint8).reshape(-1)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ConversionError(f"data is not a byte array ({type(data).__name__}): {exc}") from None


def stamp_ns(msg: Any) -> int:
    """``msg.header.stamp`` (or ``msg.stamp``) as int64 nanoseconds since the epoch."""
    st = msg.header.stamp if hasattr(msg, "header") else msg.stamp
    sec = int(getattr(st, "sec", getattr(st, "secs", 0)))
    nsec = int(getattr(st, "nanosec", getattr(st, "nsecs", 0)))
    if sec < 0 or not 0 <= nsec < 1_000_000_000:
        msg_ = f"header stamp {sec} s {nsec} ns is not a valid time"
        raise ConversionError(msg_)
    return sec * 1_000_000_000 + nsec


def frame_id(name: str) -> str:
    """A frame id without ROS 1's leading ``/``."""
    return name.lstrip("/")


def _header_frame(msg: Any, what: str) -> str:
    frame = frame_id(str(msg.header.frame_id))
    if not frame:
        msg_ = f"{what}: header.frame_id is empty"
        raise ConversionError(msg_)
    return frame


# --- sensor_msgs/PointCloud2 ---------------------------------------------------------


def _record_dtype(msg: Any) -> np.dtype[Any]:
    """The structured dtype of one point: every field at its offset, ``point_step`` wide."""
    names: list[str] = []
    formats: list[Any] = []
    offsets: list[int] = []
    step = int(msg.point_step)
    for f in msg.fields:
        dt = POINTFIELD_DTYPES.get(int(f.datatype))
        if dt is None:
            msg_ = f"PointCloud2 field {f.name!r}: unknown datatype {f.datatype}"
            raise ConversionError(msg_)
        count = max(1, int(f.count))
        end = int(f.offset) + dt.itemsize * count
        if int(f.offset) < 0 or end > step:
            msg_ = (
                f"PointCloud2 field {f.name!r}: bytes {f.offset}..{end} do not fit in "
                f"point_step {step}"
            )
            raise ConversionError(msg_)
        if f.name in names:
            continue  # a duplicated field name: the first one wins
        names.append(str(f.name))
        formats.append(dt if count == 1 else (dt, (count,)))
        offsets.append(int(f.offset))
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})


def pointcloud2_records(msg: Any) -> npt.NDArray[np.void]:
    """The points of a PointCloud2 as a structured (height, width) array over ``data``, no copy.

    Raises ConversionError for big-endian data, unknown field types, fields
    outside ``point_step``, or a ``data`` shorter than the header says.
    """
    if bool(msg.is_bigendian):
        msg_ = "PointCloud2 is big-endian (is_bigendian=true): only little-endian is supported"
        raise ConversionError(msg_)
    h, w = int(msg.height), int(msg.width)
    step, row = int(msg.point_step), int(msg.row_step)
    if step <= 0:
        msg_ = f"PointCloud2 point_step must be > 0, got {step}"
        raise ConversionError(msg_)
    if h > 0 and w > 0 and row < w * step:
        msg_ = f"PointCloud2 row_step {row} < width {w} x point_step {step}"
        raise ConversionError(msg_)
    dt = _record_dtype(msg)
    data = _byte_view(msg.data)
    need = (h - 1) * row + w * step if h and w else 0
    if data.size < need:
        msg_ = (
            f"PointCloud2 data has {data.size} bytes, the header needs {need} "
            f"({h} x {w} points of {step} bytes, rows {row} apart)"
        )
        raise ConversionError(msg_)
    if h == 0 or w == 0:
        return np.zeros((0, 0), dtype=dt)
    # A view: the buffer is the message's (read-only where rosbags made it so).
    return np.ndarray((h, w), dtype=dt, buffer=data, offset=0, strides=(row, step))


def _xyz_fields(
    rec: npt.NDArray[np.void],
) -> tuple[npt.NDArray[Any], npt.NDArray[Any], npt.NDArray[Any]]:
    """The x, y, z field views of structured points, checked: all float32 or all float64."""
    names = rec.dtype.names or ()
    missing = [c for c in ("x", "y", "z") if c not in names]
    if missing:
        msg_ = f"PointCloud2 has no field {', '.join(missing)} (fields: {', '.join(names)})"
        raise ConversionError(msg_)
    dts = [rec.dtype.fields[c][0] for c in ("x", "y", "z")]  # type: ignore[index]
    if len(set(dts)) != 1 or dts[0] not in (np.dtype("<f4"), np.dtype("<f8")):
        msg_ = (
            f"PointCloud2 x, y, z must all be float32 or all float64, "
            f"got {dts[0]}, {dts[1]}, {dts[2]}"
        )
        raise ConversionError(msg_)
    return rec["x"], rec["y"], rec["z"]


def pointcloud2_xyz(msg: Any) -> npt.NDArray[np.floating[Any]]:
    """``x, y, z`` of every point as (N, 3) float32 or float64, N = height x width.

    A strided view of ``data`` when x, y, z are three equal floats side by side
    (the common layouts: offsets 0/4/8 float32, 0/8/16 float64) and rows are not
    padded; otherwise a copy. Metres, in ``header.frame_id``.
    """
    rec = pointcloud2_records(msg)
    x, y, z = _xyz_fields(rec)
    fx, fy, fz = (rec.dtype.fields[c] for c in ("x", "y", "z"))  # type: ignore[index]
    dt: np.dtype[Any] = fx[0]
    n = rec.size
    dense = rec.ndim < 2 or rec.shape[0] <= 1 or rec.strides[0] == rec.shape[1] * rec.strides[1]
    side_by_side = fy[1] == fx[1] + dt.itemsize and fz[1] == fx[1] + 2 * dt.itemsize
    if n and dense and side_by_side:
        base = rec.reshape(-1)
        return np.ndarray(
            (n, 3), dtype=dt, buffer=base, offset=fx[1], strides=(base.strides[0], dt.itemsize)
        )
    out = np.empty((n, 3), dtype=dt)
    out[:, 0], out[:, 1], out[:, 2] = x.reshape(-1), y.reshape(-1), z.reshape(-1)
    return out


def valid_points(xyz: npt.NDArray[np.floating[Any]]) -> npt.NDArray[np.bool_]:
    """(N,) True where a point is a return: finite and not exactly (0, 0, 0).

    Ouster's ROS driver marks "no return" as NaN in some versions and as the
    origin in others; both are dropped.
    """
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    finite = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
    origin = (x == 0) & (y == 0) & (z == 0)
    out: npt.NDArray[np.bool_] = finite & ~origin
    return out


@dataclass(frozen=True, slots=True)
class CloudConversion:
    """A converted scan: the cloud (returns only), how many points were not returns,
    how many returns the range gate dropped, and the points in the message."""

    cloud: PointCloud
    no_return: int
    total: int
    out_of_range: int = 0


def cloud_from_ros(
    msg: Any,
    *,
    fields: Sequence[str] = (),
    range_m: tuple[float, float] | None = None,
) -> CloudConversion:
    """A PointCloud2 as a travmap :class:`PointCloud` of its returns (float32, sensor frame).

    fields: extra per-point fields to carry (e.g. ``("intensity", "ring")``);
    absent ones are skipped, multi-count ones are refused.
    range_m: ``(min, max)`` metres from the sensor: drop returns outside (the
    map's own range gate, applied early; not with ``fields``).
    """
    from service.ros2.kernels import compact_returns

    frame = _header_frame(msg, "PointCloud2")
    stamp = stamp_ns(msg)
    rec = pointcloud2_records(msg)
    x, y, z = _xyz_fields(rec)
    total = int(rec.size)
    extra: dict[str, npt.NDArray[np.generic]] = {}
    out_of_range = 0
    if not fields:
        # One pass over the buffer (numba): the common case, and the fast one.
        lo, hi = range_m if range_m is not None else (0.0, math.inf)
        pts32, returns = compact_returns(x, y, z, min_range=lo, max_range=hi)
        dropped = total - returns
        out_of_range = returns - int(pts32.shape[0])
    else:
        if range_m is not None:
            msg_ = "cloud_from_ros: range_m and fields cannot be combined"
            raise ValueError(msg_)
        xyz = pointcloud2_xyz(msg)
        keep = valid_points(xyz)
        dropped = total - int(np.count_nonzero(keep))
        pts32 = np.ascontiguousarray(xyz[keep] if dropped else xyz, dtype=np.float32)
        flat = rec.reshape(-1)
        names = rec.dtype.names or ()
        for name in fields:
            if name not in names or name in ("x", "y", "z"):
                continue
            col = flat[name]
            if col.ndim != 1:
                msg_ = f"PointCloud2 field {name!r} has count > 1: not carried"
                raise ConversionError(msg_)
            extra[name] = np.ascontiguousarray(col[keep] if dropped else col)
    try:
        cloud = PointCloud(stamp_ns=stamp, frame=frame, xyz=pts32, fields=extra)
    except (TypeError, ValueError) as exc:
        raise ConversionError(f"PointCloud2: {exc}") from None
    return CloudConversion(cloud=cloud, no_return=dropped, total=total, out_of_range=out_of_range)


def pointcloud2_to_ros(
    typestore: Any,
    records: npt.NDArray[np.void],
    *,
    stamp_ns: int,
    frame: str,
    is_dense: bool | None = None,
) -> Any:
    """A ``sensor_msgs/msg/PointCloud2`` of ``typestore`` from structured points.

    records: (H, W) or (N,) structured array whose fields are little-endian
    numbers (the layout, offsets and ``itemsize`` become the message's fields
    and ``point_step``); its bytes become ``data``.
    """
    t = typestore.types
    pf_cls = t["sensor_msgs/msg/PointField"]
    rec = np.ascontiguousarray(records)
    h, w = (1, rec.shape[0]) if rec.ndim == 1 else rec.shape
    fields = []
    for name in rec.dtype.names or ():
        dt, off = rec.dtype.fields[name][:2]  # type: ignore[index]
        base, count = (dt.base, int(np.prod(dt.shape))) if dt.shape else (dt, 1)
        code = _DATATYPE_OF.get(base.newbyteorder("<"))
        if code is None or base.byteorder == ">":
            msg_ = f"field {name!r}: {dt} has no little-endian PointField datatype"
            raise ConversionError(msg_)
        fields.append(pf_cls(name=name, offset=int(off), datatype=code, count=count))
    if is_dense is None:
        is_dense = bool(np.isfinite(rec["x"]).all()) if "x" in (rec.dtype.names or ()) else True
    return t["sensor_msgs/msg/PointCloud2"](
        header=_ros_header(typestore, stamp_ns, frame), height=h, width=w, fields=fields,
        is_bigendian=False, point_step=rec.dtype.itemsize, row_step=rec.dtype.itemsize * w,
        data=rec.reshape(-1).view(np.uint8), is_dense=is_dense,
    )  # fmt: skip


# --- sensor_msgs/Image and CompressedImage -------------------------------------------

_PIXEL: Final[dict[str, tuple[np.dtype[Any], int]]] = {
    "rgb8": (np.dtype(np.uint8), 3),
    "bgr8": (np.dtype(np.uint8), 3),
    "rgba8": (np.dtype(np.uint8), 4),
    "bgra8": (np.dtype(np.uint8), 4),
    "mono8": (np.dtype(np.uint8), 1),
    "16UC1": (np.dtype("<u2"), 1),
    "mono16": (np.dtype("<u2"), 1),
    "32FC1": (np.dtype("<f4"), 1),
}


def _pixels(msg: Any) -> npt.NDArray[Any]:
    """An (H, W[, C]) view of an Image's data, honouring ``step`` (row padding)."""
    enc = str(msg.encoding)
    spec = _PIXEL.get(enc)
    if spec is None:
        msg_ = f"Image encoding {enc!r} is not supported (supported: {', '.join(_PIXEL)})"
        raise ConversionError(msg_)
    dt, c = spec
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        msg_ = f"Image {enc} is empty ({w} x {h})"
        raise ConversionError(msg_)
    if bool(msg.is_bigendian) and dt.itemsize > 1:
        msg_ = f"Image {enc} is big-endian (is_bigendian=1): only little-endian is supported"
        raise ConversionError(msg_)
    px = dt.itemsize * c
    if step < w * px:
        msg_ = f"Image {enc} {w} x {h}: step {step} < width x {px} bytes per pixel"
        raise ConversionError(msg_)
    data = _byte_view(msg.data)
    need = (h - 1) * step + w * px
    if data.size < need:
        msg_ = f"Image {enc} {w} x {h}: data has {data.size} bytes, needs {need}"
        raise ConversionError(msg_)
    if (step % dt.itemsize) != 0:
        data = data.copy()  # unaligned rows for a multi-byte type: one copy
    shape = (h, w, c) if c > 1 else (h, w)
    strides = (step, px, dt.itemsize) if c > 1 else (step, px)
    return np.ndarray(shape, dtype=dt, buffer=data, offset=0, strides=strides)


def image_from_ros(msg: Any, *, seq: int = 0) -> Image | DepthImage:
    """A ``sensor_msgs/Image`` as a colour :class:`Image` or a :class:`DepthImage`.

    rgb8, bgr8, mono8 -> Image (a view); rgba8/bgra8 -> rgb8/bgr8 without alpha
    (a view); 16UC1/mono16 -> DepthImage, millimetres (``scale = 0.001``, 0 = no
    return); 32FC1 -> DepthImage, metres. Frames: the header's (optical frame).
    """
    frame = _header_frame(msg, "Image")
    stamp = stamp_ns(msg)
    arr = _pixels(msg)
    enc = str(msg.encoding)
    try:
        if enc in ("16UC1", "mono16"):
            return DepthImage(
                stamp_ns=stamp, frame=frame, data=arr.astype(np.uint16, copy=False),
                scale=_DEPTH_MM_SCALE, seq=seq,
            )  # fmt: skip
        if enc == "32FC1":
            return DepthImage(
                stamp_ns=stamp, frame=frame, data=arr.astype(np.float32, copy=False), seq=seq
            )
        if enc in ("rgba8", "bgra8"):
            three: Any = enc[:3] + "8"  # rgba8 -> rgb8, bgra8 -> bgr8
            return Image(stamp_ns=stamp, frame=frame, encoding=three, data=arr[..., :3], seq=seq)
        return Image(stamp_ns=stamp, frame=frame, encoding=enc, data=arr, seq=seq)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ConversionError(f"Image {enc}: {exc}") from None


def is_depth_format(fmt: str) -> bool:
    """True for a CompressedImage ``format`` holding depth (image_transport's compressedDepth)."""
    return "compresseddepth" in fmt.lower()


def compressed_image_from_ros(msg: Any, *, seq: int = 0) -> Image | DepthImage:
    """A ``sensor_msgs/CompressedImage`` (JPEG or PNG; or compressedDepth PNG) decoded.

    Colour decodes to ``bgr8`` (OpenCV's order; mono stays ``mono8``). A
    compressedDepth message (format ``"16UC1; compressedDepth png"``) becomes a
    uint16 millimetre DepthImage; its 12-byte header is skipped.
    """
    import cv2

    frame = _header_frame(msg, "CompressedImage")
    stamp = stamp_ns(msg)
    fmt = str(msg.format)
    data = _byte_view(msg.data)
    depth = is_depth_format(fmt)
    if depth:
        if not fmt.lower().startswith(("16uc1", "mono16")):
            msg_ = f"CompressedImage {fmt!r}: only 16UC1 compressedDepth is supported"
            raise ConversionError(msg_)
        data = data[12:]  # compressedDepth's ConfigHeader (format, depthQuantA, depthQuantB)
    if data.size == 0:
        msg_ = f"CompressedImage {fmt!r} has no data"
        raise ConversionError(msg_)
    img: Any = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        msg_ = f"CompressedImage {fmt!r}: {data.size} bytes are not a readable JPEG/PNG"
        raise ConversionError(msg_)
    try:
        if depth:
            if img.dtype != np.uint16 or img.ndim != 2:
                msg_ = f"CompressedImage {fmt!r}: decoded {img.dtype} {img.shape}, not 16-bit mono"
                raise ConversionError(msg_)
            return DepthImage(stamp_ns=stamp, frame=frame, data=img, scale=_DEPTH_MM_SCALE, seq=seq)
        if img.dtype != np.uint8:
            img = (img >> 8).astype(np.uint8)  # a 16-bit PNG: keep the high byte
        if img.ndim == 2:
            return Image(stamp_ns=stamp, frame=frame, encoding="mono8", data=img, seq=seq)
        if img.shape[2] == 4:
            img = img[..., :3]
        return Image(stamp_ns=stamp, frame=frame, encoding="bgr8", data=img, seq=seq)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ConversionError):
            raise
        raise ConversionError(f"CompressedImage {fmt!r}: {exc}") from None


def image_to_ros(typestore: Any, image: Image | DepthImage) -> Any:
    """A ``sensor_msgs/msg/Image`` of ``typestore`` from a travmap image (a view of its data).

    Colour keeps its encoding; uint16 depth with ``scale = 0.001`` becomes
    16UC1 (other scales are converted to float32 metres); float32 depth 32FC1.
    """
    data: npt.NDArray[Any]
    if isinstance(image, Image):
        data, enc = image.data, str(image.encoding)
    elif image.data.dtype == np.uint16 and image.scale == _DEPTH_MM_SCALE:
        data, enc = image.data, "16UC1"
    else:
        data, enc = np.nan_to_num(image.metres(), nan=0.0), "32FC1"
    raw = np.ascontiguousarray(data)
    h, w = raw.shape[:2]
    return typestore.types["sensor_msgs/msg/Image"](
        header=_ros_header(typestore, image.stamp_ns, image.frame), height=h, width=w,
        encoding=enc, is_bigendian=0, step=raw.nbytes // h, data=raw.reshape(-1).view(np.uint8),
    )  # fmt: skip


# --- sensor_msgs/CameraInfo ------------------------------------------------------------


def _field(msg: Any, lower: str) -> Any:
    # ROS 2 spells k, d; ROS 1 K, D.
    return getattr(msg, lower) if hasattr(msg, lower) else getattr(msg, lower.upper())


def camera_info_from_ros(msg: Any) -> CameraInfo:
    """A ``sensor_msgs/CameraInfo`` as travmap's pinhole :class:`CameraInfo`.

    ``plumb_bob`` keeps its 5 coefficients; ``rational_polynomial`` keeps its
    first 5 (k1, k2, p1, p2, k3, the same terms); all-zero or absent
    coefficients become ``none``. Other models are refused.
    """
    frame = _header_frame(msg, "CameraInfo")
    K = np.asarray(_field(msg, "k"), dtype=np.float64)
    D = np.asarray(_field(msg, "d"), dtype=np.float64).reshape(-1)
    if K.size != 9:
        msg_ = f"CameraInfo K must have 9 values, got {K.size}"
        raise ConversionError(msg_)
    model = str(msg.distortion_model)
    if D.size == 0 or not np.any(D):
        dist, coeffs = "none", np.zeros(0)
    elif model in ("plumb_bob", "rational_polynomial") and D.size >= 5:
        dist, coeffs = "plumb_bob", np.ascontiguousarray(D[:5])
    else:
        msg_ = f"CameraInfo distortion model {model!r} with {D.size} coefficients is not supported"
        raise ConversionError(msg_)
    try:
        return CameraInfo(
            stamp_ns=stamp_ns(msg), frame=frame, width=int(msg.width), height=int(msg.height),
            K=K.reshape(3, 3).copy(), distortion_model=dist, D=coeffs,  # type: ignore[arg-type]
        )  # fmt: skip
    except (TypeError, ValueError) as exc:
        raise ConversionError(f"CameraInfo: {exc}") from None


def camera_info_to_ros(typestore: Any, info: CameraInfo) -> Any:
    """A ROS 2 ``sensor_msgs/msg/CameraInfo`` of ``typestore`` (P = [K | 0], R = I)."""
    t = typestore.types
    K = info.K
    P = np.zeros((3, 4))
    P[:, :3] = K
    D = np.asarray(info.D if info.D.size else np.zeros(5), np.float64)
    cls = t["sensor_msgs/msg/CameraInfo"]
    # ROS 1 spells the matrices in capitals.
    upper = "K" in getattr(cls, "__dataclass_fields__", {})
    mats = dict(
        zip("dkrp", (D, K.reshape(-1).copy(), np.eye(3).reshape(-1), P.reshape(-1)), strict=True)
    )
    return cls(
        header=_ros_header(typestore, info.stamp_ns, info.frame), height=info.height,
        width=info.width, distortion_model="plumb_bob",
        **{(k.upper() if upper else k): v for k, v in mats.items()},
        binning_x=0, binning_y=0,
        roi=t["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        ),
    )  # fmt: skip


# --- tf2_msgs/TFMessage ------------------------------------------------------------------


def transforms_from_ros(msg: Any) -> list[Transform]:
    """Every ``TransformStamped`` of a ``tf2_msgs/TFMessage`` as a travmap :class:`Transform`.

    A transform that is not a rigid motion (zero quaternion, NaN) raises.
    """
    out: list[Transform] = []
    for ts in msg.transforms:
        tr, q = ts.transform.translation, ts.transform.rotation
        parent, child = frame_id(str(ts.header.frame_id)), frame_id(str(ts.child_frame_id))
        if not parent or not child:
            msg_ = f"TFMessage: empty frame id ({parent!r} -> {child!r})"
            raise ConversionError(msg_)
        try:
            out.append(
                Transform.from_translation_quaternion(
                    stamp_ns=stamp_ns(ts), parent=parent, child=child,
                    translation=(float(tr.x), float(tr.y), float(tr.z)),
                    quaternion_xyzw=(float(q.x), float(q.y), float(q.z), float(q.w)),
                )
            )  # fmt: skip
        except (TypeError, ValueError) as exc:
            if isinstance(exc, ConversionError):
                raise
            raise ConversionError(f"TFMessage {parent} -> {child}: {exc}") from None
    return out


def add_tf_message(poses: PoseBuffer, msg: Any, *, static: bool) -> list[Transform]:
    """Put every transform of a TFMessage into ``poses`` (``/tf_static``: ``static=True``).

    Returns the transforms added, so callers can note the frames seen.
    """
    tfs = transforms_from_ros(msg)
    for t in tfs:
        try:
            poses.add(t.parent, t.child, t.stamp_ns, t.matrix, static=static)
        except ValueError as exc:
            raise ConversionError(f"TFMessage {t.parent} -> {t.child}: {exc}") from None
    return tfs


def transforms_to_ros(typestore: Any, transforms: Iterable[Transform]) -> Any:
    """A ``tf2_msgs/msg/TFMessage`` of ``typestore`` holding ``transforms``."""
    t = typestore.types
    items = []
    for tf in transforms:
        x, y, z = (float(v) for v in tf.translation)
        qx, qy, qz, qw = (float(v) for v in tf.quaternion_xyzw)
        items.append(
            t["geometry_msgs/msg/TransformStamped"](
                header=_ros_header(typestore, tf.stamp_ns, tf.parent), child_frame_id=tf.child,
                transform=t["geometry_msgs/msg/Transform"](
                    translation=t["geometry_msgs/msg/Vector3"](x=x, y=y, z=z),
                    rotation=t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
                ),
            )
        )  # fmt: skip
    return t["tf2_msgs/msg/TFMessage"](transforms=items)


def _ros_header(typestore: Any, stamp: int, frame: str) -> Any:
    t = typestore.types
    sec, nsec = divmod(int(stamp), 1_000_000_000)
    time_cls = t["builtin_interfaces/msg/Time"]
    header_cls = t["std_msgs/msg/Header"]
    fields = getattr(header_cls, "__dataclass_fields__", {})
    if "seq" in fields:  # ROS 1 headers carry a sequence number
        return header_cls(seq=0, stamp=time_cls(sec=sec, nanosec=nsec), frame_id=frame)
    return header_cls(stamp=time_cls(sec=sec, nanosec=nsec), frame_id=frame)


# --- one entry point ---------------------------------------------------------------------

#: ROS message types :func:`from_ros` converts.
CONVERTIBLE: Final = frozenset({
    "sensor_msgs/msg/PointCloud2", "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage",
    "sensor_msgs/msg/CameraInfo", "tf2_msgs/msg/TFMessage",
})  # fmt: skip


def from_ros(
    msg: Any, msgtype: str
) -> list[PointCloud] | list[Image | DepthImage] | list[CameraInfo] | list[Transform]:
    """Any convertible ROS message (by its type name) as travmap messages.

    For a bag reader or a live subscriber that only knows the type name:
    PointCloud2 -> [PointCloud] (returns only), Image / CompressedImage ->
    [Image or DepthImage], CameraInfo -> [CameraInfo], TFMessage -> one
    Transform per entry. Another type raises ConversionError.
    """
    if msgtype == "sensor_msgs/msg/PointCloud2":
        return [cloud_from_ros(msg).cloud]
    if msgtype == "sensor_msgs/msg/Image":
        return [image_from_ros(msg)]
    if msgtype == "sensor_msgs/msg/CompressedImage":
        return [compressed_image_from_ros(msg)]
    if msgtype == "sensor_msgs/msg/CameraInfo":
        return [camera_info_from_ros(msg)]
    if msgtype == "tf2_msgs/msg/TFMessage":
        return transforms_from_ros(msg)
    msg_ = f"no conversion for {msgtype} (convertible: {', '.join(sorted(CONVERTIBLE))})"
    raise ConversionError(msg_)
