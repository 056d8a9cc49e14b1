"""The messages travmap puts on the bus: frozen, validated value objects.

Every message class carries ``SCHEMA`` (its name on the wire, ``"travmap/<Name>"``)
and ``VERSION`` (the newest wire version this build writes and reads). Encoding
and decoding live in :mod:`schemas.codec`; this module only holds the values and
checks them at construction, so a message that exists is a message that can be
sent. Bad input raises ``TypeError`` (wrong Python type) or ``ValueError``
(wrong dtype, shape or value), naming the field (``"PointCloud.xyz: ..."``).

Arrays are not copied: a message decoded off the wire holds read-only views of
the received buffer, and a message built locally holds the caller's arrays.
Classes that hold arrays compare by identity (``eq=False``), because
element-wise ``==`` has no single truth value.

Units and frames follow docs/DESIGN.md: metres, radians, ``stamp_ns`` int64
nanoseconds since the Unix epoch, poses as 4x4 float64 ``T_parent_child``
mapping points in ``child`` to ``parent``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import ClassVar, Final, Literal

import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec

__all__ = [
    "LAYER_KINDS",
    "MESSAGE_TYPES",
    "WIRE_DTYPES",
    "CameraInfo",
    "CellExplanationMsg",
    "CellQuery",
    "DepthImage",
    "GridMap",
    "GridWindow",
    "Health",
    "Image",
    "MaterialEstimate",
    "MaterialInfo",
    "Message",
    "PointCloud",
    "RecognizeRequest",
    "RecognizeResult",
    "SegmentationRequest",
    "SegmentationResult",
    "Transform",
    "Twist",
]

_INT64_MAX: Final = 2**63 - 1

#: dtypes an array may have on the wire (always little-endian there).
WIRE_DTYPES: Final[frozenset[np.dtype[np.generic]]] = frozenset(
    np.dtype(t)
    for t in (
        np.bool_,
        np.int8,
        np.int16,
        np.int32,
        np.int64,
        np.uint8,
        np.uint16,
        np.uint32,
        np.uint64,
        np.float16,
        np.float32,
        np.float64,
    )
)

_F32: Final = np.dtype(np.float32)
_F64: Final = np.dtype(np.float64)
_U8: Final = np.dtype(np.uint8)
_U16: Final = np.dtype(np.uint16)
_BOOL: Final = np.dtype(np.bool_)

#: GridMap layer kinds and the dtypes each may use.
LAYER_KINDS: Final[Mapping[str, tuple[np.dtype[np.generic], ...]]] = {
    # nav_msgs/OccupancyGrid convention: -1 unknown, 0 free .. 100 lethal
    # (workers.grid.UNKNOWN / LETHAL; schemas may not import workers).
    "occupancy": (np.dtype(np.int8),),
    "angle_rad": (_F32, _F64),
    "friction_mu": (_F32, _F64),
    "confidence": (_F32, _F64),
    "mask": (_BOOL,),
    "meters": (_F32, _F64),
    "seconds": (_F64,),
    # integer ids, e.g. the friction cache's material id (-1 none)
    "label": (np.dtype(np.int16), np.dtype(np.int32)),
    # unitless value without a dedicated kind (e.g. O_trav in [0, 100])
    "scalar": (_F32, _F64),
}
_OCCUPANCY_MIN: Final = -1
_OCCUPANCY_MAX: Final = 100

ImageEncoding = Literal["rgb8", "bgr8", "mono8"]
_IMAGE_CHANNELS: Final[Mapping[str, int]] = {"rgb8": 3, "bgr8": 3, "mono8": 1}
DistortionModel = Literal["plumb_bob", "none"]
_DISTORTION_COEFFS: Final[Mapping[str, int]] = {"plumb_bob": 5, "none": 0}
HealthStatus = Literal["ok", "degraded", "error"]
_HEALTH_STATUSES: Final = ("ok", "degraded", "error")


# --- validation helpers (shared by every message) ---------------------------------


def _array(
    where: str,
    value: object,
    dtypes: tuple[np.dtype[np.generic], ...] | frozenset[np.dtype[np.generic]],
    shape: tuple[int | None, ...],
) -> npt.NDArray[np.generic]:
    """Check that ``value`` is an ndarray of one of ``dtypes`` and ``shape`` (None = any)."""
    if not isinstance(value, np.ndarray):
        msg = f"{where}: expected a numpy array, got {type(value).__name__}"
        raise TypeError(msg)
    if value.dtype not in dtypes:
        names = ", ".join(sorted(str(d) for d in dtypes))
        msg = f"{where}: dtype must be one of [{names}], got {value.dtype}"
        raise ValueError(msg)
    if value.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(value.shape, shape, strict=True)
    ):
        pattern = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        msg = f"{where}: shape must be {pattern}, got {value.shape}"
        raise ValueError(msg)
    return value


def _str(where: str, value: object, *, allow_empty: bool = False) -> str:
    if not isinstance(value, str):
        msg = f"{where}: expected a str, got {type(value).__name__}"
        raise TypeError(msg)
    if not allow_empty and not value:
        msg = f"{where}: must not be empty"
        raise ValueError(msg)
    return value


def _int(where: str, value: object, *, lo: int = 0, hi: int = _INT64_MAX) -> int:
    # bool is an int subclass; True is never a meaningful stamp or count.
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        msg = f"{where}: expected an int, got {type(value).__name__}"
        raise TypeError(msg)
    if not lo <= int(value) <= hi:
        msg = f"{where}: must be in [{lo}, {hi}], got {value}"
        raise ValueError(msg)
    return int(value)


def _float(where: str, value: object, *, lo: float = -math.inf, hi: float = math.inf) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        msg = f"{where}: expected a number, got {type(value).__name__}"
        raise TypeError(msg)
    try:
        f = float(value)
    except OverflowError:  # an int beyond float range
        f = math.inf
    if not (math.isfinite(f) and lo <= f <= hi):
        msg = f"{where}: must be finite and in [{lo}, {hi}], got {value!r}"
        raise ValueError(msg)
    return f


def _str_tuple(where: str, value: object) -> tuple[str, ...]:
    if isinstance(value, str) or not isinstance(value, tuple | list):
        msg = f"{where}: expected a tuple of str, got {type(value).__name__}"
        raise TypeError(msg)
    return tuple(_str(f"{where}[{k}]", v) for k, v in enumerate(value))


def _freeze(obj: object, name: str, value: object) -> None:
    # Frozen dataclasses may only normalise fields (list -> tuple) this way.
    object.__setattr__(obj, name, value)


# --- sensors ----------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True, eq=False)
class PointCloud:
    """A LiDAR scan.

    xyz: (N, 3) float32, metres, in ``frame`` (usually the sensor frame).
    fields: optional per-point extras, each (N,) of a wire dtype
    (``intensity`` float32, ``ring`` uint16, ``label`` int16, ...).
    """

    SCHEMA: ClassVar[str] = "travmap/PointCloud"
    VERSION: ClassVar[int] = 1

    stamp_ns: int
    frame: str
    xyz: npt.NDArray[np.float32]
    fields: dict[str, npt.NDArray[np.generic]]

    def __post_init__(self) -> None:
        _freeze(self, "stamp_ns", _int("PointCloud.stamp_ns", self.stamp_ns))
        _str("PointCloud.frame", self.frame)
        _array("PointCloud.xyz", self.xyz, (_F32,), (None, 3))
        if not isinstance(self.fields, dict):
            msg = f"PointCloud.fields: expected a dict, got {type(self.fields).__name__}"
            raise TypeError(msg)
        n = self.xyz.shape[0]
        for name, arr in self.fields.items():
            _str("PointCloud.fields key", name)
            _array(f"PointCloud.fields[{name!r}]", arr, WIRE_DTYPES, (n,))

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


@dataclass(frozen=True, kw_only=True, slots=True, eq=False)
class Image:
    """A colour or mono camera frame.

    data: uint8, (H, W, 3) for ``rgb8`` / ``bgr8``, (H, W) for ``mono8``.
    seq: the publisher's frame counter (gaps mean dropped frames).
    """

    SCHEMA: ClassVar[str] = "travmap/Image"
    VERSION: ClassVar[int] = 1

    stamp_ns: int
    frame: str
    encoding: ImageEncoding
    data: npt.NDArray[np.uint8]
    seq: int = 0

    def __post_init__(self) -> None:
        _freeze(self, "stamp_ns", _int("Image.stamp_ns", self.stamp_ns))
        _str("Image.frame", self.frame)
        channels = _IMAGE_CHANNELS.get(self.encoding)
        if channels is None:
            msg = f"Image.encoding: must be one of {sorted(_IMAGE_CHANNELS)}, got {self.encoding!r}"
            raise ValueError(msg)
        shape: tuple[int | None, ...] = (None, None) if channels == 1 else (None, None, channels)
        _array(f"Image.data ({self.encoding})", self.data, (_U8,), shape)
        _freeze(self, "seq", _int("Image.seq", self.seq))

    @property
    def height(self) -> int:
        return int(self.data.shape[0])

    @property
    def width(self) -> int:
        return int(self.data.shape[1])


@dataclass(frozen=True, kw_only=True, slots=True, eq=False)
class DepthImage:
    """A depth frame, registered to its camera's optical frame.

    data: (H, W), either float32 metres (``scale`` must be None) or uint16
    sensor units with ``scale`` metres per unit (e.g. 0.001 for RealSense).
    uint16 0 means "no return".
    """

    SCHEMA: ClassVar[str] = "travmap/DepthImage"
    VERSION: ClassVar[int] = 1

    stamp_ns: int
    frame: str
    data: npt.NDArray[np.float32] | npt.NDArray[np.uint16]
    scale: float | None = None
    seq: int = 0

    def __post_init__(self) -> None:
        _freeze(self, "stamp_ns", _int("DepthImage.stamp_ns", self.stamp_ns))
        _str("DepthImage.frame", self.frame)
        _array("DepthImage.data", self.data, (_F32, _U16), (None, None))
        if self.data.dtype == _U16:
            if self.scale is None:
                msg = "DepthImage.scale: required for uint16 data (metres per unit, e.g. 0.001)"
                raise ValueError(msg)
            scale = _float("DepthImage.scale", self.scale)
            if scale <= 0:
                msg = f"DepthImage.scale: must be > 0 metres per unit, got {self.scale!r}"
                raise ValueError(msg)
            _freeze(self, "scale", scale)
        elif self.scale is not None:
            msg = "DepthImage.scale: must be None for float32 data (already metres)"
            raise ValueError(msg)
        _freeze(self, "seq", _int("DepthImage.seq", self.seq))

    def metres(self) -> npt.NDArray[np.float32]:
        """Depth in metres, (H, W) float32.

        float32 data is returned as is (no copy); uint16 data is scaled and its
        0 ("no return") becomes NaN, the float convention for unknown.
        """
        if self.data.dtype == _F32:
            return self.data.astype(np.float32, copy=False)
        assert self.scale is not None  # checked at construction
        out = self.data.astype(np.float32) * np.float32(self.scale)
        out[self.data == 0] = np.nan
        return out


@dataclass(frozen=True, kw_only=True, slots=True, eq=False)
class CameraInfo:
    """Pinhole intrinsics of a camera (OpenCV optical frame: x right, y down, z forward).

    K: (3, 3) float64, pixels. D: (n,) float64 distortion coefficients,
    5 for ``plumb_bob`` (k1, k2, p1, p2, k3), 0 for ``none``.
    """

    SCHEMA: ClassVar[str] = "travmap/CameraInfo"
    VERSION: ClassVar[int] = 1

    stamp_ns: int
    frame: str
    width: int
    height: int
    K: npt.NDArray[np.float64]
    distortion_model: DistortionModel = "none"
    D: npt.NDArray[np.float64]

    def __post_init__(self) -> None:
        _freeze(self, "stamp_ns", _int("CameraInfo.stamp_ns", self.stamp_ns))
        _str("CameraInfo.frame", self.frame)
        _freeze(self, "width", _int("CameraInfo.width", self.width, lo=1))
        _freeze(self, "height", _int("CameraInfo.height", self.height, lo=1))
        _array("CameraInfo.K", self.K, (_F64,), (3, 3))
        if not np.isfinite(self.K).all() or self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            msg = f"CameraInfo.K: must be finite with fx, fy > 0, got {self.K.tolist()}"
            raise ValueError(msg)
        n = _DISTORTION_COEFFS.get(self.distortion_model)
        if n is None:
            msg = (
                f"CameraInfo.distortion_model: must be one of {sorted(_DISTORTION_COEFFS)}, "
                f"got {self.distortion_model!r}"
            )
            raise ValueError(msg)
        _array(f"CameraInfo.D ({self.distortion_model})", self.D, (_F64,), (n,))


@dataclass(frozen=True, kw_only=True, slots=True, eq=False)
class Transform:
    """A rigid pose ``T_parent_child``: maps points in ``child`` to ``parent``.

    matrix: (4, 4) float64 homogeneous, rotation orthonormal (det +1),
    translation in metres, last row ``[0, 0, 0, 1]``.
    """

    SCHEMA: ClassVar[str] = "travmap/Transform"
    VERSION: ClassVar[int] = 1

    stamp_ns: int
    parent: str
    child: str
    matrix: npt.NDArray[np.float64]

    #: how far R @ R.T may stray from I (float32-sourced poses are ~1e-7 off)
    _ORTHO_TOL: ClassVar[float] = 1e-5

    def __post_init__(self) -> None:
        _freeze(self, "stamp_ns", _int("Transform.stamp_ns", self.stamp_ns))
        _str("Transform.parent", self.parent)
        _str("Transform.child", self.child)
        _array("Transform.matrix", self.matrix, (_F64,), (4, 4))
        m = self.matrix
        if not np.isfinite(m).all() or not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
            msg = f"Transform.matrix: must be finite with last row [0, 0, 0, 1], got {m.tolist()}"
            raise ValueError(msg)
        r = m[:3, :3]
        # A rotation's entries lie in [-1, 1]; checking that first keeps a hostile
        # 1e300 from overflowing the product below.
        big = float(np.abs(r).max()) > 1.0 + self._ORTHO_TOL
        err = math.inf if big else float(np.abs(r @ r.T - np.eye(3)).max())
        if err > self._ORTHO_TOL or np.linalg.det(r) <= 0:
            msg = (
                f"Transform.matrix: rotation must be orthonormal with det +1 "
                f"(max |R R^T - I| = {err:.2e})"
            )
            raise ValueError(msg)

    @classmethod
    def from_translation_quaternion(
        cls,
        *,
        stamp_ns: int,
        parent: str,
        child: str,
        translation: tuple[float, float, float] | npt.ArrayLike,
        quaternion_xyzw: tuple[float, float, float, float] | npt.ArrayLike,
    ) -> Transform:
        """Build from a translation (metres) and a unit quaternion (x, y, z, w; normalised here)."""
        t = np.asarray(translation, dtype=np.float64)
        q = np.asarray(quaternion_xyzw, dtype=np.float64)
        if t.shape != (3,) or q.shape != (4,):
            msg = f"Transform: translation must be (3,), quaternion (4,); got {t.shape}, {q.shape}"
            raise ValueError(msg)
        norm = float(np.linalg.norm(q))
        if not math.isfinite(norm) or norm < 1e-12:
            msg = f"Transform.quaternion_xyzw: must be finite and non-zero, got {q.tolist()}"
            raise ValueError(msg)
        m = np.eye(4)
        m[:3, :3] = quaternion_to_matrix(q / norm)
        m[:3, 3] = t
        return cls(stamp_ns=stamp_ns, parent=parent, child=child, matrix=m)

    @property
    def translation(self) -> npt.NDArray[np.float64]:
        """(3,) float64, metres: the child origin in the parent frame."""
        return self.matrix[:3, 3].copy()

    @property
    def quaternion_xyzw(self) -> npt.NDArray[np.float64]:
        """(4,) float64 unit quaternion (x, y, z, w) with w >= 0."""
        return matrix_to_quaternion(self.matrix[:3, :3])


def quaternion_to_matrix(q_xyzw: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """(3, 3) rotation of a unit quaternion (x, y, z, w) (Hamilton convention, as ROS)."""
    x, y, z, w = (float(v) for v in q_xyzw)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(r: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Unit quaternion (x, y, z, w), w >= 0, of a (3, 3) rotation.

    Shepperd's method: divide by the largest of the four candidate terms, so
    the result stays accurate near 180-degree rotations where the trace is ~-1.
    """
    m = np.asarray(r, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = (m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s
    out = np.array(q, dtype=np.float64)
    out /= np.linalg.norm(out)
    return -out if out[3] < 0 else out


@dataclass(frozen=True, kw_only=True, slots=True, eq=False)
class Twist:
    """A velocity in ``frame`` (the robot's base): wheel odometry or a command.

    On ``sensors/odom`` it is the twist the wheel speeds imply (nav_msgs/Odometry's
    ``twist``, in its ``child_frame_id``); on ``sensors/cmd_vel`` the commanded
    velocity (geometry_msgs/Twist or TwistStamped). linear: (3,) float64, m/s;
    angular: (3,) float64, rad/s; x forward, y left, z up.
    """

    SCHEMA: ClassVar[str] = "travmap/Twist"
    VERSION: ClassVar[int] = 1

    stamp_ns: int
    frame: str
    linear: npt.NDArray[np.float64]
    angular: npt.NDArray[np.float64]

    def __post_init__(self) -> None:
        _freeze(self, "stamp_ns", _int("Twist.stamp_ns", self.stamp_ns))
        _str("Twist.frame", self.frame)
        for name in ("linear", "angular"):
            _array(f"Twist.{name}", getattr(self, name), (_F64,), (3,))
            if not np.isfinite(getattr(self, name)).all():
                msg = f"Twist.{name}: must be finite, got {getattr(self, name).tolist()}"
                raise ValueError(msg)


# --- the map ----------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True, eq=False)
class GridMap:
    """Named grid layers over one :class:`GridSpec`.

    layers: each (H, W) = ``spec.shape``, row i along +y, column j along +x.
    kinds: the kind of every layer (a key of :data:`LAYER_KINDS`), which fixes
    its dtype and units; ``occupancy`` layers hold -1 (unknown) or 0..100.
    window: optional ``(i0, i1, j0, j1)`` half-open cell rectangle that changed
    since the previous ``seq``; None means "treat everything as changed".
    """

    SCHEMA: ClassVar[str] = "travmap/GridMap"
    VERSION: ClassVar[int] = 1

    stamp_ns: int
    spec: GridSpec
    layers: dict[str, npt.NDArray[np.generic]]
    kinds: dict[str, str]
    seq: int = 0
    window: tuple[int, int, int, int] | None = None

    def __post_init__(self) -> None:
        _freeze(self, "stamp_ns", _int("GridMap.stamp_ns", self.stamp_ns))
        if not isinstance(self.spec, GridSpec):
            msg = f"GridMap.spec: expected a GridSpec, got {type(self.spec).__name__}"
            raise TypeError(msg)
        h, w = self.spec.shape
        _check_layers("GridMap", self.layers, self.kinds, (h, w))
        _freeze(self, "seq", _int("GridMap.seq", self.seq))
        if self.window is not None:
            if not isinstance(self.window, tuple | list) or len(self.window) != 4:
                msg = f"GridMap.window: expected (i0, i1, j0, j1), got {self.window!r}"
                raise ValueError(msg)
            i0, i1, j0, j1 = (_int("GridMap.window", v) for v in self.window)
            if not (0 <= i0 <= i1 <= h and 0 <= j0 <= j1 <= w):
                msg = (
                    f"GridMap.window: need 0 <= i0 <= i1 <= {h} and 0 <= j0 <= j1 <= {w}, "
                    f"got {self.window!r}"
                )
                raise ValueError(msg)
            _freeze(self, "window", (i0, i1, j0, j1))


@dataclass(frozen=True, kw_only=True, slots=True, eq=False)
class GridWindow:
    """The changed window of a :class:`GridMap` stream: its layers cropped to ``window``.

    A producer publishes the full grid at a low rate (and to every new
    subscriber) and, between full grids, one ``GridWindow`` per update, so an
    update costs bytes in proportion to the window, not the map.
    :func:`schemas.windows.apply_window` pastes it into the latest full grid.

    spec: the full grid's spec (a window only applies to a grid of that spec;
    when the map grows the producer sends a full grid first).
    window: ``(i0, i1, j0, j1)`` half-open cell rectangle of ``spec``.
    layers: each ``(i1 - i0, j1 - j0)``, cell (r, c) is cell (i0 + r, j0 + c)
    of the full grid; kinds as in :class:`GridMap`.
    seq: the producer's counter, shared with the full grids of the same
    stream (a window older than the grid it would apply to is stale).
    """

    SCHEMA: ClassVar[str] = "travmap/GridWindow"
    VERSION: ClassVar[int] = 1

    stamp_ns: int
    spec: GridSpec
    window: tuple[int, int, int, int]
    layers: dict[str, npt.NDArray[np.generic]]
    kinds: dict[str, str]
    seq: int = 0

    def __post_init__(self) -> None:
        _freeze(self, "stamp_ns", _int("GridWindow.stamp_ns", self.stamp_ns))
        if not isinstance(self.spec, GridSpec):
            msg = f"GridWindow.spec: expected a GridSpec, got {type(self.spec).__name__}"
            raise TypeError(msg)
        h, w = self.spec.shape
        if not isinstance(self.window, tuple | list) or len(self.window) != 4:
            msg = f"GridWindow.window: expected (i0, i1, j0, j1), got {self.window!r}"
            raise ValueError(msg)
        i0, i1, j0, j1 = (_int("GridWindow.window", v) for v in self.window)
        if not (0 <= i0 <= i1 <= h and 0 <= j0 <= j1 <= w):
            msg = (
                f"GridWindow.window: need 0 <= i0 <= i1 <= {h} and 0 <= j0 <= j1 <= {w}, "
                f"got {self.window!r}"
            )
            raise ValueError(msg)
        _freeze(self, "window", (i0, i1, j0, j1))
        _check_layers("GridWindow", self.layers, self.kinds, (i1 - i0, j1 - j0))
        _freeze(self, "seq", _int("GridWindow.seq", self.seq))

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, columns)`` of the window's layers."""
        i0, i1, j0, j1 = self.window
        return (i1 - i0, j1 - j0)


def _check_layers(where: str, layers: object, kinds: object, shape: tuple[int, int]) -> None:
    """Layers and kinds of a grid message: same names, known kinds, dtypes, ``shape``."""
    if not isinstance(layers, dict) or not isinstance(kinds, dict):
        msg = f"{where}.layers and {where}.kinds must be dicts"
        raise TypeError(msg)
    if set(layers) != set(kinds):
        msg = (
            f"{where}.kinds: must name the kind of every layer and nothing else; "
            f"layers {sorted(layers)}, kinds {sorted(kinds)}"
        )
        raise ValueError(msg)
    h, w = shape
    for name, arr in layers.items():
        _str(f"{where}.layers key", name)
        kind = kinds[name]
        dtypes = LAYER_KINDS.get(kind)
        if dtypes is None:
            msg = f"{where}.kinds[{name!r}]: must be one of {sorted(LAYER_KINDS)}, got {kind!r}"
            raise ValueError(msg)
        a = _array(f"{where}.layers[{name!r}] ({kind})", arr, dtypes, (h, w))
        if (
            kind == "occupancy"
            and a.size
            and (int(a.min()) < _OCCUPANCY_MIN or int(a.max()) > _OCCUPANCY_MAX)
        ):
            msg = (
                f"{where}.layers[{name!r}] (occupancy): values must be -1 or 0..100, "
                f"got range [{int(a.min())}, {int(a.max())}]"
            )
            raise ValueError(msg)


# --- perception -------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True)
class MaterialInfo:
    """One material the recogniser saw: friction coefficient ``mu`` (>= 0) and its confidence."""

    name: str
    mu: float
    confidence: float | None = None

    def __post_init__(self) -> None:
        _str("MaterialInfo.name", self.name)
        _freeze(self, "mu", _float("MaterialInfo.mu", self.mu, lo=0.0))
        if self.confidence is not None:
            conf = _float("MaterialInfo.confidence", self.confidence, lo=0.0, hi=1.0)
            _freeze(self, "confidence", conf)


@dataclass(frozen=True, kw_only=True, slots=True)
class MaterialEstimate:
    """The materials a recogniser (``source``, a model name) found in one frame.

    latency_s: seconds from the request to the answer.
    """

    SCHEMA: ClassVar[str] = "travmap/MaterialEstimate"
    VERSION: ClassVar[int] = 1

    stamp_ns: int
    materials: tuple[MaterialInfo, ...]
    source: str
    latency_s: float

    def __post_init__(self) -> None:
        _freeze(self, "stamp_ns", _int("MaterialEstimate.stamp_ns", self.stamp_ns))
        if not isinstance(self.materials, tuple | list) or not all(
            isinstance(m, MaterialInfo) for m in self.materials
        ):
            msg = "MaterialEstimate.materials: expected a tuple of MaterialInfo"
            raise TypeError(msg)
        _freeze(self, "materials", tuple(self.materials))
        _str("MaterialEstimate.source", self.source)
        _freeze(self, "latency_s", _float("MaterialEstimate.latency_s", self.latency_s, lo=0.0))


@dataclass(frozen=True, kw_only=True, slots=True, eq=False)
class SegmentationRequest:
    """Ask a segmentation worker for one mask per prompt on one camera frame.

    The frame travels either raw (``image``, an rgb8/bgr8 :class:`Image`; for
    loopback) or compressed (``jpeg``, the JPEG bytes of an RGB frame of
    ``jpeg_size`` = (height, width) pixels; for an uplink, ~20x smaller at
    quality 90). Exactly one of the two is set.

    Wire versions: v1 carried ``image`` only; v2 (this build) adds ``jpeg`` and
    ``jpeg_size``, and v1 envelopes are still read.
    """

    SCHEMA: ClassVar[str] = "travmap/SegmentationRequest"
    VERSION: ClassVar[int] = 2

    request_id: str
    stamp_ns: int
    prompts: tuple[str, ...]
    image: Image | None = None
    jpeg: bytes | None = None
    jpeg_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        _str("SegmentationRequest.request_id", self.request_id)
        _freeze(self, "stamp_ns", _int("SegmentationRequest.stamp_ns", self.stamp_ns))
        if (self.image is None) == (self.jpeg is None):
            msg = "SegmentationRequest: exactly one of image (raw) and jpeg must be set"
            raise ValueError(msg)
        if self.image is not None:
            if not isinstance(self.image, Image):
                msg = (
                    f"SegmentationRequest.image: expected an Image, got {type(self.image).__name__}"
                )
                raise TypeError(msg)
            if self.image.encoding == "mono8":
                msg = "SegmentationRequest.image: must be a colour image (rgb8 or bgr8), got mono8"
                raise ValueError(msg)
            if self.jpeg_size is not None:
                msg = "SegmentationRequest.jpeg_size: only with jpeg"
                raise ValueError(msg)
        else:
            if not isinstance(self.jpeg, bytes | bytearray) or not self.jpeg:
                msg = "SegmentationRequest.jpeg: expected non-empty JPEG bytes"
                raise TypeError(msg)
            size = self.jpeg_size
            if not isinstance(size, tuple | list) or len(size) != 2:
                msg = f"SegmentationRequest.jpeg_size: expected (height, width), got {size!r}"
                raise ValueError(msg)
            h = _int("SegmentationRequest.jpeg_size[0]", size[0], lo=1)
            w = _int("SegmentationRequest.jpeg_size[1]", size[1], lo=1)
            _freeze(self, "jpeg", bytes(self.jpeg))
            _freeze(self, "jpeg_size", (h, w))
        prompts = _str_tuple("SegmentationRequest.prompts", self.prompts)
        if not prompts:
            msg = "SegmentationRequest.prompts: at least one prompt is needed"
            raise ValueError(msg)
        _freeze(self, "prompts", prompts)

    @property
    def frame_size(self) -> tuple[int, int]:
        """(height, width) of the frame in pixels, whichever way it travels."""
        if self.image is not None:
            return (self.image.height, self.image.width)
        assert self.jpeg_size is not None  # checked at construction
        return self.jpeg_size


@dataclass(frozen=True, kw_only=True, slots=True, eq=False)
class SegmentationResult:
    """A worker's answer: masks (K, H, W) bool and confidences (K,) float32, one per prompt.

    On the wire the masks are bit-packed (``np.packbits``), 8x smaller.
    latency_s: seconds the worker spent on the request.
    """

    SCHEMA: ClassVar[str] = "travmap/SegmentationResult"
    VERSION: ClassVar[int] = 1

    request_id: str
    stamp_ns: int
    prompts: tuple[str, ...]
    masks: npt.NDArray[np.bool_]
    confidences: npt.NDArray[np.float32]
    latency_s: float

    def __post_init__(self) -> None:
        _str("SegmentationResult.request_id", self.request_id)
        _freeze(self, "stamp_ns", _int("SegmentationResult.stamp_ns", self.stamp_ns))
        prompts = _str_tuple("SegmentationResult.prompts", self.prompts)
        _freeze(self, "prompts", prompts)
        k = len(prompts)
        _array("SegmentationResult.masks", self.masks, (_BOOL,), (k, None, None))
        _array("SegmentationResult.confidences", self.confidences, (_F32,), (k,))
        lat = _float("SegmentationResult.latency_s", self.latency_s, lo=0.0)
        _freeze(self, "latency_s", lat)


@dataclass(frozen=True, kw_only=True, slots=True)
class RecognizeRequest:
    """Ask a recognize worker (a VLM behind the bus) for the ground materials of a frame.

    jpeg: the JPEG bytes of an RGB frame (the VLM takes JPEG anyway).
    hints: materials already known (name and mu), for the paper's continuity.
    """

    SCHEMA: ClassVar[str] = "travmap/RecognizeRequest"
    VERSION: ClassVar[int] = 1

    request_id: str
    stamp_ns: int
    jpeg: bytes
    hints: tuple[MaterialInfo, ...] = ()

    def __post_init__(self) -> None:
        _str("RecognizeRequest.request_id", self.request_id)
        _freeze(self, "stamp_ns", _int("RecognizeRequest.stamp_ns", self.stamp_ns))
        if not isinstance(self.jpeg, bytes | bytearray) or not self.jpeg:
            msg = "RecognizeRequest.jpeg: expected non-empty JPEG bytes"
            raise TypeError(msg)
        _freeze(self, "jpeg", bytes(self.jpeg))
        if not isinstance(self.hints, tuple | list) or not all(
            isinstance(m, MaterialInfo) for m in self.hints
        ):
            msg = "RecognizeRequest.hints: expected a tuple of MaterialInfo"
            raise TypeError(msg)
        _freeze(self, "hints", tuple(self.hints))


@dataclass(frozen=True, kw_only=True, slots=True)
class RecognizeResult:
    """A recognize worker's answer to the request ``request_id``.

    model: the model that answered. latency_s: the worker's time on it, seconds.
    """

    SCHEMA: ClassVar[str] = "travmap/RecognizeResult"
    VERSION: ClassVar[int] = 1

    request_id: str
    stamp_ns: int
    materials: tuple[MaterialInfo, ...]
    model: str
    latency_s: float

    def __post_init__(self) -> None:
        _str("RecognizeResult.request_id", self.request_id)
        _freeze(self, "stamp_ns", _int("RecognizeResult.stamp_ns", self.stamp_ns))
        if not isinstance(self.materials, tuple | list) or not all(
            isinstance(m, MaterialInfo) for m in self.materials
        ):
            msg = "RecognizeResult.materials: expected a tuple of MaterialInfo"
            raise TypeError(msg)
        _freeze(self, "materials", tuple(self.materials))
        _str("RecognizeResult.model", self.model)
        _freeze(self, "latency_s", _float("RecognizeResult.latency_s", self.latency_s, lo=0.0))


# --- service ----------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True)
class Health:
    """A node's periodic health report: monotonic counters and instantaneous gauges."""

    SCHEMA: ClassVar[str] = "travmap/Health"
    VERSION: ClassVar[int] = 1

    node: str
    stamp_ns: int
    status: HealthStatus
    counters: dict[str, int]
    gauges: dict[str, float]

    def __post_init__(self) -> None:
        _str("Health.node", self.node)
        _freeze(self, "stamp_ns", _int("Health.stamp_ns", self.stamp_ns))
        if self.status not in _HEALTH_STATUSES:
            msg = f"Health.status: must be one of {list(_HEALTH_STATUSES)}, got {self.status!r}"
            raise ValueError(msg)
        if not isinstance(self.counters, dict) or not isinstance(self.gauges, dict):
            msg = "Health.counters and Health.gauges must be dicts"
            raise TypeError(msg)
        for name, count in self.counters.items():
            _str("Health.counters key", name)
            _int(f"Health.counters[{name!r}]", count, lo=-_INT64_MAX - 1)
        for name, value in self.gauges.items():
            _str("Health.gauges key", name)
            # NaN is a legitimate gauge ("no sample yet"), so only the type is checked.
            if isinstance(value, bool) or not isinstance(value, int | float):
                msg = f"Health.gauges[{name!r}]: expected a float, got {type(value).__name__}"
                raise TypeError(msg)


@dataclass(frozen=True, kw_only=True, slots=True)
class CellQuery:
    """Ask the map/explain queryable about the cell under world point (x, y), metres, map frame."""

    SCHEMA: ClassVar[str] = "travmap/CellQuery"
    VERSION: ClassVar[int] = 1

    x: float
    y: float

    def __post_init__(self) -> None:
        _freeze(self, "x", _float("CellQuery.x", self.x))
        _freeze(self, "y", _float("CellQuery.y", self.y))


@dataclass(frozen=True, kw_only=True, slots=True)
class CellExplanationMsg:
    """The map/explain answer: named values for one cell (None where unknown).

    The names and their units are those of ``workers.traversability.CellExplanation``.
    """

    SCHEMA: ClassVar[str] = "travmap/CellExplanation"
    VERSION: ClassVar[int] = 1

    fields: dict[str, float | str | None]

    def __post_init__(self) -> None:
        if not isinstance(self.fields, dict):
            msg = f"CellExplanationMsg.fields: expected a dict, got {type(self.fields).__name__}"
            raise TypeError(msg)
        for name, value in self.fields.items():
            _str("CellExplanationMsg.fields key", name)
            if value is not None and not isinstance(value, int | float | str):
                msg = (
                    f"CellExplanationMsg.fields[{name!r}]: expected float, str or None, "
                    f"got {type(value).__name__}"
                )
                raise TypeError(msg)


Message = (
    PointCloud
    | Image
    | DepthImage
    | CameraInfo
    | Transform
    | GridMap
    | GridWindow
    | MaterialEstimate
    | SegmentationRequest
    | SegmentationResult
    | RecognizeRequest
    | RecognizeResult
    | Health
    | CellQuery
    | CellExplanationMsg
    | Twist
)

#: Every top-level message type, in the order of this module.
MESSAGE_TYPES: Final[tuple[type[Message], ...]] = (
    PointCloud,
    Image,
    DepthImage,
    CameraInfo,
    Transform,
    GridMap,
    GridWindow,
    MaterialEstimate,
    SegmentationRequest,
    SegmentationResult,
    Health,
    CellQuery,
    CellExplanationMsg,
    RecognizeRequest,
    RecognizeResult,
    Twist,
)
