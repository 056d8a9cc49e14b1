"""A synthetic robot bag: an Ouster-like LiDAR over a ramp, a camera and a TF chain.

Used by ``travmap bench bag`` and the tests (``tests/ros2_bags.py``), so both
read the same bytes a real driver would write. Everything is written with
rosbags only (no ROS):

* ``/os_cloud_node/points`` ``sensor_msgs/PointCloud2``: organised
  ``beams x columns``, the ouster-ros 48-byte layout (x, y, z float32 at 0, 4,
  8; intensity float32 at 16, t uint32 at 20, reflectivity uint16 at 24, ring
  uint16 at 26, ambient uint16 at 28, range uint32 mm at 32), ``is_dense``
  false; rays that miss, and a random ``nan_fraction`` of the rest, are "no
  return" (NaN, or ``(0, 0, 0)`` with ``no_return="zero"``);
* ``/camera/color/image_raw`` (rgb8), ``/camera/depth/image_rect_raw``
  (32FC1 metres), ``/camera/color/camera_info``;
* ``/tf``: ``map -> odom`` (fixed, 10 Hz) and ``odom -> base_link`` (moving);
  ``/tf_static``: ``base_link -> os_lidar`` and ``base_link ->
  camera_color_optical_frame``.

The world (``map`` frame): flat ground ``z = 0``, and a ramp of
``ramp_deg`` rising along +x from ``x = ramp_x0`` to ``ramp_x1`` for
``|y| <= ramp_half_width``, then a plateau to ``ramp_x1 + 4``. The robot
drives along +x from ``x = -2`` at ``speed`` m/s.

Storages: ``mcap`` / ``sqlite3`` (rosbag2 directories, or a single
``.mcap`` file when the path ends in ``.mcap``) and ``ros1`` (a ``.bag``).
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np
import numpy.typing as npt

from schemas.messages import CameraInfo, DepthImage, Image, Transform
from service.ros2.convert import (
    camera_info_to_ros,
    image_to_ros,
    pointcloud2_to_ros,
    transforms_to_ros,
)

__all__ = [
    "OUSTER_DTYPE",
    "TOPIC_COLOR",
    "TOPIC_DEPTH",
    "TOPIC_INFO",
    "TOPIC_POINTS",
    "RampScene",
    "Storage",
    "SyntheticBag",
    "ouster_scan",
    "write_ramp_bag",
]

Storage = Literal["mcap", "sqlite3", "ros1"]

TOPIC_POINTS: Final = "/os_cloud_node/points"
TOPIC_COLOR: Final = "/camera/color/image_raw"
TOPIC_DEPTH: Final = "/camera/depth/image_rect_raw"
TOPIC_INFO: Final = "/camera/color/camera_info"

#: The ouster-ros point layout (PointXYZ padded to 16 bytes, then the extras; 48 bytes).
OUSTER_DTYPE: Final = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring", "ambient", "range"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2", "<u2", "<u2", "<u4"],
        "offsets": [0, 4, 8, 16, 20, 24, 26, 28, 32],
        "itemsize": 48,
    }
)

_TF_MSG_ROS1: Final = "geometry_msgs/TransformStamped[] transforms"


@dataclass(frozen=True, kw_only=True, slots=True)
class RampScene:
    """Ground and a ramp, metres, ``map`` frame (see the module docstring)."""

    ramp_deg: float = 15.0
    ramp_x0: float = 3.0
    ramp_x1: float = 9.0
    ramp_half_width: float = 4.0
    plateau_len: float = 4.0

    @property
    def height(self) -> float:
        return (self.ramp_x1 - self.ramp_x0) * math.tan(math.radians(self.ramp_deg))

    def raycast(
        self, origin: npt.NDArray[np.float64], dirs: npt.NDArray[np.float64]
    ) -> npt.NDArray[np.float64]:
        """Ranges (metres) along unit ``dirs`` (N, 3) from ``origin`` (3,); inf on a miss.

        Three planes (ground, ramp, plateau), each clipped to its footprint; the
        ramp's sides are open (rays through them miss).
        """
        tan = math.tan(math.radians(self.ramp_deg))
        hw, x0, x1 = self.ramp_half_width, self.ramp_x0, self.ramp_x1
        x2 = x1 + self.plateau_len
        best = np.full(dirs.shape[0], np.inf)
        # plane n.p = d
        planes = (
            (np.array([0.0, 0.0, 1.0]), 0.0, "ground"),
            (np.array([-tan, 0.0, 1.0]), -x0 * tan, "ramp"),
            (np.array([0.0, 0.0, 1.0]), self.height, "plateau"),
        )
        for n, d, name in planes:
            denom = dirs @ n
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (d - float(origin @ n)) / denom
            ok = np.isfinite(t) & (t > 0)
            p = origin + dirs * np.where(ok, t, 0.0)[:, None]
            inside = (np.abs(p[:, 1]) <= hw) & (p[:, 0] >= x0) & (p[:, 0] <= x2)
            if name == "ground":
                ok &= ~inside
            elif name == "ramp":
                ok &= inside & (p[:, 0] <= x1)
            else:
                ok &= inside & (p[:, 0] > x1)
            best = np.where(ok & (t < best), t, best)
        return best

    def ramp_cells(self, margin: float = 0.75) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) well inside the ramp, metres, map frame."""
        return (
            self.ramp_x0 + margin,
            self.ramp_x1 - margin,
            -self.ramp_half_width + margin,
            self.ramp_half_width - margin,
        )


def _rot_z(yaw: float) -> npt.NDArray[np.float64]:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _pose(x: float, y: float, z: float, yaw_deg: float) -> npt.NDArray[np.float64]:
    T = np.eye(4)
    T[:3, :3] = _rot_z(math.radians(yaw_deg))
    T[:3, 3] = (x, y, z)
    return T


#: map -> odom (fixed), base_link -> os_lidar and -> camera (static mounts).
T_MAP_ODOM: Final = _pose(0.5, -0.3, 0.0, 10.0)
T_BASE_LIDAR: Final = _pose(0.1, 0.0, 0.9, 90.0)
_R_OPTICAL: Final = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_BASE_CAMERA: Final = np.eye(4)
T_BASE_CAMERA[:3, :3] = _R_OPTICAL  # optical: z forward (base +x), x right, y down
T_BASE_CAMERA[:3, 3] = (0.2, 0.0, 0.6)


def _beam_dirs(beams: int, columns: int) -> npt.NDArray[np.float64]:
    """(beams * columns, 3) unit directions, lidar frame; row 0 the top beam (Ouster order)."""
    elev = np.radians(np.linspace(22.5, -22.5, beams))
    azim = np.radians(np.linspace(180.0, -180.0, columns, endpoint=False))
    ce, se = np.cos(elev)[:, None], np.sin(elev)[:, None]
    d = np.stack(
        [
            ce * np.cos(azim)[None, :],
            ce * np.sin(azim)[None, :],
            np.broadcast_to(se, (beams, columns)),
        ],
        axis=-1,
    )
    out: npt.NDArray[np.float64] = d.reshape(-1, 3)
    return out


def ouster_scan(
    scene: RampScene,
    T_map_lidar: npt.NDArray[np.float64],
    *,
    beams: int,
    columns: int,
    rng: np.random.Generator,
    nan_fraction: float = 0.08,
    no_return: Literal["nan", "zero"] = "nan",
    noise_m: float = 0.005,
    max_range: float = 120.0,
    dirs: npt.NDArray[np.float64] | None = None,
) -> npt.NDArray[np.void]:
    """One organised scan, (beams, columns) of :data:`OUSTER_DTYPE`, lidar frame."""
    d_l = _beam_dirs(beams, columns) if dirs is None else dirs
    R, o = T_map_lidar[:3, :3], T_map_lidar[:3, 3]
    r = scene.raycast(o, d_l @ R.T)
    r = r + rng.normal(0.0, noise_m, r.shape)
    miss = ~np.isfinite(r) | (r > max_range) | (rng.random(r.shape) < nan_fraction)
    pts = (d_l * np.where(miss, 0.0, r)[:, None]).astype(np.float32)
    rec = np.zeros(beams * columns, dtype=OUSTER_DTYPE)
    fill = np.float32(np.nan) if no_return == "nan" else np.float32(0.0)
    pts[miss] = fill
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec["intensity"] = np.where(miss, 0.0, 100.0)
    rec["t"] = np.tile(np.arange(columns, dtype=np.uint32) * (100_000_000 // columns), beams)
    rec["reflectivity"] = np.where(miss, 0, 50)
    rec["ring"] = np.repeat(np.arange(beams, dtype=np.uint16), columns)
    rec["range"] = np.round(np.where(miss, 0.0, r) * 1000).astype(np.uint32)
    return rec.reshape(beams, columns)


@dataclass(frozen=True, kw_only=True, slots=True)
class SyntheticBag:
    """What :func:`write_ramp_bag` wrote. counts: messages per topic."""

    path: Path
    storage: Storage
    scene: RampScene
    duration_s: float
    start_ns: int
    counts: dict[str, int]
    points_per_scan: int


class _Out:
    """One writer over the three storages: ``add(topic, msgtype)`` then ``write(...)``."""

    def __init__(self, path: Path, storage: Storage, *, compress: bool) -> None:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        self.storage = storage
        self.ros1 = storage == "ros1"
        if self.ros1:
            from rosbags.rosbag1 import Writer as Writer1

            self.store = get_typestore(Stores.ROS1_NOETIC)
            # Noetic's store lacks tf2_msgs: register it as tf2_msgs/TFMessage.msg reads.
            self.store.register(get_types_from_msg(_TF_MSG_ROS1, "tf2_msgs/msg/TFMessage"))
            self.w1 = Writer1(path)
            if compress:
                self.w1.set_compression(Writer1.CompressionFormat.LZ4)
            self.w1.open()
        else:
            from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

            self.store = get_typestore(Stores.ROS2_JAZZY)
            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            self.w2 = Writer(path, version=9, storage_plugin=plugin)
            if compress:
                self.w2.set_compression(
                    CompressionMode.STORAGE if storage == "mcap" else CompressionMode.FILE,
                    CompressionFormat.ZSTD,
                )
            self.w2.open()
        self.conns: dict[str, tuple[Any, str]] = {}

    def add(self, topic: str, msgtype: str) -> None:
        w: Any = self.w1 if self.ros1 else self.w2
        self.conns[topic] = (w.add_connection(topic, msgtype, typestore=self.store), msgtype)

    def write(self, topic: str, stamp: int, msg: Any) -> None:
        conn, msgtype = self.conns[topic]
        if self.ros1:
            self.w1.write(conn, stamp, self.store.serialize_ros1(msg, msgtype))
        else:
            self.w2.write(conn, stamp, self.store.serialize_cdr(msg, msgtype))

    def close(self) -> None:
        (self.w1 if self.ros1 else self.w2).close()


def write_ramp_bag(
    path: str | Path,
    *,
    storage: Storage = "mcap",
    scene: RampScene | None = None,
    duration_s: float = 2.0,
    lidar_hz: float = 10.0,
    camera_hz: float = 5.0,
    beams: int = 64,
    columns: int = 512,
    speed: float = 0.5,
    nan_fraction: float = 0.08,
    no_return: Literal["nan", "zero"] = "nan",
    camera: bool = True,
    image_size: tuple[int, int] = (64, 48),
    start_ns: int = 1_700_000_000_000_000_000,
    compress: bool = False,
    seed: int = 0,
    map_frame: bool = True,
    extra_topics: bool = False,
    lidar_frame: str = "os_lidar",
    progress: Callable[[float, float], None] | None = None,
) -> SyntheticBag:
    """Write the synthetic bag to ``path`` (must not exist); see the module docstring.

    A path ending in ``.mcap`` (storage ``mcap``) becomes that single file; other
    rosbag2 paths become bag directories; ``ros1`` writes a ``.bag`` file.
    ``map_frame=False`` leaves out ``map -> odom`` (odom is the root);
    ``lidar_frame`` names the clouds' frame (the TF always has ``os_lidar``);
    ``extra_topics`` adds a second PointCloud2 ``/lidar/second`` (the same
    scans) and three ``std_msgs/String`` on ``/diagnostics_text``.
    """
    scene = scene or RampScene()
    path = Path(path)
    if path.exists():
        msg = f"{path} exists already; not overwriting"
        raise FileExistsError(msg)
    single = storage == "mcap" and path.suffix == ".mcap"
    target = path.with_name(f".{path.name}.partial") if single else path
    if target.exists():
        shutil.rmtree(target)
    rng = np.random.default_rng(seed)
    out = _Out(target, storage, compress=compress)
    tf_type, pc_type = "tf2_msgs/msg/TFMessage", "sensor_msgs/msg/PointCloud2"
    img_type, info_type = "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo"
    counts: dict[str, int] = {}
    try:
        for topic, mt in (("/tf_static", tf_type), ("/tf", tf_type), (TOPIC_POINTS, pc_type)):
            out.add(topic, mt)
        if extra_topics:
            out.add("/lidar/second", pc_type)
            out.add("/diagnostics_text", "std_msgs/msg/String")
        if camera:
            for topic, mt in (
                (TOPIC_COLOR, img_type),
                (TOPIC_DEPTH, img_type),
                (TOPIC_INFO, info_type),
            ):
                out.add(topic, mt)

        def put(topic: str, stamp: int, msg: Any) -> None:
            out.write(topic, stamp, msg)
            counts[topic] = counts.get(topic, 0) + 1

        T_odom_map = np.linalg.inv(T_MAP_ODOM)

        def pose_at(t: float) -> npt.NDArray[np.float64]:
            return _pose(-2.0 + speed * t, 0.0, 0.0, 0.0)

        statics = [
            Transform(stamp_ns=start_ns, parent="base_link", child="os_lidar", matrix=T_BASE_LIDAR),
            Transform(
                stamp_ns=start_ns, parent="base_link", child="camera_color_optical_frame",
                matrix=T_BASE_CAMERA,
            ),
        ]  # fmt: skip
        put("/tf_static", start_ns, transforms_to_ros(out.store, statics))
        dirs = _beam_dirs(beams, columns)
        # Event times: TF at 20 Hz, LiDAR and camera at their rates.
        events: list[tuple[float, str]] = []
        for k in range(int(duration_s * 20) + 1):
            events.append((k / 20, "tf"))
        for k in range(int(duration_s * lidar_hz)):
            events.append((k / lidar_hz + 1e-4, "lidar"))
        if camera:
            for k in range(int(duration_s * camera_hz)):
                events.append((k / camera_hz + 2e-4, "camera"))
        events.sort()
        w, h = image_size
        fx = fy = w * 0.8
        K = np.array([[fx, 0.0, (w - 1) / 2], [0.0, fy, (h - 1) / 2], [0.0, 0.0, 1.0]])
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        ray_c = np.stack([(u - K[0, 2]) / fx, (v - K[1, 2]) / fy, np.ones_like(u, float)], -1)
        ray_c = ray_c.reshape(-1, 3) / np.linalg.norm(ray_c.reshape(-1, 3), axis=1, keepdims=True)
        n_lidar = 0
        for t, kind in events:
            stamp = start_ns + round(t * 1e9)
            Tmb = pose_at(t)
            if kind == "tf":
                tfs = (
                    [Transform(stamp_ns=stamp, parent="map", child="odom", matrix=T_MAP_ODOM)]
                    if map_frame
                    else []
                )
                tfs += [
                    Transform(
                        stamp_ns=stamp, parent="odom", child="base_link", matrix=T_odom_map @ Tmb
                    ),
                ]  # fmt: skip
                put("/tf", stamp, transforms_to_ros(out.store, tfs))
            elif kind == "lidar":
                rec = ouster_scan(
                    scene, Tmb @ T_BASE_LIDAR, beams=beams, columns=columns, rng=rng,
                    nan_fraction=nan_fraction, no_return=no_return, dirs=dirs,
                )  # fmt: skip
                msg = pointcloud2_to_ros(
                    out.store, rec, stamp_ns=stamp, frame=lidar_frame, is_dense=False
                )
                put(TOPIC_POINTS, stamp, msg)
                if extra_topics:
                    put("/lidar/second", stamp, msg)
                    if n_lidar < 3:
                        put(
                            "/diagnostics_text",
                            stamp,
                            out.store.types["std_msgs/msg/String"](data="ok"),
                        )
                n_lidar += 1
            else:
                Tmc = Tmb @ T_BASE_CAMERA
                r = scene.raycast(Tmc[:3, 3], ray_c @ Tmc[:3, :3].T)
                depth = (
                    np.where(np.isfinite(r), r * ray_c[:, 2], 0.0).astype(np.float32).reshape(h, w)
                )
                rgb = np.zeros((h, w, 3), np.uint8)
                rgb[..., 1] = 120
                rgb[..., 0] = (depth * 20).clip(0, 255).astype(np.uint8)
                frame = "camera_color_optical_frame"
                put(
                    TOPIC_COLOR,
                    stamp,
                    image_to_ros(
                        out.store, Image(stamp_ns=stamp, frame=frame, encoding="rgb8", data=rgb)
                    ),
                )
                put(
                    TOPIC_DEPTH,
                    stamp,
                    image_to_ros(out.store, DepthImage(stamp_ns=stamp, frame=frame, data=depth)),
                )
                info = CameraInfo(
                    stamp_ns=stamp, frame=frame, width=w, height=h, K=K, D=np.zeros(0)
                )
                put(TOPIC_INFO, stamp, camera_info_to_ros(out.store, info))
            if progress is not None:
                progress(t, duration_s)
        out.close()
    except BaseException:
        shutil.rmtree(target, ignore_errors=True) if target.is_dir() else target.unlink(
            missing_ok=True
        )
        raise
    if single:
        (target / f"{target.name}.mcap").rename(path)
        shutil.rmtree(target)
    return SyntheticBag(
        path=path, storage=storage, scene=scene, duration_s=duration_s, start_ns=start_ns,
        counts=counts, points_per_scan=beams * columns,
    )  # fmt: skip
