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


def test_jump_back_in_time_clears_the_buffer_and_is_counted(
    caplog: pytest.LogCaptureFixture,
) -> None:
    # A bag loop: 20 s of poses, then the stamps start over at 0.
    buf = PoseBuffer(horizon_s=10.0, tolerance_s=0.05, jump_back_s=1.0)
    ext = np.eye(4)
    buf.add("base", "lidar", 0, ext, static=True)
    for k in range(200):
        buf.add("map", "base", 1_000_000_000 + k * 100_000_000, _pose(k * 0.1, 0.0))
    assert buf.jumps == 0
    with caplog.at_level("WARNING"):
        for k in range(5):
            buf.add("map", "base", k * 100_000_000, _pose(50.0 + k, 0.0))
    assert buf.jumps == 1
    assert "jump back in time" in caplog.text
    # The new time line is usable at once (before the fix every new pose was pruned).
    T = buf.lookup("map", "lidar", 200_000_000)
    assert T is not None
    assert T[0, 3] == pytest.approx(52.0)
    # The old time line is gone: its stamps no longer resolve to the old poses.
    assert buf.lookup("map", "base", 15_000_000_000) is None
    # Static extrinsics survive the jump.
    assert buf.lookup("base", "lidar", 0) is not None


def test_small_out_of_order_steps_are_not_jumps() -> None:
    buf = PoseBuffer(jump_back_s=1.0)
    buf.add("map", "base", 2_000_000_000, _pose(2.0, 0.0))
    buf.add("map", "base", 1_500_000_000, _pose(1.5, 0.0))  # 0.5 s late: out of order
    buf.add("map", "base", 2_100_000_000, _pose(2.1, 0.0))
    assert buf.jumps == 0
    T = buf.lookup("map", "base", 1_500_000_000)
    assert T is not None
    assert T[0, 3] == pytest.approx(1.5)


def test_pose_buffer_rejects_bad_settings() -> None:
    with pytest.raises(ValueError, match="jump_back_s"):
        PoseBuffer(jump_back_s=0.0)


def test_a_bracketed_lookup_never_takes_the_nearest_pose() -> None:
    # A velocity estimate (the slip pipeline) must have the pose of its own instant.
    buf = PoseBuffer(horizon_s=10.0, tolerance_s=0.05)
    T0, T1 = np.eye(4), np.eye(4)
    T1[0, 3] = 1.0
    buf.add("map", "base", 1_000_000_000, T0)
    buf.add("map", "base", 1_020_000_000, T1)
    mid = buf.lookup("map", "base", 1_010_000_000, bracketed=True)
    assert mid is not None
    assert mid[0, 3] == pytest.approx(0.5)
    # 10 ms after the newest pose: the tolerant lookup gives the newest, the bracketed none.
    assert buf.lookup("map", "base", 1_030_000_000) is not None
    assert buf.lookup("map", "base", 1_030_000_000, bracketed=True) is None


def test_a_bracketed_lookup_never_interpolates_across_a_gap() -> None:
    # tf dropped for 2 s (a turn in place): 40 ms after the older pose, the tolerant
    # lookup interpolates, the bracketed one (a velocity) refuses. Seen in a loaded
    # `travmap demo`: lines across such gaps made "slides" on flat concrete.
    buf = PoseBuffer(horizon_s=10.0, tolerance_s=0.05)
    T1 = np.eye(4)
    T1[0, 3] = 1.0
    buf.add("map", "base", 1_000_000_000, np.eye(4))
    buf.add("map", "base", 3_000_000_000, T1)
    assert buf.lookup("map", "base", 1_040_000_000) is not None
    assert buf.lookup("map", "base", 1_040_000_000, bracketed=True) is None
