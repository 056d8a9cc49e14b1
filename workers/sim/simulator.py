"""The time-stepped arena simulator: a scene, a path and two sensors, as a stream of events.

Pure: no sockets, threads or clocks. ``events()`` yields the sensor events
of a time range in time order (LiDAR before camera at equal times),
rendering each only when it is produced. Event ``seq`` of a stream happens
at ``t = seq / rate``; its noise comes from a generator seeded by
``(seed, stream, seq)``, so any sub-range renders the same frames as a full
run.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from workers.sim.raycast import Intrinsics, Wedges
from workers.sim.scene import Scene
from workers.sim.sensors import (
    CameraConfig,
    CameraRenderer,
    LidarConfig,
    LidarRenderer,
    camera_mount,
    lidar_mount,
)
from workers.sim.terrain import Terrain
from workers.sim.trajectory import Trajectory

__all__ = ["CameraFrame", "LidarScan", "OdomSample", "SensorEvent", "Simulator"]

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

_LIDAR, _CAMERA, _ODOM = 1, 2, 3  # stream ids: seed material and the tie-break order


def _frozen(a: npt.NDArray[np.generic]) -> None:
    a.flags.writeable = False


@dataclass(frozen=True, slots=True, kw_only=True)
class LidarScan:
    """One LiDAR revolution, taken from one pose.

    t: seconds from the start. points_sensor: ``(N, 3)`` float32, m, LiDAR
    frame (x forward, y left, z up); misses and out-of-range returns dropped.
    labels: ``(N,)`` int16 material id of each point (ground truth).
    T_w_l: 4x4 float64, LiDAR -> world. seq: scan number.
    """

    t: float
    points_sensor: F32
    labels: npt.NDArray[np.int16]
    T_w_l: F64
    seq: int

    @property
    def stamp_ns(self) -> int:
        return round(self.t * 1e9)


@dataclass(frozen=True, slots=True, kw_only=True)
class CameraFrame:
    """One RGB-D frame, depth registered to colour.

    t: seconds from the start. seq: frame number. rgb: ``(H, W, 3)`` uint8.
    depth: ``(H, W)`` float32 z-depth, m, 0 = no return. labels: ``(H, W)``
    int16 material id, -1 = no hit (ground truth, for simulated perception
    and metrics only). T_w_c: 4x4 float64, optical frame (x right, y down,
    z forward) -> world. intrinsics: ``(fx, fy, cx, cy, width, height)``.
    """

    t: float
    seq: int
    rgb: npt.NDArray[np.uint8]
    depth: F32
    labels: npt.NDArray[np.int16]
    T_w_c: F64
    intrinsics: Intrinsics

    @property
    def stamp_ns(self) -> int:
        return round(self.t * 1e9)


@dataclass(frozen=True, slots=True, kw_only=True)
class OdomSample:
    """Wheel odometry and the command at one instant (base frame: x forward, z up).

    t: seconds from the start. seq: sample number. v_wheel: the forward speed
    the wheel speeds imply, m/s (with noise; on a traction drive it differs
    from the true speed by the slip). v_cmd: the commanded forward speed, m/s.
    w: the yaw rate, rad/s (commanded and odometry alike: turns are kinematic).
    """

    t: float
    seq: int
    v_wheel: float
    v_cmd: float
    w: float

    @property
    def stamp_ns(self) -> int:
        return round(self.t * 1e9)


SensorEvent = LidarScan | CameraFrame | OdomSample


def _check_rate(name: str, rate: float | None) -> None:
    if rate is not None and not (math.isfinite(rate) and rate > 0):
        msg = f"{name} must be > 0 Hz (or None to disable the sensor), got {rate!r}"
        raise ValueError(msg)


class Simulator:
    """The arena: a robot following the scene's trajectory with an RGB-D camera and a LiDAR.

    Args:
        scene: a validated scene.
        seed: noise seed; the same seed gives the same events.
        camera, lidar: sensor configurations (defaults: D455-like, OS1-128-like).
        camera_rate_hz, lidar_rate_hz: event rates; None disables that sensor.
        odom_rate_hz: wheel odometry (and command) rate; None (default): none.
    """

    def __init__(
        self,
        scene: Scene,
        *,
        seed: int = 0,
        camera: CameraConfig | None = None,
        lidar: LidarConfig | None = None,
        camera_rate_hz: float | None = 10.0,
        lidar_rate_hz: float | None = 10.0,
        odom_rate_hz: float | None = None,
    ) -> None:
        _check_rate("camera_rate_hz", camera_rate_hz)
        _check_rate("lidar_rate_hz", lidar_rate_hz)
        _check_rate("odom_rate_hz", odom_rate_hz)
        self.odom_rate_hz = odom_rate_hz
        self.scene = scene
        self.seed = int(seed)
        self.camera = CameraConfig() if camera is None else camera
        self.lidar = LidarConfig() if lidar is None else lidar
        self.camera_rate_hz = camera_rate_hz
        self.lidar_rate_hz = lidar_rate_hz
        self.terrain = Terrain.from_scene(scene)
        self.wedges = Wedges.from_terrain(self.terrain)
        self.trajectory = Trajectory(
            scene.trajectory, self.terrain, frictions=scene.frictions, seed=self.seed
        )
        h = scene.trajectory.sensor_height
        self.T_base_c: F64 = camera_mount(self.camera, h)
        self.T_base_l: F64 = lidar_mount(self.lidar, h)
        self._camera = CameraRenderer(self.wedges, scene.colors, self.camera)
        self._lidar = LidarRenderer(self.wedges, self.lidar)

    @property
    def duration_s(self) -> float:
        return self.trajectory.duration_s

    @property
    def intrinsics(self) -> Intrinsics:
        return self.camera.intrinsics

    def pose_at(self, t: float) -> F64:
        """``T_w_base`` at ``t`` s: robot base (x fwd, y left, z up, on the surface) -> world."""
        return self.trajectory.pose_at(t)

    def camera_pose_at(self, t: float) -> F64:
        """``T_w_c`` at ``t`` s (optical frame -> world)."""
        out: F64 = self.pose_at(t) @ self.T_base_c
        return out

    def lidar_pose_at(self, t: float) -> F64:
        """``T_w_l`` at ``t`` s (LiDAR frame -> world)."""
        out: F64 = self.pose_at(t) @ self.T_base_l
        return out

    def _count(self, rate: float | None) -> int:
        if rate is None:
            return 0
        return math.floor(self.duration_s * rate + 1e-9) + 1

    @property
    def n_camera_frames(self) -> int:
        return self._count(self.camera_rate_hz)

    @property
    def n_lidar_scans(self) -> int:
        return self._count(self.lidar_rate_hz)

    def _rng(self, stream: int, seq: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, stream, seq])

    def camera_frame(self, seq: int) -> CameraFrame:
        """Render camera frame ``seq`` (at ``seq / camera_rate_hz`` s)."""
        if self.camera_rate_hz is None or not 0 <= seq < self.n_camera_frames:
            msg = f"camera frame seq must be in [0, {self.n_camera_frames}), got {seq}"
            raise ValueError(msg)
        t = seq / self.camera_rate_hz
        T_w_c = self.camera_pose_at(t)
        img = self._camera.render(T_w_c, self._rng(_CAMERA, seq))
        for a in (img.rgb, img.depth, img.labels, T_w_c):
            _frozen(a)
        return CameraFrame(
            t=t, seq=seq, rgb=img.rgb, depth=img.depth, labels=img.labels, T_w_c=T_w_c,
            intrinsics=self.intrinsics,
        )  # fmt: skip

    @property
    def n_odom_samples(self) -> int:
        return self._count(self.odom_rate_hz)

    def odom_sample(self, seq: int) -> OdomSample:
        """Odometry sample ``seq`` (at ``seq / odom_rate_hz`` s)."""
        if self.odom_rate_hz is None or not 0 <= seq < self.n_odom_samples:
            msg = f"odometry seq must be in [0, {self.n_odom_samples}), got {seq}"
            raise ValueError(msg)
        t = seq / self.odom_rate_hz
        v_wheel, v_cmd, w = self.trajectory.odometry_at(t)
        return OdomSample(t=t, seq=seq, v_wheel=v_wheel, v_cmd=v_cmd, w=w)

    def lidar_scan(self, seq: int) -> LidarScan:
        """Render LiDAR scan ``seq`` (at ``seq / lidar_rate_hz`` s)."""
        if self.lidar_rate_hz is None or not 0 <= seq < self.n_lidar_scans:
            msg = f"lidar scan seq must be in [0, {self.n_lidar_scans}), got {seq}"
            raise ValueError(msg)
        t = seq / self.lidar_rate_hz
        T_w_l = self.lidar_pose_at(t)
        pts, labels, _ = self._lidar.render(T_w_l, self._rng(_LIDAR, seq))
        for a in (pts, labels, T_w_l):
            _frozen(a)
        return LidarScan(t=t, points_sensor=pts, labels=labels, T_w_l=T_w_l, seq=seq)

    def events(self, t0: float = 0.0, t1: float | None = None) -> Iterator[SensorEvent]:
        """Sensor events with ``t0 <= t < t1`` (``t1=None``: to the end, inclusive), in
        time order, LiDAR first at equal times (then camera, then odometry). Each is
        rendered when it is yielded."""
        streams: list[tuple[int, float | None, int]] = [
            (_LIDAR, self.lidar_rate_hz, self.n_lidar_scans),
            (_CAMERA, self.camera_rate_hz, self.n_camera_frames),
            (_ODOM, self.odom_rate_hz, self.n_odom_samples),
        ]
        queue: list[tuple[float, int, int]] = []
        for stream, rate, n in streams:
            if rate is None:
                continue
            first = max(0, math.ceil(t0 * rate - 1e-9))
            times = (seq / rate for seq in range(first, n))
            queue.extend(
                (t, stream, seq) for seq, t in enumerate(times, start=first) if t1 is None or t < t1
            )
        heapq.heapify(queue)
        while queue:
            _, stream, seq = heapq.heappop(queue)
            if stream == _LIDAR:
                yield self.lidar_scan(seq)
            elif stream == _CAMERA:
                yield self.camera_frame(seq)
            else:
                yield self.odom_sample(seq)
