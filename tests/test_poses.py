"""PoseBuffer: chained lookups, interpolation, misses, bounded history."""

from __future__ import annotations

import numpy as np
import pytest

from service.poses import PoseBuffer, matrix_from_quat, quat_from_matrix


def _pose(x: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[0, 3] = x
    return T


def test_quaternion_round_trip() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = matrix_from_quat(q)
        q2 = quat_from_matrix(R)
        assert np.allclose(matrix_from_quat(q2), R, atol=1e-12)


def test_chained_lookup_interpolates_between_samples() -> None:
    buf = PoseBuffer(tolerance_s=0.05)
    buf.add("map", "base", 0, _pose(0.0, 0.0))
    buf.add("map", "base", 100_000_000, _pose(1.0, 0.2))
    ext = np.eye(4)
    ext[2, 3] = 0.8
    buf.add("base", "lidar", 0, ext, static=True)
    T = buf.lookup("map", "lidar", 50_000_000)
    assert T is not None
    assert T[0, 3] == pytest.approx(0.5)
    assert T[2, 3] == pytest.approx(0.8)
    yaw = np.arctan2(T[1, 0], T[0, 0])
    assert yaw == pytest.approx(0.1)


def test_miss_when_far_from_every_sample() -> None:
    buf = PoseBuffer(tolerance_s=0.05)
    buf.add("map", "base", 0, _pose(0.0, 0.0))
    buf.add("map", "base", 1_000_000_000, _pose(1.0, 0.0))
    assert buf.lookup("map", "base", 500_000_000) is None
    assert buf.lookup("map", "base", 2_000_000_000) is None
    assert buf.lookup("map", "unknown", 0) is None
    assert buf.misses == 3
    assert buf.lookup("map", "base", 1_020_000_000) is not None


def test_history_is_bounded() -> None:
    buf = PoseBuffer(horizon_s=1.0)
    for k in range(100):
        buf.add("map", "base", k * 100_000_000, _pose(k, 0.0))
    assert buf.lookup("map", "base", 0) is None
    assert buf.lookup("map", "base", 99 * 100_000_000) is not None


def test_rejects_non_finite_transforms() -> None:
    buf = PoseBuffer()
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="finite 4x4"):
        buf.add("map", "base", 0, bad)
