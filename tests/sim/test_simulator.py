"""The time-stepped simulator (workers/sim/simulator.py): rendered sensors against the scene,
events, determinism; and the rosbag2 MCAP recording (workers/sim/record.py, ``travmap sim
record``)."""

from __future__ import annotations

import argparse
import inspect
import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from service.cli import sim as sim_cmd
from workers.sim.record import TOPICS, RecordError, quaternion_xyzw, record_mcap
from workers.sim.scene import paper_arena
from workers.sim.sensors import CameraConfig, LidarConfig, texture_noise
from workers.sim.simulator import CameraFrame, LidarScan, Simulator
from workers.sim.terrain import Terrain

F64 = npt.NDArray[np.float64]

ARENA = paper_arena()
TERRAIN = Terrain.from_scene(ARENA)
SMALL_CAMERA = CameraConfig(width=212, height=120, fx=107.0, fy=107.0)
SMALL_LIDAR = LidarConfig(beams=32, columns=256)


def backproject(frame: CameraFrame) -> tuple[F64, F64, npt.NDArray[np.bool_]]:
    """World points of every pixel (depth along the ray), the ray directions with optical
    z = 1 in the world, and which pixels have a return."""
    fx, fy, cx, cy, w, h = frame.intrinsics
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones(u.shape)], axis=-1)
    d = rays @ frame.T_w_c[:3, :3].T
    p = frame.T_w_c[:3, 3] + frame.depth[..., None].astype(np.float64) * d
    return p, d, frame.depth > 0


def edge_distance(x: F64, y: F64) -> F64:
    """Horizontal distance from (x, y) to the nearest ramp footprint boundary, m."""
    u, v = TERRAIN.local(x, y)
    shape = (-1,) + (1,) * np.ndim(x)
    dx = np.abs(u) - TERRAIN.half_length.reshape(shape)
    dy = np.abs(v) - TERRAIN.half_width.reshape(shape)
    inside = (dx <= 0) & (dy <= 0)
    out = np.where(inside, -np.maximum(dx, dy), np.hypot(np.maximum(dx, 0), np.maximum(dy, 0)))
    result: F64 = out.min(axis=0)
    return result


@pytest.mark.parametrize("t", [4.0, 26.0, 64.0])
def test_noise_free_depth_lies_on_the_terrain(t: float) -> None:
    sim = Simulator(ARENA, camera=CameraConfig(depth_noise=0.0), lidar_rate_hz=None)
    frame = sim.camera_frame(round(t * 10))
    p, _, valid = backproject(frame)
    pts = p[valid]
    # Vertical faces have no height of their own: keep points clear of footprint edges.
    away = edge_distance(pts[:, 0], pts[:, 1]) > 0.01
    assert away.mean() > 0.7  # the rest: the ramps' vertical faces
    h = TERRAIN.height(pts[away, 0], pts[away, 1])
    np.testing.assert_allclose(pts[away, 2], h, atol=2e-3)
    ramps = TERRAIN.ramp_at(pts[away, 0], pts[away, 1])
    assert (ramps >= 0).sum() > 1000  # ramp tops are in view, not just the floor


@pytest.mark.parametrize("t", [4.0, 64.0])
def test_noisy_depth_lies_on_the_terrain_within_noise(t: float) -> None:
    """The vertical miss of each back-projected point, divided by what depth noise
    ``sigma = k z^2`` along that ray predicts on that surface, is standard normal."""
    clean = Simulator(ARENA, camera=CameraConfig(depth_noise=0.0), lidar_rate_hz=None)
    sim = Simulator(ARENA, seed=3, lidar_rate_hz=None)
    seq = round(t * 10)
    p0, d, valid0 = backproject(clean.camera_frame(seq))
    frame = sim.camera_frame(seq)
    p, _, valid = backproject(frame)
    z = frame.depth
    k = sim.camera.depth_noise
    surf = TERRAIN.surface(p0[..., 0], p0[..., 1])
    grad = -surf.normal[..., :2] / surf.normal[..., 2:]
    # A depth error e moves the point e * d; the surface under it moves by e * grad . d_xy.
    scale = k * z.astype(np.float64) ** 2 * np.abs(d[..., 2] - (grad * d[..., :2]).sum(-1))
    near = edge_distance(p0[..., 0], p0[..., 1]) > 0.05 + 6 * k * z**2 * np.hypot(
        d[..., 0], d[..., 1]
    )
    use = valid & valid0 & near & (scale > 1e-6)
    assert use.sum() > 50_000
    r = (p[..., 2] - TERRAIN.height(p[..., 0], p[..., 1]))[use] / scale[use]
    assert abs(float(r.mean())) < 0.05
    assert 0.95 < float(r.std()) < 1.05
    assert np.all((z == 0) | ((z >= sim.camera.min_range) & (z <= sim.camera.max_range)))
    assert (frame.depth[frame.labels == -1] == 0).all()  # sky: no return


def lstsq_slope_deg(pts: F64) -> float:
    A = np.c_[pts[:, 0], pts[:, 1], np.ones(len(pts))]
    (a, b, _), *_ = np.linalg.lstsq(A, pts[:, 2], rcond=None)
    return math.degrees(math.atan(math.hypot(a, b)))


def world_points(scan: LidarScan) -> F64:
    out: F64 = scan.points_sensor.astype(np.float64) @ scan.T_w_l[:3, :3].T + scan.T_w_l[:3, 3]
    return out


def test_lidar_points_on_a_ramp_give_its_slope() -> None:
    sim = Simulator(ARENA, seed=1, camera_rate_hz=None)
    checked: dict[float, int] = {}
    for t in (4.0, 14.0, 58.0):  # rows A and B from between them, row C from its low end
        scan = sim.lidar_scan(round(t * 10))
        pw = world_points(scan)
        u, v = TERRAIN.local(pw[:, 0], pw[:, 1])
        for k, ramp in enumerate(ARENA.ramps):
            # Top face only: labelled with the ramp's material and 5 cm inside its footprint.
            top = (scan.labels == ARENA.material_id(ramp.material)) & (
                np.abs(u[k]) < ramp.length / 2 - 0.05
            ) & (np.abs(v[k]) < ramp.width / 2 - 0.05)  # fmt: skip
            if top.sum() < 200:
                continue
            assert lstsq_slope_deg(pw[top]) == pytest.approx(ramp.slope_deg, abs=0.5)
            checked[ramp.slope_deg] = checked.get(ramp.slope_deg, 0) + 1
    assert sorted(checked) == [8.86, 16.15, 20.74]
    assert sum(checked.values()) >= 6


def test_lidar_slope_through_the_geometry_kernel() -> None:
    from workers.geometry import SlopeParams, accumulate_moments, fit_slope

    sim = Simulator(ARENA, seed=2, camera_rate_hz=None)
    spec = ARENA.grid_spec()
    moments = np.zeros((*spec.shape, 10))
    zmin = np.full(spec.shape, np.inf, dtype=np.float32)
    zmax = np.full(spec.shape, -np.inf, dtype=np.float32)
    window = None
    for seq in range(0, 300, 10):  # the first pass, between rows A and B
        w = accumulate_moments(moments, zmin, zmax, spec, world_points(sim.lidar_scan(seq)))
        window = w if window is None else window.union(w)
    assert window is not None
    kwargs = {"resolution": spec.resolution} if "resolution" in inspect.signature(
        fit_slope
    ).parameters else {}  # fmt: skip
    fit = fit_slope(moments, zmin, zmax, window, SlopeParams(), **kwargs)
    alpha = np.full(spec.shape, np.nan)
    alpha[window.slices] = fit.alpha
    from workers.sim.ground_truth import ground_truth

    gt = ground_truth(ARENA)
    for k, ramp in enumerate(ARENA.ramps[:6]):  # rows A and B
        cells = gt.ramp == k
        # Interior cells only: a 3x3 fit at an edge mixes the ramp with the floor.
        interior = cells & np.roll(cells, 1, 0) & np.roll(cells, -1, 0)
        interior &= np.roll(cells, 1, 1) & np.roll(cells, -1, 1)
        got = alpha[interior]
        assert np.isfinite(got).mean() > 0.5
        med = math.degrees(float(np.nanmedian(got)))
        assert med == pytest.approx(ramp.slope_deg, abs=0.5)


def test_events_order_counts_and_ranges() -> None:
    sim = Simulator(ARENA, camera=SMALL_CAMERA, lidar=SMALL_LIDAR, lidar_rate_hz=5.0)
    assert sim.duration_s == pytest.approx(99.0)
    assert sim.n_camera_frames == 991
    assert sim.n_lidar_scans == 496
    events = list(sim.events(1.0, 2.0))
    assert [type(e).__name__ for e in events[:3]] == ["LidarScan", "CameraFrame", "CameraFrame"]
    times = [e.t for e in events]
    assert times == sorted(times)
    assert sum(isinstance(e, CameraFrame) for e in events) == 10  # t in [1.0, 2.0)
    assert sum(isinstance(e, LidarScan) for e in events) == 5
    cams = [e for e in events if isinstance(e, CameraFrame)]
    assert [c.seq for c in cams] == list(range(10, 20))
    assert all(c.t == c.seq / 10.0 for c in cams)
    tail = list(Simulator(ARENA, camera=SMALL_CAMERA, lidar_rate_hz=None).events(98.85))
    assert [round(e.t, 3) for e in tail] == [98.9, 99.0]  # t1=None includes the end


def test_rendering_is_lazy_deterministic_and_read_only() -> None:
    a = Simulator(ARENA, seed=5, camera=SMALL_CAMERA, lidar=SMALL_LIDAR)
    b = Simulator(ARENA, seed=5, camera=SMALL_CAMERA, lidar=SMALL_LIDAR)
    c = Simulator(ARENA, seed=6, camera=SMALL_CAMERA, lidar=SMALL_LIDAR)
    fa = next(e for e in a.events(2.0) if isinstance(e, CameraFrame))
    fb = b.camera_frame(20)  # the same frame, without running the events before it
    fc = c.camera_frame(20)
    np.testing.assert_array_equal(fa.depth, fb.depth)
    np.testing.assert_array_equal(fa.rgb, fc.rgb)  # colour: a function of the world only
    assert not np.array_equal(fa.depth, fc.depth)  # noise: of the seed
    np.testing.assert_array_equal(fa.labels, fc.labels)
    with pytest.raises(ValueError, match="read-only"):
        fa.depth[0, 0] = 1.0
    sa, sc = a.lidar_scan(7), c.lidar_scan(7)
    np.testing.assert_array_equal(sa.points_sensor, a.lidar_scan(7).points_sensor)
    assert not np.array_equal(sa.points_sensor, sc.points_sensor)
    # Texture: the same world spot always has the same value.
    pts = np.random.default_rng(0).uniform(-5, 5, (1000, 3)).astype(np.float32)
    n1 = texture_noise(pts)
    np.testing.assert_array_equal(n1, texture_noise(pts.copy()))
    assert n1.min() >= -1.0
    assert n1.max() < 1.0
    assert abs(float(n1.mean())) < 0.1


def test_frames_poses_and_types() -> None:
    sim = Simulator(ARENA, camera=SMALL_CAMERA, lidar=SMALL_LIDAR)
    f = sim.camera_frame(40)
    assert f.rgb.shape == (120, 212, 3)
    assert f.rgb.dtype == np.uint8
    assert f.depth.shape == (120, 212)
    assert f.depth.dtype == np.float32
    assert f.labels.dtype == np.int16
    assert set(np.unique(f.labels).tolist()) <= {-1, 0, 1, 2, 3}
    assert f.intrinsics == (107.0, 107.0, 106.0, 60.0, 212, 120)
    assert f.T_w_c.dtype == np.float64
    np.testing.assert_allclose(f.T_w_c, sim.pose_at(4.0) @ sim.T_base_c)
    # Heading +x on flat ground: optical z forward and 25 deg down, x to the right (-y).
    p = math.radians(25.0)
    np.testing.assert_allclose(f.T_w_c[:3, 2], [math.cos(p), 0.0, -math.sin(p)], atol=1e-12)
    np.testing.assert_allclose(f.T_w_c[:3, 0], [0.0, -1.0, 0.0], atol=1e-12)
    assert f.T_w_c[2, 3] == pytest.approx(0.8)
    s = sim.lidar_scan(40)
    assert s.points_sensor.dtype == np.float32
    assert s.points_sensor.shape[1] == 3
    assert s.labels.shape == (len(s.points_sensor),)
    r = np.linalg.norm(s.points_sensor, axis=1)
    assert r.min() >= 0.3
    assert r.max() <= 60.0
    np.testing.assert_allclose(s.T_w_l, sim.pose_at(4.0) @ sim.T_base_l)
    assert s.T_w_l[2, 3] == pytest.approx(1.1)
    with pytest.raises(ValueError, match="camera frame seq"):
        sim.camera_frame(5000)
    with pytest.raises(ValueError, match="camera_rate_hz"):
        Simulator(ARENA, camera_rate_hz=0.0)
    with pytest.raises(ValueError, match=r"CameraConfig\.pitch_deg"):
        CameraConfig(pitch_deg=95.0)


def test_quaternion() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        q *= np.sign(np.linalg.det(q))
        x, y, z, w = quaternion_xyzw(q)
        R = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ])  # fmt: skip
        np.testing.assert_allclose(R, q, atol=1e-12)
        assert w >= 0


def test_record_and_read_back(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    sim = Simulator(ARENA, seed=4, camera=SMALL_CAMERA, lidar=SMALL_LIDAR)
    out = tmp_path / "run.mcap"
    seen: list[float] = []
    stats = record_mcap(sim, out, duration_s=2.0, progress=lambda t, end: seen.append(t))
    assert out.is_file()
    assert not any(p.name.endswith(".partial") for p in tmp_path.iterdir())
    assert seen[-1] == 2.0
    expected = {"/lidar/points": 20, "/camera/color/image_raw": 20,
                "/camera/depth/image_rect_raw": 20, "/camera/color/camera_info": 20,
                "/tf": 40}  # fmt: skip
    assert stats.counts == expected
    store = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([out], default_typestore=store) as reader:
        assert {c.topic: c.msgcount for c in reader.connections} == expected
        assert {c.topic: c.msgtype for c in reader.connections} == TOPICS
        msgs: dict[str, list[tuple[int, Any]]] = {}
        for conn, stamp, raw in reader.messages():
            msgs.setdefault(conn.topic, []).append((stamp, reader.deserialize(raw, conn.msgtype)))
    scan = sim.lidar_scan(3)
    stamp, cloud = msgs["/lidar/points"][3]
    assert stamp == 300_000_000
    assert cloud.header.frame_id == "lidar"
    assert cloud.width * cloud.height == len(scan.points_sensor)
    assert cloud.point_step == 16
    rec = np.frombuffer(cloud.data, dtype=np.dtype(
        {"names": ["x", "y", "z", "label"], "formats": ["<f4", "<f4", "<f4", "<i2"],
         "offsets": [0, 4, 8, 12], "itemsize": 16}))  # fmt: skip
    np.testing.assert_array_equal(np.c_[rec["x"], rec["y"], rec["z"]], scan.points_sensor)
    np.testing.assert_array_equal(rec["label"], scan.labels)
    frame = sim.camera_frame(5)
    _, color = msgs["/camera/color/image_raw"][5]
    assert (color.encoding, color.height, color.width, color.step) == ("rgb8", 120, 212, 636)
    np.testing.assert_array_equal(color.data.reshape(120, 212, 3), frame.rgb)
    _, depth = msgs["/camera/depth/image_rect_raw"][5]
    assert depth.encoding == "32FC1"
    np.testing.assert_array_equal(depth.data.view(np.float32).reshape(120, 212), frame.depth)
    _, info = msgs["/camera/color/camera_info"][5]
    assert info.k.tolist() == [107.0, 0.0, 106.0, 0.0, 107.0, 60.0, 0.0, 0.0, 1.0]
    _, tf = msgs["/tf"][11]
    frames = [(t.header.frame_id, t.child_frame_id) for t in tf.transforms]
    assert frames == [("map", "base_link"), ("base_link", "lidar"),
                      ("base_link", "camera_color_optical_frame")]  # fmt: skip
    tr = tf.transforms[0].transform.translation
    np.testing.assert_allclose([tr.x, tr.y, tr.z], sim.pose_at(0.5)[:3, 3])
    with pytest.raises(RecordError, match="exists already"):
        record_mcap(sim, out, duration_s=1.0)


def test_record_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    sim_cmd.add_parser(parser.add_subparsers())
    bag = tmp_path / "bag"  # no .mcap suffix: a rosbag2 directory
    args = parser.parse_args(["sim", "record", "--duration", "0.3", "--out", str(bag)])
    assert args.func(args) == 0
    assert (bag / "metadata.yaml").is_file()
    assert (bag / "bag.mcap").is_file()
    cap = capsys.readouterr()
    assert "recording" not in cap.err  # the progress bar is for terminals, not captured stderr
    assert "/lidar/points 3" in cap.out
    args = parser.parse_args(["sim", "record", "--duration", "0.3", "--out", str(bag)])
    assert args.func(args) == 2
    assert "exists already" in capsys.readouterr().err
    args = parser.parse_args(["sim", "record", "--duration", "-1", "--out", str(tmp_path / "x")])
    assert args.func(args) == 2
    assert "--duration must be > 0" in capsys.readouterr().err


def test_paper_arena_camera_sees_every_ramp_top() -> None:
    """The path is designed so the forward camera sees every ramp's top surface within the
    friction pipeline's 10 m (METHOD: d_max): pixels labelled with a ramp material,
    back-projected, cover (nearly) every ramp cell of the ground truth in one run."""
    from workers.sim.ground_truth import ground_truth

    sim = Simulator(ARENA, camera=SMALL_CAMERA, camera_rate_hz=2.0, lidar_rate_hz=None)
    gt = ground_truth(ARENA)
    spec = gt.spec
    seen = np.zeros(spec.shape, dtype=bool)
    for frame in sim.events():
        assert isinstance(frame, CameraFrame)
        p, _, valid = backproject(frame)
        use = valid & (frame.depth < 10.0) & (frame.labels != ARENA.ground_id)
        i, j = spec.world_to_cell(p[use])
        inside = spec.contains(i, j)
        seen[i[inside], j[inside]] = True
    covered = (seen & gt.ramp_mask).sum() / gt.ramp_mask.sum()
    assert covered >= 0.99
    for k in range(len(ARENA.ramps)):  # every ramp, not just most cells overall
        cells = gt.ramp == k
        assert (seen & cells).sum() / cells.sum() >= 0.95
