"""The analytic surface (workers/sim/terrain.py)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from workers.sim.scene import parse_scene
from workers.sim.terrain import NO_RAMP, Terrain


def scene_with(ramps: list[dict[str, Any]]) -> Any:
    return parse_scene(
        {
            "name": "t",
            "resolution": 0.25,
            "bounds": [[-10.0, -10.0], [10.0, 10.0]],
            "ground": {"material": "concrete"},
            "materials": {"concrete": {"friction": 0.75}, "snow": {"friction": 0.2}},
            "ramps": ramps,
            "trajectory": {"speed": 0.5, "sensor_height": 0.8, "waypoints": [[0, 0], [1, 0]]},
        }
    )


RAMP = {"center": [1.0, 2.0], "length": 3.0, "width": 1.5, "yaw_deg": 30.0,
        "slope_deg": 16.15, "material": "snow"}  # fmt: skip


def local_to_world(
    u: float, v: float, yaw_deg: float, c: tuple[float, float]
) -> tuple[float, float]:
    a = math.radians(yaw_deg)
    return c[0] + u * math.cos(a) - v * math.sin(a), c[1] + u * math.sin(a) + v * math.cos(a)


@settings(max_examples=60, deadline=None)
@given(
    u=st.floats(-1.49, 1.49),
    v=st.floats(-0.74, 0.74),
    yaw=st.floats(-180, 180),
    slope=st.floats(1.0, 60.0),
)
def test_top_face_is_analytic(u: float, v: float, yaw: float, slope: float) -> None:
    terrain = Terrain.from_scene(scene_with([dict(RAMP, yaw_deg=yaw, slope_deg=slope)]))
    x, y = local_to_world(u, v, yaw, (1.0, 2.0))
    s = terrain.surface(np.array([x]), np.array([y]))
    a = math.radians(slope)
    assert s.z[0] == pytest.approx((u + 1.5) * math.tan(a), abs=1e-9)
    assert s.alpha[0] == a  # exactly the scene's value
    assert s.material[0] == 1
    assert s.ramp[0] == 0
    # The normal is perpendicular to the ascent direction's slope line and to the ramp's width.
    up = np.array([math.cos(math.radians(yaw)) * math.cos(a),
                   math.sin(math.radians(yaw)) * math.cos(a), math.sin(a)])  # fmt: skip
    np.testing.assert_allclose(s.normal[0] @ up, 0.0, atol=1e-12)
    assert s.normal[0, 2] == pytest.approx(math.cos(a))


def test_outside_is_ground_and_boundary_is_ramp() -> None:
    terrain = Terrain.from_scene(scene_with([dict(RAMP, yaw_deg=0.0)]))
    # Just outside each side, and far away: the ground.
    xs = np.array([1.0 + 1.51, 1.0 - 1.51, 1.0, 1.0, 8.0])
    ys = np.array([2.0, 2.0, 2.0 + 0.76, 2.0 - 0.76, -8.0])
    s = terrain.surface(xs, ys)
    assert (s.z == 0).all()
    assert (s.alpha == 0).all()
    assert (s.ramp == NO_RAMP).all()
    assert (s.material == 0).all()
    np.testing.assert_array_equal(s.normal, np.tile([0.0, 0.0, 1.0], (5, 1)))
    # The high edge belongs to the ramp (the top, not the foot of the vertical face).
    hi = terrain.surface(np.array([2.5]), np.array([2.0]))
    assert hi.ramp[0] == 0
    assert hi.z[0] == pytest.approx(3.0 * math.tan(math.radians(16.15)))


def test_shapes_and_ramp_heights() -> None:
    terrain = Terrain.from_scene(scene_with([RAMP, dict(RAMP, center=[-5.0, -5.0])]))
    x, y = np.meshgrid(np.linspace(-9, 9, 7), np.linspace(-9, 9, 5))
    s = terrain.surface(x, y)
    assert s.z.shape == (5, 7)
    assert s.normal.shape == (5, 7, 3)
    np.testing.assert_allclose(np.linalg.norm(s.normal, axis=-1), 1.0)
    np.testing.assert_allclose(terrain.ramp_height, 3.0 * math.tan(math.radians(16.15)))
    np.testing.assert_array_equal(terrain.height(x, y), s.z)


def test_no_ramps() -> None:
    terrain = Terrain.from_scene(scene_with([]))
    s = terrain.surface(np.array([0.0, 1.0]), np.array([0.0, 2.0]))
    assert (s.z == 0).all()
    assert (s.ramp == NO_RAMP).all()
