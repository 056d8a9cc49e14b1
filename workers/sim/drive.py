"""A synthetic long drive: analytic terrain (hills and ramps), a path, LiDAR scans.

For scaling tests and ``travmap bench map``: kilometres of LiDAR-only data
cheaply, without the arena's ray caster. The terrain is a height field
``z = height(x, y)`` (m, world frame, z up): rolling hills plus a 10 deg
ramp up to a 2 m plateau and back down every 300 m along x. The path runs
along +x with a gentle +-15 m weave in y. Each scan is a spinning LiDAR
(``beams`` rings from -22.5 to +22.5 deg elevation, ``columns`` azimuths)
at ``sensor_height`` above the ground under the robot, level, facing along
the path; a beam's ground hit is found by a few fixed-point steps on the
height field (exact on a plane, within centimetres on these slopes), with
1 cm range noise. Up-looking beams and hits beyond ``max_range`` return
nothing (dropped, as a driver's no-return points are).

Pure numpy, deterministic for a given seed. Metres, radians.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["DriveParams", "DriveScan", "drive", "height", "path_xy"]

F64 = npt.NDArray[np.float64]

RAMP_PERIOD_M = 300.0
RAMP_START_M = 120.0
RAMP_RISE_M = 2.0
RAMP_SLOPE = math.tan(math.radians(10.0))
RAMP_TOP_M = 40.0
WEAVE_M = 15.0
WEAVE_PERIOD_M = 400.0


def height(x: npt.ArrayLike, y: npt.ArrayLike) -> F64:
    """Terrain height (m) at world (x, y) (m): hills plus periodic 10 deg ramps."""
    xa = np.asarray(x, dtype=np.float64)
    ya = np.asarray(y, dtype=np.float64)
    hills = 3.0 * np.sin(2 * np.pi * xa / 180.0) + 1.5 * np.cos(2 * np.pi * ya / 120.0 + xa / 90.0)
    s = np.mod(xa, RAMP_PERIOD_M) - RAMP_START_M
    run = RAMP_RISE_M / RAMP_SLOPE
    up = np.clip(s, 0.0, run) * RAMP_SLOPE
    down = np.clip(s - run - RAMP_TOP_M, 0.0, run) * RAMP_SLOPE
    return np.asarray(hills + up - down, dtype=np.float64)


def path_xy(s: float) -> tuple[float, float, float]:
    """Robot position (x, y) (m) and heading (rad) after ``s`` m along the path."""
    k = 2 * math.pi / WEAVE_PERIOD_M
    y = WEAVE_M * math.sin(k * s)
    return s, y, math.atan2(WEAVE_M * k * math.cos(k * s), 1.0)


@dataclass(frozen=True, kw_only=True, slots=True)
class DriveParams:
    """distance_m: path length; speed_mps and rate_hz set the spacing of scans."""

    distance_m: float = 2000.0
    speed_mps: float = 10.0
    rate_hz: float = 10.0
    beams: int = 128
    columns: int = 1024
    max_range: float = 20.0
    sensor_height: float = 1.7
    noise_m: float = 0.01
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("distance_m", "speed_mps", "rate_hz", "max_range", "sensor_height"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                msg = f"DriveParams.{name} must be a finite number > 0, got {v!r}"
                raise ValueError(msg)
        for name in ("beams", "columns"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 2):
                msg = f"DriveParams.{name} must be an int >= 2, got {v!r}"
                raise ValueError(msg)

    @property
    def step_m(self) -> float:
        return self.speed_mps / self.rate_hz

    @property
    def scans(self) -> int:
        return int(self.distance_m // self.step_m) + 1


@dataclass(frozen=True, slots=True)
class DriveScan:
    """One scan: points (N, 3) float32 in the sensor frame, ``T_w_s`` (4x4),
    the distance driven (m) and the stamp (s)."""

    points_s: npt.NDArray[np.float32]
    T_w_s: F64
    distance_m: float
    stamp_s: float


def _scan(p: DriveParams, s: float, rng: np.random.Generator) -> DriveScan:
    x0, y0, yaw = path_xy(s)
    z0 = float(height(x0, y0)) + p.sensor_height
    elev = np.radians(np.linspace(-22.5, 22.5, p.beams))
    elev = elev[elev < -1e-3]  # only down-looking beams can meet this terrain in range
    az = np.linspace(0.0, 2 * np.pi, p.columns, endpoint=False)
    te = np.tan(-elev)[:, None]  # drop per metre of horizontal distance
    ca, sa = np.cos(az + yaw)[None, :], np.sin(az + yaw)[None, :]
    rho = np.broadcast_to(p.sensor_height / te, (te.shape[0], az.size)).copy()
    for _ in range(4):  # fixed point: the ground under the current hit sets its depth
        g = height(x0 + rho * ca, y0 + rho * sa)
        rho = np.clip((z0 - g) / te, 0.05, 10 * p.max_range)
    r3 = rho * np.sqrt(1 + te**2) + rng.normal(0.0, p.noise_m, rho.shape)
    keep = r3 <= p.max_range
    hor = r3 / np.sqrt(1 + te**2)
    # Sensor frame: level, x along the heading.
    xs = (hor * np.cos(az)[None, :])[keep]
    ys = (hor * np.sin(az)[None, :])[keep]
    zs = (-hor * te)[keep]
    T = np.eye(4)
    c, sn = math.cos(yaw), math.sin(yaw)
    T[:2, :2] = ((c, -sn), (sn, c))
    T[:3, 3] = (x0, y0, z0)
    pts = np.column_stack([xs, ys, zs]).astype(np.float32)
    return DriveScan(points_s=pts, T_w_s=T, distance_m=s, stamp_s=s / p.speed_mps)


def drive(p: DriveParams) -> Iterator[DriveScan]:
    """The scans of the drive, in order (generated lazily)."""
    rng = np.random.default_rng(p.seed)
    for k in range(p.scans):
        yield _scan(p, k * p.step_m, rng)
