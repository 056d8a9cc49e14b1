"""Simulated sensors: an RGB-D camera (D455-like) and a spinning 128-beam LiDAR (OS1-128-like).

Renderers are pure: geometry, a pose and a numpy ``Generator`` in, arrays
out. The same pose and generator state give the same frame.

Camera mount: the optical frame (x right, y down, z forward) sits
``forward`` m ahead of the robot base and ``sensor_height + height_offset``
m above it, pitched down by ``pitch_deg``. LiDAR mount: x forward, y left,
z up, level with the base, ``lidar.height_offset`` m above the camera height.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from workers.sim.raycast import (
    FACE_NONE,
    Intrinsics,
    RayHits,
    Wedges,
    camera_grid,
    cast_camera,
    cast_lidar,
    lidar_rays,
)

__all__ = [
    "CameraConfig",
    "CameraRenderer",
    "LidarConfig",
    "LidarRenderer",
    "RGBDImage",
    "camera_mount",
    "lidar_mount",
    "texture_noise",
]

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

SKY_RGB = (186, 206, 235)
# Light from above and slightly behind the +x/+y quadrant: ramps' slopes and
# vertical faces shade differently from the ground, as under a real sky.
_SUN = np.array([0.35, 0.25, 0.90]) / np.linalg.norm([0.35, 0.25, 0.90])
_AMBIENT = 0.55
_TEXTURE_MAX_DEPTH = 1000.0  # m


def _check(cond: bool, name: str, problem: str, value: object) -> None:
    if not cond:
        msg = f"{name}: {problem}, got {value!r}"
        raise ValueError(msg)


@dataclass(frozen=True, slots=True, kw_only=True)
class CameraConfig:
    """An RGB-D camera, depth registered to colour (one set of intrinsics).

    width, height: pixels. fx, fy, cx, cy: pixels (cx, cy default to the
    image centre). pitch_deg: downward tilt from the base's x-y plane.
    forward: m ahead of the base origin. height_offset: m above
    ``trajectory.sensor_height``. min_range, max_range: valid z-depth, m
    (outside: 0, no return). depth_noise: ``k`` of the depth noise
    ``sigma = k z^2`` (1/m; D455: ~0.002 for 0.08 px subpixel disparity, 95 mm
    baseline, fx 428). texture: relative amplitude of the colour texture.
    """

    width: int = 848
    height: int = 480
    fx: float = 428.0
    fy: float = 428.0
    cx: float | None = None
    cy: float | None = None
    pitch_deg: float = 25.0
    forward: float = 0.25
    height_offset: float = 0.0
    min_range: float = 0.4
    max_range: float = 12.0
    depth_noise: float = 0.002
    texture: float = 0.12

    def __post_init__(self) -> None:
        _check(self.width > 0 and self.height > 0, "CameraConfig.width/height", "must be > 0",
               (self.width, self.height))  # fmt: skip
        for name in ("fx", "fy"):
            v = getattr(self, name)
            _check(math.isfinite(v) and v > 0, f"CameraConfig.{name}", "must be > 0", v)
        _check(-90.0 < self.pitch_deg < 90.0, "CameraConfig.pitch_deg", "must be in (-90, 90)",
               self.pitch_deg)  # fmt: skip
        _check(0.0 <= self.min_range < self.max_range, "CameraConfig.min_range/max_range",
               "need 0 <= min_range < max_range", (self.min_range, self.max_range))  # fmt: skip
        _check(self.depth_noise >= 0, "CameraConfig.depth_noise", "must be >= 0",
               self.depth_noise)  # fmt: skip
        _check(0.0 <= self.texture < 1.0, "CameraConfig.texture", "must be in [0, 1)",
               self.texture)  # fmt: skip

    @property
    def intrinsics(self) -> Intrinsics:
        cx = self.width / 2 if self.cx is None else self.cx
        cy = self.height / 2 if self.cy is None else self.cy
        return Intrinsics(self.fx, self.fy, cx, cy, self.width, self.height)


@dataclass(frozen=True, slots=True, kw_only=True)
class LidarConfig:
    """A spinning multi-beam LiDAR, one scan per revolution from one pose.

    beams: rows, evenly spaced over ``vfov_deg`` (min, max elevation).
    columns: azimuth steps per revolution, column ``j`` at ``360 j / columns``
    deg counter-clockwise from the sensor's +x. min_range, max_range: m
    (outside: dropped). range_noise: sigma of the range noise, m.
    forward: m ahead of the base origin. height_offset: m above the camera height.
    """

    beams: int = 128
    columns: int = 1024
    vfov_deg: tuple[float, float] = (-22.5, 22.5)
    min_range: float = 0.3
    max_range: float = 60.0
    range_noise: float = 0.01
    forward: float = 0.0
    height_offset: float = 0.3

    def __post_init__(self) -> None:
        _check(self.beams >= 1 and self.columns >= 8, "LidarConfig.beams/columns",
               "need beams >= 1 and columns >= 8", (self.beams, self.columns))  # fmt: skip
        lo, hi = self.vfov_deg
        _check(-90.0 < lo <= hi < 90.0 and (lo < hi or self.beams == 1), "LidarConfig.vfov_deg",
               "need -90 < min < max < 90", self.vfov_deg)  # fmt: skip
        _check(0.0 <= self.min_range < self.max_range, "LidarConfig.min_range/max_range",
               "need 0 <= min_range < max_range", (self.min_range, self.max_range))  # fmt: skip
        _check(self.range_noise >= 0, "LidarConfig.range_noise", "must be >= 0",
               self.range_noise)  # fmt: skip

    def elevation(self) -> F64:
        """``(beams,)`` beam elevations, rad, ascending."""
        lo, hi = self.vfov_deg
        return np.radians(np.linspace(lo, hi, self.beams))

    def azimuth(self) -> F64:
        """``(columns,)`` column azimuths, rad, in [0, 2 pi)."""
        return 2 * np.pi * np.arange(self.columns) / self.columns


def camera_mount(cfg: CameraConfig, sensor_height: float) -> F64:
    """``T_base_c``: the camera optical frame in the robot base frame (x fwd, y left, z up)."""
    p = math.radians(cfg.pitch_deg)
    x_b, z_b = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    zc = math.cos(p) * x_b - math.sin(p) * z_b  # forward, tilted down
    yc = -math.sin(p) * x_b - math.cos(p) * z_b  # image down
    xc = np.cross(yc, zc)  # image right = base -y
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = xc, yc, zc
    T[:3, 3] = [cfg.forward, 0.0, sensor_height + cfg.height_offset]
    return T


def lidar_mount(cfg: LidarConfig, sensor_height: float) -> F64:
    """``T_base_l``: the LiDAR frame (x fwd, y left, z up) in the robot base frame."""
    T = np.eye(4)
    T[:3, 3] = [cfg.forward, 0.0, sensor_height + cfg.height_offset]
    return T


def _hash3(
    ix: npt.NDArray[np.int32], iy: npt.NDArray[np.int32], iz: npt.NDArray[np.int32]
) -> npt.NDArray[np.uint32]:
    """A well-mixed 32-bit hash of integer lattice points (wrapping uint32 arithmetic)."""
    h = ix.view(np.uint32) * np.uint32(0x8DA6B343)
    h ^= iy.view(np.uint32) * np.uint32(0xD8163841)
    h ^= iz.view(np.uint32) * np.uint32(0xCB1AB31F)
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x7FEB352D)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x846CA68B)
    h ^= h >> np.uint32(16)
    return h


def _texture(x: F32, y: F32, z: F32) -> F32:
    out = np.zeros(x.shape, dtype=np.float32)
    for cell, weight in ((0.10, 0.6), (0.02, 0.4)):
        inv = np.float32(1.0 / cell)
        h = _hash3(*(np.floor(c * inv).astype(np.int32) for c in (x, y, z)))
        out += np.float32(weight / 2**23) * (h >> np.uint32(8)).astype(np.float32)
    out -= np.float32(1.0)
    return out


def texture_noise(points_w: F32) -> F32:
    """Deterministic texture in [-1, 1) of world points ``S + (3,)`` (m) -> ``S``: the
    same spot looks the same from any pose. Two octaves of lattice noise, 10 cm and 2 cm."""
    p = np.asarray(points_w, dtype=np.float32)
    return _texture(p[..., 0], p[..., 1], p[..., 2])


@dataclass(frozen=True, slots=True, kw_only=True)
class RGBDImage:
    """One rendered camera frame.

    rgb: ``(H, W, 3)`` uint8. depth: ``(H, W)`` float32 z-depth, m, 0 = no return.
    labels: ``(H, W)`` int16 material id, -1 = no hit. hits: the raw ray hits.
    """

    rgb: npt.NDArray[np.uint8]
    depth: F32
    labels: npt.NDArray[np.int16]
    hits: RayHits


@dataclass(frozen=True, slots=True)
class CameraRenderer:
    """Renders RGB, depth and labels of a camera in a world of wedges."""

    wedges: Wedges
    colors: npt.NDArray[np.uint8]
    cfg: CameraConfig
    _palette: F32 = field(init=False, repr=False)
    _shade: F32 = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.colors.ndim != 2 or self.colors.shape[1] != 3:
            msg = f"colors must be (K, 3) uint8, got shape {self.colors.shape}"
            raise ValueError(msg)
        palette = np.concatenate([self.colors, [SKY_RGB]]).astype(np.float32)
        object.__setattr__(self, "_palette", palette)
        normals = self.wedges.face_normals()
        shade = _AMBIENT + (1 - _AMBIENT) * np.clip(normals @ _SUN, 0.0, 1.0)
        object.__setattr__(self, "_shade", shade.astype(np.float32))

    def render(self, T_w_c: F64, rng: np.random.Generator) -> RGBDImage:
        """Render from optical-frame pose ``T_w_c`` (4x4, optical -> world)."""
        cfg = self.cfg
        hits = cast_camera(self.wedges, T_w_c, cfg.intrinsics)
        hit = hits.face != FACE_NONE
        z = np.where(hit, hits.t, np.float32(0.0)).astype(np.float32)

        # Colour: material base x Lambert shading x texture at the world hit point.
        # Misses have material -1, which indexes the sky row appended to the table.
        grid = camera_grid(T_w_c, cfg.intrinsics)
        o = T_w_c[:3, 3]
        # Rays grazing the ground reach it kilometres away; clamp before the texture
        # lattice's int32 cast (the texture there is sub-pixel anyway).
        zt = np.minimum(z, np.float32(_TEXTURE_MAX_DEPTH))
        px, py, pz = (np.float32(o[a]) + zt * grid.component(a) for a in range(3))
        gain = self._shade[hits.normal_row()]
        gain *= np.float32(1.0) + np.float32(cfg.texture) * _texture(px, py, pz)
        gain[~hit] = 1.0
        lin = self._palette[hits.material]
        lin *= gain[..., None]
        rgb = np.clip(lin, 0.0, 255.0, out=lin).astype(np.uint8)

        depth = z
        if cfg.depth_noise > 0:
            noise = rng.standard_normal(z.shape, dtype=np.float32)
            depth = z + np.float32(cfg.depth_noise) * z * z * noise
        valid = hit & (depth >= cfg.min_range) & (depth <= cfg.max_range)
        depth = np.where(valid, depth, np.float32(0.0)).astype(np.float32)
        return RGBDImage(rgb=rgb, depth=depth, labels=hits.material, hits=hits)


@dataclass(frozen=True, slots=True)
class LidarRenderer:
    """Renders a LiDAR scan (sensor-frame points and their labels) in a world of wedges."""

    wedges: Wedges
    cfg: LidarConfig
    _rays: F32 = field(init=False, repr=False)
    _elevation: F64 = field(init=False, repr=False)
    _azimuth: F64 = field(init=False, repr=False)

    def __post_init__(self) -> None:
        el, az = self.cfg.elevation(), self.cfg.azimuth()
        object.__setattr__(self, "_elevation", el)
        object.__setattr__(self, "_azimuth", az)
        object.__setattr__(self, "_rays", lidar_rays(el, az))

    def cast(self, T_w_l: F64) -> RayHits:
        """The noise-free ``(beams, columns)`` hits from pose ``T_w_l``."""
        return cast_lidar(self.wedges, T_w_l, self._elevation, self._azimuth)

    def render(
        self, T_w_l: F64, rng: np.random.Generator
    ) -> tuple[F32, npt.NDArray[np.int16], RayHits]:
        """Points ``(N, 3)`` float32 in the sensor frame (m), their labels ``(N,)``
        int16 and the raw hits. Misses and returns outside the range are dropped;
        points are in beam-major, column-minor order."""
        cfg = self.cfg
        hits = self.cast(T_w_l)
        r = hits.t
        if cfg.range_noise > 0:
            r = r + np.float32(cfg.range_noise) * rng.standard_normal(r.shape, dtype=np.float32)
        keep = (hits.face != FACE_NONE) & (r >= cfg.min_range) & (r <= cfg.max_range)
        pts = (self._rays[keep] * r[keep][:, None]).astype(np.float32)
        return pts, hits.material[keep], hits
