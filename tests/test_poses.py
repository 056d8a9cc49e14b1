"""PoseBuffer: chained lookups, interpolation, misses, bounded history."""

from __future__ import annotations

import numpy as np
import pytest

from service.runtime.poses import PoseBuffer, matrix_from_quat, quat_from_matrix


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


# --- plausibility: absurd coordinates and jumps are refused, a relocalisation is taken ---

MS = 1_000_000


def _drive(buf: PoseBuffer, n: int, *, v: float = 1.0, t0_ms: int = 0) -> None:
    """n poses at 10 Hz along x at v m/s."""
    for k in range(n):
        buf.add("map", "base", (t0_ms + 100 * k) * MS, _pose(v * 0.1 * k, 0.0))


def test_a_pose_1e9_m_away_is_refused_and_the_edge_keeps_its_poses() -> None:
    from service.runtime.poses import ImplausiblePoseError

    buf = PoseBuffer()
    _drive(buf, 5)
    with pytest.raises(ImplausiblePoseError, match=r"1e\+09 m from map's origin.*max_abs_m"):
        buf.add("map", "base", 500 * MS, _pose(1e9, 0.0))
    # A first pose (no history to compare with) and a static extrinsic are held to it too.
    with pytest.raises(ImplausiblePoseError, match="max_abs_m"):
        PoseBuffer().add("map", "base", 0, _pose(2e6, 0.0))
    with pytest.raises(ImplausiblePoseError, match="max_abs_m"):
        buf.add("base", "lidar", 0, _pose(1e7, 0.0), static=True)
    assert buf.refused == 3 - 1  # the fresh buffer counted its own
    T = buf.lookup("map", "base", 400 * MS)
    assert T is not None
    assert T[0, 3] == pytest.approx(0.4)


def test_a_jump_beyond_the_bound_is_refused_and_a_fast_drive_is_not() -> None:
    from service.runtime.poses import ImplausiblePoseError

    buf = PoseBuffer(max_jump_m=20.0, max_speed_m_s=30.0)
    _drive(buf, 10, v=25.0)  # a car at 25 m/s: 2.5 m per pose, inside the bound
    assert buf.refused == 0
    # 0.1 s after the last pose (x = 22.5 m), 500 m further on: beyond 20 + 30 * 0.1 m.
    with pytest.raises(ImplausiblePoseError, match=r"jumps 500 m in 0.1 s .*23 m.*1 of 5"):
        buf.add("map", "base", 1000 * MS, _pose(522.5, 0.0))
    # Just inside the bound is taken: the bound is what it says (22.9 m in 0.1 s).
    buf.add("map", "base", 1000 * MS, _pose(22.5 + 22.9, 0.0))
    # After a long silence the robot may have gone far: 60 s at 30 m/s.
    buf.add("map", "base", 61_000 * MS, _pose(1500.0, 0.0))
    assert buf.refused == 1


def test_consistent_refused_poses_are_a_relocalisation_and_are_taken() -> None:
    from service.runtime.poses import ImplausiblePoseError

    buf = PoseBuffer(confirm_n=5)
    _drive(buf, 5)
    # A localiser's correction 300 m away, then the robot drives on from there.
    for k in range(4):
        with pytest.raises(ImplausiblePoseError, match=f"{k + 1} of 5"):
            buf.add("map", "base", (500 + 100 * k) * MS, _pose(300.0 + 0.1 * k, 0.0))
    buf.add("map", "base", 900 * MS, _pose(300.4, 0.0))  # the fifth in a row: taken
    assert buf.relocalised == 1
    assert buf.refused == 4
    T = buf.lookup("map", "base", 650 * MS)
    assert T is not None
    assert T[0, 3] == pytest.approx(300.15)  # the refused ones became the history
    # Scattered absurd jumps never add up to a relocalisation.
    buf2 = PoseBuffer(confirm_n=3)
    _drive(buf2, 5)
    for k, x in enumerate((500.0, -800.0, 2000.0, -3000.0)):
        with pytest.raises(ImplausiblePoseError, match="1 of 3"):
            buf2.add("map", "base", (500 + 100 * k) * MS, _pose(x, 0.0))
    assert buf2.relocalised == 0


def test_a_clock_jump_back_lets_the_new_time_line_start_anywhere_plausible() -> None:
    buf = PoseBuffer()
    _drive(buf, 5, t0_ms=100_000)
    buf.add("map", "base", 0, _pose(800.0, 0.0))  # a bag loop: back in time, elsewhere
    assert buf.jumps == 1
    assert buf.refused == 0


def test_plausibility_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="max_abs_m > 0"):
        PoseBuffer(max_abs_m=0.0)
    with pytest.raises(ValueError, match="confirm_n >= 1"):
        PoseBuffer(confirm_n=0)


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


def test_a_repeated_lookup_sees_every_pose_added_and_hands_out_a_fresh_array() -> None:
    buf = PoseBuffer(tolerance_s=0.05)
    buf.add("map", "base", 0, _pose(0.0, 0.0))
    buf.add("map", "base", 100_000_000, _pose(1.0, 0.0))
    first = buf.lookup("map", "base", 90_000_000, bracketed=True)
    assert first is not None
    assert first[0, 3] == pytest.approx(0.9)
    first[0, 3] = 42.0  # the caller's copy: the next answer must not see it
    again = buf.lookup("map", "base", 90_000_000, bracketed=True)
    assert again is not None
    assert again[0, 3] == pytest.approx(0.9)
    again[0, 3] = 43.0  # nor this one
    third = buf.lookup("map", "base", 90_000_000, bracketed=True)
    assert third is not None
    assert third[0, 3] == pytest.approx(0.9)
    assert buf.hits == 3
    # A pose nearer the stamp arrives: the answer is computed afresh.
    buf.add("map", "base", 90_000_000, _pose(5.0, 0.0))
    now = buf.lookup("map", "base", 90_000_000, bracketed=True)
    assert now is not None
    assert now[0, 3] == pytest.approx(5.0)
    # A miss is a miss again, and counted, until the pose it lacked arrives.
    assert buf.lookup("map", "base", 300_000_000, bracketed=True) is None
    assert buf.lookup("map", "base", 300_000_000, bracketed=True) is None
    assert buf.misses == 2
    buf.add("map", "base", 300_000_000, _pose(3.0, 0.0))
    late = buf.lookup("map", "base", 300_000_000, bracketed=True)
    assert late is not None
    assert late[0, 3] == pytest.approx(3.0)
    buf.clear()
    assert buf.lookup("map", "base", 300_000_000) is None
