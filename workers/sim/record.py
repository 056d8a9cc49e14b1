"""Record the simulator's sensor streams as a rosbag2 MCAP (ROS 2 Jazzy message types).

Topics (frame ids in brackets):

* ``/lidar/points`` sensor_msgs/msg/PointCloud2 [lidar]: fields x, y, z
  (float32, m) and label (int16, the material id: ground truth), 16-byte points;
* ``/camera/color/image_raw`` sensor_msgs/msg/Image, rgb8
  [camera_color_optical_frame];
* ``/camera/depth/image_rect_raw`` sensor_msgs/msg/Image, 32FC1 metres, 0 = no
  return, registered to colour [camera_color_optical_frame];
* ``/camera/color/camera_info`` sensor_msgs/msg/CameraInfo (no distortion);
* ``/tf`` tf2_msgs/msg/TFMessage at every sensor stamp: map -> base_link,
  base_link -> lidar, base_link -> camera_color_optical_frame.

Message stamps and log times are ``start_ns`` plus the simulation time.
``out`` ending in ``.mcap`` is written as that single MCAP file (it carries
the rosbag2 metadata; ``ros2 bag play`` and rosbags' ``Reader`` open it
directly); any other path becomes a rosbag2 directory (``metadata.yaml`` and
``<name>.mcap``).
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.messages import matrix_to_quaternion
from workers.sim.simulator import CameraFrame, LidarScan, Simulator

__all__ = [
    "FRAME_BASE",
    "FRAME_CAMERA",
    "FRAME_LIDAR",
    "FRAME_MAP",
    "TOPICS",
    "RecordError",
    "RecordStats",
    "quaternion_xyzw",
    "record_mcap",
]

FRAME_MAP, FRAME_BASE = "map", "base_link"
FRAME_LIDAR, FRAME_CAMERA = "lidar", "camera_color_optical_frame"

TOPIC_POINTS = "/lidar/points"
TOPIC_COLOR = "/camera/color/image_raw"
TOPIC_DEPTH = "/camera/depth/image_rect_raw"
TOPIC_INFO = "/camera/color/camera_info"
TOPIC_TF = "/tf"
TOPICS: dict[str, str] = {
    TOPIC_POINTS: "sensor_msgs/msg/PointCloud2",
    TOPIC_COLOR: "sensor_msgs/msg/Image",
    TOPIC_DEPTH: "sensor_msgs/msg/Image",
    TOPIC_INFO: "sensor_msgs/msg/CameraInfo",
    TOPIC_TF: "tf2_msgs/msg/TFMessage",
}
"""Topic -> message type of everything a recording holds."""

# x, y, z float32 then the label int16, padded to 16 bytes per point.
_POINT_DTYPE = np.dtype(
    {"names": ["x", "y", "z", "label"], "formats": ["<f4", "<f4", "<f4", "<i2"],
     "offsets": [0, 4, 8, 12], "itemsize": 16}
)  # fmt: skip


class RecordError(Exception):
    """The recording could not be written (the output exists, or the writer failed)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class RecordStats:
    """What a recording holds. counts: messages per topic. duration_s: simulated time."""

    path: Path
    duration_s: float
    counts: dict[str, int]


def quaternion_xyzw(R: npt.ArrayLike) -> tuple[float, float, float, float]:
    """Unit quaternion ``(x, y, z, w)``, ``w >= 0``, of a 3x3 rotation (the schemas' helper)."""
    x, y, z, w = (float(v) for v in matrix_to_quaternion(np.asarray(R, dtype=np.float64)))
    return x, y, z, w


class _Messages:
    """Builds the ROS messages from simulator events (one typestore, classes looked up once)."""

    def __init__(self, sim: Simulator, start_ns: int) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.store = get_typestore(Stores.ROS2_JAZZY)
        t: Any = self.store.types  # message classes are generated at run time
        self.Time, self.Header = t["builtin_interfaces/msg/Time"], t["std_msgs/msg/Header"]
        self.PointCloud2, self.PointField = (
            t["sensor_msgs/msg/PointCloud2"],
            t["sensor_msgs/msg/PointField"],
        )
        self.Image, self.CameraInfo = t["sensor_msgs/msg/Image"], t["sensor_msgs/msg/CameraInfo"]
        self.ROI = t["sensor_msgs/msg/RegionOfInterest"]
        self.TFMessage = t["tf2_msgs/msg/TFMessage"]
        self.TransformStamped = t["geometry_msgs/msg/TransformStamped"]
        self.Transform = t["geometry_msgs/msg/Transform"]
        self.Vector3, self.Quaternion = (
            t["geometry_msgs/msg/Vector3"],
            t["geometry_msgs/msg/Quaternion"],
        )
        self.sim = sim
        self.start_ns = start_ns
        pf = self.PointField
        self.fields = [
            pf(name="x", offset=0, datatype=pf.FLOAT32, count=1),
            pf(name="y", offset=4, datatype=pf.FLOAT32, count=1),
            pf(name="z", offset=8, datatype=pf.FLOAT32, count=1),
            pf(name="label", offset=12, datatype=pf.INT16, count=1),
        ]

    def stamp_ns(self, t: float) -> int:
        return self.start_ns + round(t * 1e9)

    def header(self, stamp_ns: int, frame: str) -> Any:
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        return self.Header(stamp=self.Time(sec=sec, nanosec=nsec), frame_id=frame)

    def serialize(self, msg: Any, msgtype: str) -> memoryview:
        out: memoryview = self.store.serialize_cdr(msg, msgtype)
        return out

    def points(self, scan: LidarScan, stamp: int) -> Any:
        n = scan.points_sensor.shape[0]
        rec = np.zeros(n, dtype=_POINT_DTYPE)
        rec["x"], rec["y"], rec["z"] = scan.points_sensor.T
        rec["label"] = scan.labels
        return self.PointCloud2(
            header=self.header(stamp, FRAME_LIDAR), height=1, width=n, fields=self.fields,
            is_bigendian=False, point_step=_POINT_DTYPE.itemsize,
            row_step=_POINT_DTYPE.itemsize * n, data=rec.view(np.uint8), is_dense=True,
        )  # fmt: skip

    def image(self, data: npt.NDArray[Any], encoding: str, stamp: int) -> Any:
        h, w = data.shape[:2]
        raw = np.ascontiguousarray(data)
        return self.Image(
            header=self.header(stamp, FRAME_CAMERA), height=h, width=w, encoding=encoding,
            is_bigendian=0, step=raw.nbytes // h, data=raw.reshape(-1).view(np.uint8),
        )  # fmt: skip

    def camera_info(self, frame: CameraFrame, stamp: int) -> Any:
        fx, fy, cx, cy, w, h = frame.intrinsics
        k = np.array([fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0])
        p = np.array([fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0])
        return self.CameraInfo(
            header=self.header(stamp, FRAME_CAMERA), height=h, width=w,
            distortion_model="plumb_bob", d=np.zeros(5), k=k, r=np.eye(3).reshape(-1), p=p,
            binning_x=0, binning_y=0,
            roi=self.ROI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        )  # fmt: skip

    def _tf(self, T: npt.NDArray[np.float64], parent: str, child: str, stamp: int) -> Any:
        x, y, z = (float(v) for v in T[:3, 3])
        qx, qy, qz, qw = quaternion_xyzw(T[:3, :3])
        return self.TransformStamped(
            header=self.header(stamp, parent), child_frame_id=child,
            transform=self.Transform(
                translation=self.Vector3(x=x, y=y, z=z),
                rotation=self.Quaternion(x=qx, y=qy, z=qz, w=qw),
            ),
        )  # fmt: skip

    def tf(self, t: float, stamp: int) -> Any:
        sim = self.sim
        return self.TFMessage(
            transforms=[
                self._tf(sim.pose_at(t), FRAME_MAP, FRAME_BASE, stamp),
                self._tf(sim.T_base_l, FRAME_BASE, FRAME_LIDAR, stamp),
                self._tf(sim.T_base_c, FRAME_BASE, FRAME_CAMERA, stamp),
            ]
        )


def record_mcap(
    sim: Simulator,
    out: str | Path,
    *,
    duration_s: float | None = None,
    start_ns: int = 0,
    compress: bool = True,
    progress: Callable[[float, float], None] | None = None,
) -> RecordStats:
    """Run ``sim`` for ``duration_s`` (default: the whole path) and write its streams to ``out``.

    Args:
        out: ``*.mcap`` for a single MCAP file, else a rosbag2 directory; must not exist.
        start_ns: stamp of simulation time 0, int64 ns.
        compress: zstd chunk compression (MCAP's own; every MCAP reader handles it).
        progress: called as ``progress(t, duration)`` after each event (simulated seconds).

    Raises:
        RecordError: ``out`` exists, or the bag could not be written.
        ValueError: ``duration_s`` is not positive.
    """
    from rosbags.rosbag2 import (
        CompressionFormat,
        CompressionMode,
        StoragePlugin,
        Writer,
        WriterError,
    )

    path = Path(out)
    if path.exists():
        msg = f"{path} exists already; not overwriting"
        raise RecordError(msg)
    end = sim.duration_s if duration_s is None else duration_s
    if not (math.isfinite(end) and end > 0):
        msg = f"duration_s must be > 0 s, got {duration_s!r}"
        raise ValueError(msg)
    end = min(end, sim.duration_s)
    single = path.suffix == ".mcap"
    bag_dir = path.with_name(f".{path.name}.partial") if single else path
    if single and bag_dir.exists():
        shutil.rmtree(bag_dir)  # left by an interrupted run: ours to clear
    build = _Messages(sim, start_ns)
    counts = dict.fromkeys(TOPICS, 0)
    try:
        writer = Writer(bag_dir, version=9, storage_plugin=StoragePlugin.MCAP)
        if compress:
            writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        with writer:
            conns = {
                topic: writer.add_connection(topic, msgtype, typestore=build.store)
                for topic, msgtype in TOPICS.items()
            }

            def put(topic: str, msg: Any, stamp: int) -> None:
                writer.write(conns[topic], stamp, build.serialize(msg, TOPICS[topic]))
                counts[topic] += 1

            for ev in sim.events(0.0, end):
                stamp = build.stamp_ns(ev.t)
                put(TOPIC_TF, build.tf(ev.t, stamp), stamp)
                if isinstance(ev, LidarScan):
                    put(TOPIC_POINTS, build.points(ev, stamp), stamp)
                elif isinstance(ev, CameraFrame):  # (no odometry stream: odom_rate_hz unset)
                    put(TOPIC_INFO, build.camera_info(ev, stamp), stamp)
                    put(TOPIC_COLOR, build.image(ev.rgb, "rgb8", stamp), stamp)
                    put(TOPIC_DEPTH, build.image(ev.depth, "32FC1", stamp), stamp)
                if progress is not None:
                    progress(ev.t, end)
            if progress is not None:
                progress(end, end)
    except WriterError as exc:
        shutil.rmtree(bag_dir, ignore_errors=True)
        msg = f"cannot write {path}: {exc}"
        raise RecordError(msg) from None
    except BaseException:
        # Nothing was there before (checked above): a half-written bag is ours to remove.
        shutil.rmtree(bag_dir, ignore_errors=True)
        raise
    if single:
        (bag_dir / f"{bag_dir.name}.mcap").rename(path)
        shutil.rmtree(bag_dir)
    return RecordStats(path=path, duration_s=end, counts=counts)
