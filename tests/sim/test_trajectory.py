"""The robot's motion (workers/sim/trajectory.py): timing, turns, and the base on the surface."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from workers.sim.scene import Scene, paper_arena, parse_scene
from workers.sim.terrain import NO_RAMP, Terrain
from workers.sim.trajectory import Trajectory

F64 = npt.NDArray[np.float64]


def make(ramps: list[dict[str, Any]], waypoints: list[list[float]], **traj: Any) -> Scene:
    return parse_scene(
        {
            "name": "t",
            "resolution": 0.25,
            "bounds": [[-5.0, -5.0], [15.0, 15.0]],
            "ground": {"material": "concrete"},
            "materials": {"concrete": {"friction": 0.75}, "rubber": {"friction": 0.8}},
            "ramps": ramps,
            "trajectory": {"speed": 0.5, "sensor_height": 0.8, "waypoints": waypoints, **traj},
        }
    )


def ramp(yaw: float, slope: float = 16.15) -> dict[str, Any]:
    return {"center": [5.0, 0.0], "length": 3.0, "width": 1.5, "yaw_deg": yaw,
            "slope_deg": slope, "material": "rubber"}  # fmt: skip


def trajectory(scene: Scene) -> Trajectory:
    return Trajectory(scene.trajectory, Terrain.from_scene(scene))


def pitch_roll(T: F64) -> tuple[float, float]:
    """Nose-up elevation of the base's x axis and left-side-up elevation of its y axis, rad."""
    return math.asin(T[2, 0]), math.asin(T[2, 1])


def assert_rigid(T: F64) -> None:
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


def test_base_on_a_ramp_driving_up() -> None:
    scene = make([ramp(0.0)], [[0.0, 0.0], [10.0, 0.0]])
    traj = trajectory(scene)
    slope = math.radians(16.15)
    assert traj.duration_s == pytest.approx(20.0)
    for x in (3.6, 5.0, 6.4):  # on the ramp: low edge at x = 3.5
        T = traj.pose_at(x / 0.5)
        assert_rigid(T)
        np.testing.assert_allclose(T[:2, 3], [x, 0.0], atol=1e-12)
        assert T[2, 3] == pytest.approx((x - 3.5) * math.tan(slope), abs=1e-12)
        pitch, roll = pitch_roll(T)
        assert pitch == pytest.approx(slope, abs=1e-12)
        assert roll == pytest.approx(0.0, abs=1e-12)
    for x in (1.0, 8.0):  # before and after: flat ground, level
        T = traj.pose_at(x / 0.5)
        assert T[2, 3] == 0.0
        np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-12)


def test_crossing_a_ramp_sideways_rolls() -> None:
    # The ramp rises along +y; driving along +x across it tilts the base's left side up.
    scene = make([ramp(90.0, 8.86)], [[0.0, 0.5], [10.0, 0.5]])
    T = trajectory(scene).pose_at(10.0)  # x = 5, y = 0.5: u = 0.5 along the ramp
    pitch, roll = pitch_roll(T)
    assert roll == pytest.approx(math.radians(8.86), abs=1e-12)
    assert pitch == pytest.approx(0.0, abs=1e-12)
    assert T[2, 3] == pytest.approx(2.0 * math.tan(math.radians(8.86)), abs=1e-12)


def test_turns_in_place() -> None:
    scene = make([], [[0.0, 0.0], [4.0, 0.0], [4.0, 3.0]], turn_rate_deg_s=60.0)
    traj = trajectory(scene)
    assert traj.duration_s == pytest.approx(8.0 + 1.5 + 6.0)
    assert traj.length_m == pytest.approx(7.0)
    x, y, yaw = traj.planar_at(8.75)  # half way through the 90 deg turn
    assert (x, y) == (4.0, 0.0)
    assert yaw == pytest.approx(math.pi / 4)
    assert traj.planar_at(9.5)[2] == pytest.approx(math.pi / 2)
    x, y, yaw = traj.planar_at(15.5)
    assert (x, y) == pytest.approx((4.0, 3.0))
    # A 270 deg heading change turns the short way: -90 deg.
    back = make([], [[0.0, 0.0], [4.0, 0.0], [4.0, -3.0]], turn_rate_deg_s=90.0)
    assert trajectory(back).duration_s == pytest.approx(8.0 + 1.0 + 6.0)
    with pytest.raises(ValueError, match=r"t must be in \[0, 15.500\] s"):
        traj.pose_at(16.0)
    with pytest.raises(ValueError, match="t must be in"):
        traj.pose_at(-0.5)


def test_paper_arena_path() -> None:
    scene = paper_arena()
    terrain = Terrain.from_scene(scene)
    traj = Trajectory(scene.trajectory, terrain)
    assert 60.0 <= traj.duration_s <= 120.0
    assert scene.trajectory.speed == 0.5
    ts = np.arange(0.0, traj.duration_s, 0.1)
    poses = np.array([traj.pose_at(float(t)) for t in ts])
    (x0, y0), (x1, y1) = scene.bounds
    assert ((poses[:, 0, 3] > x0) & (poses[:, 0, 3] < x1)).all()
    assert ((poses[:, 1, 3] > y0) & (poses[:, 1, 3] < y1)).all()
    under = terrain.ramp_at(poses[:, 0, 3], poses[:, 1, 3])
    climbed = {int(k) for k in np.unique(under) if k != NO_RAMP}
    # It drives across ramps, but only gentle ones (never up the 20.74 deg snow ramp).
    assert climbed
    assert all(scene.ramps[k].slope_deg < 10.0 for k in climbed)
    # On each climbed ramp, the base rests on the surface, pitched by the slope.
    for k in climbed:
        on = np.flatnonzero(under == k)
        for idx in on[[2, len(on) // 2, -3]]:
            T = poses[idx]
            assert T[2, 3] == pytest.approx(terrain.ramp_top_height(k, T[0, 3], T[1, 3]))
            assert pitch_roll(T)[0] == pytest.approx(math.radians(scene.ramps[k].slope_deg))
