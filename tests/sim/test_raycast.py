"""Ray casting (workers/sim/raycast.py): analytic hits, and the fast kernels against the
reference on whole frames and scans."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from workers.sim.raycast import (
    FACE_GROUND,
    FACE_HIGH,
    FACE_NONE,
    FACE_RIGHT,
    FACE_TOP,
    Intrinsics,
    RayHits,
    Wedges,
    cast_camera,
    cast_lidar,
    cast_rays_reference,
    lidar_rays,
)
from workers.sim.scene import paper_arena, parse_scene
from workers.sim.sensors import CameraConfig, LidarConfig
from workers.sim.terrain import Terrain

F64 = npt.NDArray[np.float64]

YAW, SLOPE, CENTER, L, W = 30.0, 16.15, (1.0, 2.0), 3.0, 1.5


def one_ramp() -> Wedges:
    scene = parse_scene(
        {
            "name": "one",
            "resolution": 0.25,
            "bounds": [[-10.0, -10.0], [10.0, 10.0]],
            "ground": {"material": "concrete"},
            "materials": {"concrete": {"friction": 0.75}, "snow": {"friction": 0.2}},
            "ramps": [
                {
                    "center": list(CENTER),
                    "length": L,
                    "width": W,
                    "yaw_deg": YAW,
                    "slope_deg": SLOPE,
                    "material": "snow",
                }
            ],
            "trajectory": {"speed": 0.5, "sensor_height": 0.8, "waypoints": [[0, 0], [1, 0]]},
        }
    )
    return Wedges.from_terrain(Terrain.from_scene(scene))


def ramp_point(u: float, v: float, z: float) -> F64:
    """World point at ramp-local (u, v) and height z."""
    a = math.radians(YAW)
    eu, ev = np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])
    xy = np.array(CENTER) + u * eu + v * ev
    return np.array([xy[0], xy[1], z])


def look_along(origin: F64, d: F64) -> F64:
    """T_w_c of an optical frame at ``origin`` whose z axis is ``d``."""
    z = d / np.linalg.norm(d)
    helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, helper)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, origin
    return T


def check_all_kernels(wedges: Wedges, target: F64, d: F64, face: int, dist: float = 4.0) -> None:
    """A ray along unit ``d`` that should hit ``target`` on ``face``: reference, camera, LiDAR."""
    d = d / np.linalg.norm(d)
    origin = target - dist * d
    ref = cast_rays_reference(wedges, origin, d[None, :])
    assert ref.face[0] == face
    assert ref.material[0] == 1
    assert ref.ramp[0] == 0
    np.testing.assert_allclose(origin + ref.t[0] * d, target, atol=1e-9)

    # Camera: the centre pixel of an odd-sized image looks along the optical axis.
    cam = Intrinsics(fx=40.0, fy=40.0, cx=10.0, cy=10.0, width=21, height=21)
    hits = cast_camera(wedges, look_along(origin, d), cam)
    assert hits.face[10, 10] == face
    assert hits.material[10, 10] == 1
    assert hits.t[10, 10] == pytest.approx(dist, rel=1e-5)  # depth along the axis

    # LiDAR: level, turned so column 0 looks along d's azimuth; the middle beam has d's elevation.
    el = math.asin(d[2])
    elevation = np.array([el - 0.01, el, el + 0.01])
    azimuth = 2 * np.pi * np.arange(64) / 64
    yaw = math.atan2(d[1], d[0])
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:3, 3] = origin
    lh = cast_lidar(wedges, T, elevation, azimuth)
    assert lh.face[1, 0] == face
    assert lh.t[1, 0] == pytest.approx(dist, rel=1e-5)


def test_hits_top_face_at_the_analytic_point() -> None:
    w = one_ramp()
    u, v = 0.4, -0.2
    target = ramp_point(u, v, (u + L / 2) * math.tan(math.radians(SLOPE)))
    check_all_kernels(w, target, np.array([0.3, -0.5, -1.0]), FACE_TOP)
    check_all_kernels(w, target, np.array([0.0, 0.0, -1.0]), FACE_TOP, dist=2.0)


def test_hits_vertical_faces_at_the_analytic_point() -> None:
    w = one_ramp()
    a = math.radians(YAW)
    eu = np.array([math.cos(a), math.sin(a), 0.0])
    ev = np.array([-math.sin(a), math.cos(a), 0.0])
    # The high end (u = L/2), from beyond it, level and a little oblique.
    check_all_kernels(w, ramp_point(L / 2, 0.3, 0.4), -eu + 0.3 * ev, FACE_HIGH)
    # The right side (v = -W/2), from outside it, slightly downward.
    down = np.array([0.0, 0.0, -0.1])
    check_all_kernels(w, ramp_point(0.5, -W / 2, 0.3), ev + 0.2 * eu + down, FACE_RIGHT)


def test_misses_and_ground() -> None:
    w = one_ramp()
    o = np.array([-5.0, -5.0, 1.0])
    dirs = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, -0.5]])
    ref = cast_rays_reference(w, o, dirs)
    assert ref.face.tolist() == [FACE_NONE, FACE_NONE, FACE_GROUND, FACE_GROUND]
    assert np.isinf(ref.t[:2]).all()
    np.testing.assert_allclose(ref.t[2:], [1.0, 2.0])
    assert ref.material.tolist() == [-1, -1, 0, 0]
    # From inside the wedge nothing of it is seen, only the ground below.
    inside = ramp_point(1.0, 0.0, 0.1)
    hit = cast_rays_reference(w, inside, np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]))
    assert hit.face.tolist() == [FACE_GROUND, FACE_NONE]


def rotation(yaw: float, pitch: float, roll: float) -> F64:
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    out: F64 = Rz @ Ry @ Rx
    return out


def assert_same(fast: RayHits, ref: RayHits) -> None:
    np.testing.assert_array_equal(fast.face, ref.face)
    np.testing.assert_array_equal(fast.material, ref.material)
    np.testing.assert_array_equal(fast.ramp, ref.ramp)
    near = np.isfinite(ref.t) & (ref.t < 100.0)
    # float32 against float64: relative, and only where a sensor could see (< 100 m).
    np.testing.assert_allclose(fast.t[near], ref.t[near], rtol=1e-4)
    assert np.array_equal(np.isfinite(fast.t), np.isfinite(ref.t))


ARENA = paper_arena()
WEDGES = Wedges.from_terrain(Terrain.from_scene(ARENA))
SMALL_CAM = CameraConfig(width=212, height=120, fx=107.0, fy=107.0).intrinsics
SMALL_LIDAR = LidarConfig(beams=32, columns=256)


@settings(max_examples=40, deadline=None)
@given(
    position=st.tuples(st.floats(-2.0, 22.0), st.floats(-2.0, 14.0), st.floats(0.05, 2.5)),
    angles=st.tuples(
        st.floats(-math.pi, math.pi), st.floats(-1.5, 1.5), st.floats(-math.pi, math.pi)
    ),
)
def test_fast_kernels_match_reference(
    position: tuple[float, float, float], angles: tuple[float, float, float]
) -> None:
    """Any pose in the arena (above, beside or over ramps, axis-aligned or not): the
    culled float32 kernels see exactly what the float64 every-ray-against-every-wedge
    reference sees."""
    T = np.eye(4)
    T[:3, :3] = rotation(*angles)
    T[:3, 3] = position
    fast = cast_camera(WEDGES, T, SMALL_CAM)
    assert_same(fast, cast_rays_reference(WEDGES, T[:3, 3], SMALL_CAM.rays() @ T[:3, :3].T))
    el, az = SMALL_LIDAR.elevation(), SMALL_LIDAR.azimuth()
    fast_l = cast_lidar(WEDGES, T, el, az)
    ref_l = cast_rays_reference(WEDGES, T[:3, 3], lidar_rays(el, az) @ T[:3, :3].T)
    assert_same(fast_l, ref_l)


@pytest.mark.parametrize("t", [4.0, 26.0, 64.0])
def test_fast_camera_matches_reference_on_the_path(t: float) -> None:
    """Full-size frames from the paper arena's trajectory (t = 64 s is on a ramp)."""
    from workers.sim.simulator import Simulator

    sim = Simulator(ARENA)
    T = sim.camera_pose_at(t)
    cam = sim.intrinsics
    fast = cast_camera(WEDGES, T, cam)
    assert_same(fast, cast_rays_reference(WEDGES, T[:3, 3], cam.rays() @ T[:3, :3].T))
    seen: set[Any] = set(np.unique(fast.ramp).tolist())
    assert len(seen) >= 2  # the frame shows at least one ramp
