"""``travmap map BAG``: real bags (rosbags-written) in every storage, mapped end to end."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from service.cli import main as cli
from service.ros2.synthetic import TOPIC_POINTS, RampScene
from tests.conftest import eventually
from tests.ros2_bags import ramp_and_flat, write_bag

SCENE = RampScene(ramp_deg=15.0)


def run_map(
    capsys: pytest.CaptureFixture[str], bag: Path, out: Path, *argv: str
) -> tuple[int, dict[str, Any], str, str]:
    rc = cli(["map", str(bag), "--out", str(out), "--json", *argv])
    stdout, stderr = capsys.readouterr()
    lines = stdout.strip().splitlines()
    stats = json.loads(lines[-1]) if lines and lines[-1].startswith("{") else {}
    return rc, stats, stdout, stderr


@pytest.mark.parametrize("storage", ["mcap", "mcap-dir", "sqlite3", "ros1"])
def test_ramp_slope_and_flat_ground_in_every_storage(
    storage: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = write_bag(tmp_path, storage, scene=SCENE)
    out = tmp_path / "out"
    rc, stats, stdout, _ = run_map(capsys, bag.path, out)
    assert rc == 0, stdout
    ramp, flat = ramp_and_flat(out, SCENE)
    assert ramp.size > 100
    assert flat.size > 500
    assert abs(float(np.median(ramp)) - 15.0) < 1.0
    assert float(np.percentile(np.abs(ramp - 15.0), 90)) < 1.0
    assert float(np.percentile(flat, 95)) < 1.5
    # the conventions of `travmap grid`
    slope = np.load(out / "slope_deg.npy")
    trav = np.load(out / "traversability.npy")
    mu = np.load(out / "friction_mu.npy")
    assert slope.dtype == np.float32
    assert trav.dtype == np.int8
    assert mu.dtype == np.float32
    assert slope.shape == trav.shape == mu.shape
    assert int(trav.min()) == -1
    assert int(trav[trav >= 0].min()) >= 0
    assert int(trav.max()) <= 100
    assert np.isnan(mu).all()  # geometry-only: no friction measured
    grid = json.loads((out / "grid.json").read_text())
    assert grid["frame"] == "map"
    assert (grid["height"], grid["width"]) == slope.shape
    assumed = np.load(out / "assumed.npy")
    assert assumed.dtype == np.bool_
    # geometry-only: measured cells are costed with the assumed mu (the rest interpolated)
    assert (trav[assumed] >= 0).all()
    assert assumed.sum() > 0.5 * (trav >= 0).sum()
    for name in ("step_m", "roughness_m"):
        assert np.load(out / f"{name}.npy").dtype == np.float32
    for name in ("slope_deg", "step_m", "roughness_m", "friction_mu", "traversability"):
        png = cv2.imread(str(out / f"{name}.png"))
        assert png is not None
        assert png.shape[0] > slope.shape[0]  # title bar and legend around the grid
    # the stats
    assert stats["scans"] == bag.counts[TOPIC_POINTS] == 20
    assert stats["no_pose"] == 0
    assert stats["messages_read"] == bag.counts
    assert stats["topics"]["lidar"] == TOPIC_POINTS
    assert stats["topics"]["depth"] == "/camera/depth/image_rect_raw"
    assert stats["topics"]["color"] == "/camera/color/image_raw"
    assert stats["topics"]["info"] == "/camera/color/camera_info"
    assert stats["perception"] == "geometry-only"
    assert 0.5 < stats["points_no_return"] / stats["points"] < 0.7  # misses + 8 % NaN
    assert stats["frames_camera"] == bag.counts["/camera/color/image_raw"]
    assert stats["speed_x_real_time"] > 0
    assert abs(stats["bag_duration_s"] - 2.0) < 0.2
    assert "geometry-only" in stdout
    assert f"lidar {TOPIC_POINTS}" in stdout


def test_zero_no_returns_give_the_same_map(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    nan_bag = write_bag(tmp_path / "a", "mcap", scene=SCENE, camera=False)
    zero_bag = write_bag(tmp_path / "b", "mcap", scene=SCENE, camera=False, no_return="zero")
    rc1, s1, _, _ = run_map(capsys, nan_bag.path, tmp_path / "o1")
    rc2, s2, _, _ = run_map(capsys, zero_bag.path, tmp_path / "o2")
    assert rc1 == rc2 == 0
    assert s1["points_no_return"] == s2["points_no_return"] > 0
    np.testing.assert_array_equal(
        np.load(tmp_path / "o1" / "slope_deg.npy"), np.load(tmp_path / "o2" / "slope_deg.npy")
    )


def test_no_map_frame_falls_back_to_odom(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = write_bag(tmp_path, "mcap", scene=SCENE, camera=False, map_frame=False)
    rc, stats, stdout, _ = run_map(capsys, bag.path, tmp_path / "out")
    assert rc == 0
    assert stats["world_frame"] == "odom"
    assert "no 'map' frame" in stdout
    assert json.loads((tmp_path / "out" / "grid.json").read_text())["frame"] == "odom"
    # an explicit frame that is not there is an error, not a silent fallback
    rc, _, _, stderr = run_map(capsys, bag.path, tmp_path / "o2", "--world-frame", "map")
    assert rc == 2
    assert "'map' is not in the bag's TF" in stderr


def test_topic_overrides_and_skipped_topics(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = write_bag(tmp_path, "mcap", scene=SCENE, extra_topics=True)
    rc, stats, stdout, _ = run_map(
        capsys, bag.path, tmp_path / "out", "--lidar-topic", "/lidar/second",
        "--info-topic", "/camera/color/camera_info",
    )  # fmt: skip
    assert rc == 0, stdout
    assert stats["topics"]["lidar"] == "/lidar/second"
    assert (
        stats["skipped_topics"][TOPIC_POINTS]["reason"] == "another topic of this type was chosen"
    )
    assert stats["skipped_topics"]["/diagnostics_text"] == {
        "type": "std_msgs/msg/String", "messages": 3, "reason": "unknown type",
    }  # fmt: skip
    assert stats["scans"] == 20
    rc, _, _, stderr = run_map(capsys, bag.path, tmp_path / "o2", "--lidar-topic", "/nope")
    assert rc == 2
    assert "/nope is not in the bag" in stderr
    rc, _, _, stderr = run_map(capsys, bag.path, tmp_path / "o3", "--lidar-topic", "/tf")
    assert rc == 2
    assert "expected sensor_msgs/msg/PointCloud2" in stderr


def test_missing_and_unknown_files_are_usage_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, _, _, stderr = run_map(capsys, tmp_path / "nope.mcap", tmp_path / "out")
    assert rc == 2
    assert "no such file" in stderr
    (tmp_path / "x.txt").write_text("hi")
    rc, _, _, stderr = run_map(capsys, tmp_path / "x.txt", tmp_path / "out")
    assert rc == 2
    assert "unknown bag format '.txt'" in stderr
    (tmp_path / "folder").mkdir()
    rc, _, _, stderr = run_map(capsys, tmp_path / "folder", tmp_path / "out")
    assert rc == 2
    assert "without metadata.yaml" in stderr


def test_truncated_sqlite3_bag_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = write_bag(tmp_path, "sqlite3", camera=False)
    f = next(bag.path.glob("*.db3"))
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    rc, _, _, stderr = run_map(capsys, bag.path, tmp_path / "out")
    assert rc == 2
    assert str(bag.path) in stderr
    assert "cannot open" in stderr


@pytest.mark.parametrize(("storage", "suffix", "note"), [
    ("mcap", "", "has no summary"),
    ("ros1", "", "has no index"),
    ("ros1", ".active", "has no index"),  # `rosbag record` killed: bag.bag.active
])  # fmt: skip
def test_truncated_mcap_and_ros1_keep_what_was_mapped(
    storage: Any, suffix: str, note: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = write_bag(tmp_path, storage, scene=SCENE, camera=False)
    full = bag.path.read_bytes()
    cut = bag.path.with_name(bag.path.name + suffix)
    bag.path.unlink()
    cut.write_bytes(full[: int(len(full) * 0.6)])
    out = tmp_path / "out"
    rc, stats, stdout, stderr = run_map(capsys, cut, out)
    assert rc == 1, stderr
    assert str(cut) in stderr
    assert "truncated" in stderr
    assert note in stdout
    assert 0 < stats["scans"] < 20
    assert "truncated" in stats["error"]
    ramp, _ = ramp_and_flat(out, SCENE)  # what was read is mapped and written
    assert np.isfinite(np.load(out / "slope_deg.npy")).sum() > 1000
    # The first 60 % of the bag sees the ramp (5 m ahead, in range): 350 cells inside it.
    assert ramp.size > 300
    assert abs(float(np.median(ramp)) - 15.0) < 1.0


def test_map_help_explains(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        cli(["map", "--help"])
    text = capsys.readouterr().out
    for word in ("--lidar-topic", "--world-frame", "--json", "--config"):
        assert word in text


def test_bag_folder_copy_still_reads(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = write_bag(tmp_path, "sqlite3", camera=False)
    moved = shutil.copytree(bag.path, tmp_path / "moved")
    rc, stats, _, _ = run_map(capsys, moved, tmp_path / "out")
    assert rc == 0
    assert stats["format"] == "rosbag2 folder"


def _data_dir() -> Path:
    import os

    env = os.environ.get("TRAVMAP_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.mark.data
def test_real_os1_128_scan_in_a_bag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A real OS1-128 street scan (206k points) as an unorganised PointCloud2 in a ROS 1 bag."""
    from rosbags.rosbag1 import Writer

    from schemas.messages import Transform
    from service.ros2.convert import pointcloud2_to_ros, transforms_to_ros
    from tests.ros2_bags import ros1_store

    path = _data_dir() / "ouster_os1_128" / "scan_000000.npz"
    if not path.is_file():
        pytest.skip(f"real data not found at {path} (set TRAVMAP_DATA)")
    scan = np.load(path)
    n = scan["xyz"].shape[0]
    # packed: x y z intensity (float32) then ring (uint16): an 18-byte point_step
    dt = np.dtype(
        {"names": ["x", "y", "z", "intensity", "ring"], "formats": ["<f4"] * 4 + ["<u2"],
         "offsets": [0, 4, 8, 12, 16], "itemsize": 18}
    )  # fmt: skip
    rec = np.zeros(n, dt)
    rec["x"], rec["y"], rec["z"] = scan["xyz"].T
    rec["intensity"], rec["ring"] = scan["intensity"], scan["ring"]
    store = ros1_store()
    bag = tmp_path / "street.bag"
    t0 = 1_600_000_000_000_000_000
    T = np.eye(4)
    with Writer(bag) as w:
        c_tf = w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=store)
        c_pc = w.add_connection("/os1/points", "sensor_msgs/msg/PointCloud2", typestore=store)
        tf = transforms_to_ros(
            store, [Transform(stamp_ns=t0, parent="/map", child="/os1", matrix=T)]
        )
        w.write(c_tf, t0, store.serialize_ros1(tf, "tf2_msgs/msg/TFMessage"))
        for k in range(3):
            stamp = t0 + k * 100_000_000
            msg = pointcloud2_to_ros(store, rec, stamp_ns=stamp, frame="/os1")
            w.write(c_pc, stamp, store.serialize_ros1(msg, "sensor_msgs/msg/PointCloud2"))
    out = tmp_path / "out"
    rc, stats, stdout, _ = run_map(capsys, bag, out)
    assert rc == 0, stdout
    assert stats["scans"] == 3
    assert stats["points"] == 3 * n
    assert stats["points_no_return"] == 0  # the archive has no NaN or zero points
    slope = np.load(out / "slope_deg.npy")
    # The bag path loses nothing: the same map as the kernels fed the raw array directly.
    from service.pipelines import map_params_from_config
    from service.runtime.config import ServiceConfig
    from workers.terrain_map import TerrainMap

    cfg = ServiceConfig()
    direct = TerrainMap(map_params_from_config(cfg))
    for k in range(3):
        direct.integrate_scan(
            scan["xyz"], T, (t0 + k * 100_000_000) * 1e-9,
            min_range=cfg.geometry.min_range_m, max_range=cfg.geometry.max_range_m,
        )  # fmt: skip
    want = np.degrees(direct.layers["alpha"]).astype(np.float32)
    assert want.shape == slope.shape
    np.testing.assert_array_equal(np.isnan(slope), np.isnan(want))
    np.testing.assert_allclose(slope, want, rtol=1e-5, atol=1e-4)
    known = slope[np.isfinite(slope)]
    assert known.size > 2000
    assert float(np.percentile(known, 25)) < 5.0  # a street: much of it is level ground


def test_a_cloud_frame_without_tf_says_what_to_try(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = write_bag(tmp_path, "mcap", scene=SCENE, camera=False, lidar_frame="velodyne")
    rc, stats, stdout, _ = run_map(capsys, bag.path, tmp_path / "out")
    assert rc == 0
    assert stats["scans"] == 0
    assert stats["no_pose"] == 20
    assert "no transform to 'map'" in stdout
    assert "os_lidar" in stdout  # the frames the TF does have
    # the sensor frame itself as the world: no TF needed
    rc, stats, _, _ = run_map(capsys, bag.path, tmp_path / "o2", "--world-frame", "velodyne")
    assert rc == 2  # not a TF frame: refused, with the frames listed


async def test_perception_through_a_zenoh_segmentation_worker(
    tmp_path: Path, bus: Any, peer_bus: Any
) -> None:
    """Friction reaches the bag's map through the service's own camera, VLM and friction
    pipelines: the VLM a scripted double at its Protocol, the segmenter a real
    worker on loopback Zenoh (perception/segment) answering the pool client."""
    from service.bag_mapper import BagMapper
    from service.perception import PoolSegmenter, SegmentWorker
    from service.ros2.bag import Bag
    from service.runtime.config import ServiceConfig
    from service.runtime.keys import Keys
    from workers.perception.fake import ScriptedRecognizer, ScriptedSegmenter
    from workers.perception.protocols import MaterialGuess

    bag = write_bag(tmp_path, "mcap", scene=SCENE, duration_s=3.0)
    keys = Keys()
    mask = np.zeros((48, 64), bool)
    mask[24:] = True  # the lower half: the ground in front of the robot
    worker = ScriptedSegmenter({"asphalt": (mask, 0.9)})
    served = SegmentWorker(bus, keys, worker, name="w0")
    served.start()
    vlm = ScriptedRecognizer(
        [[MaterialGuess(name="asphalt", mu=0.7, confidence=0.9)]], repeat_last=True
    )
    seg = PoolSegmenter(peer_bus, keys, timeout_s=3.0, transport="raw")
    seg.start()
    assert await eventually(lambda: seg.workers_alive == 1, timeout_s=3.0)
    mapper = BagMapper(
        ServiceConfig(), world_frame="map", recognizer=vlm, segmenter=seg, bus=peer_bus
    )
    try:
        with Bag(bag.path) as b:
            run = await mapper.run_async(b, b.choose())
    finally:
        await seg.aclose()
        await served.aclose()
    s = run.stats
    assert s["vlm_requests"] >= 1
    assert len(vlm.calls) == s["vlm_requests"]
    assert s["frames_segmented"] >= bag.counts["/camera/color/image_raw"] - 2
    assert s["seg_failures"] == 0
    assert len(worker.calls) == s["frames_segmented"]
    assert worker.calls[0].prompts == ("asphalt",)
    mu = mapper.layers()["friction_mu"]
    known = np.isfinite(mu)
    assert known.sum() > 20
    np.testing.assert_allclose(mu[known], 0.7, atol=0.05)
    assert s["scans"] == bag.counts[TOPIC_POINTS]


def test_perception_without_a_vlm_or_worker_degrades_and_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tests.conftest import free_tcp_port

    bag = write_bag(tmp_path, "mcap", scene=SCENE)
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(
        f'[vlm]\nbase_url = "http://127.0.0.1:{free_tcp_port()}/v1"\nmax_retries = 0\n'
        "min_interval_s = 0.5\n[segmenter]\ntimeout_s = 0.3\n"
    )
    rc, stats, stdout, _ = run_map(
        capsys, bag.path, tmp_path / "out", "--perception", "--config", str(cfg)
    )
    assert rc == 0, stdout
    assert stats["perception"] == "vlm+segmenter"
    assert stats["vlm_requests"] >= 1
    assert stats["vlm_failures"] == stats["vlm_requests"]  # nothing listens there
    assert stats["frames_segmented"] == 0
    assert stats["scans"] == 20  # geometry goes on
    assert "VLM requests" in stdout


def test_perception_with_sam3_onnx_in_process_and_a_learnt_cache(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`--segmenter sam3-onnx`: the real onnxruntime backend on tiny graphs in SAM3's
    export format, prompted from a friction cache learnt earlier (the VLM is down)."""
    pytest.importorskip("onnx")
    from service.friction_cache import cache_from_config
    from service.runtime.config import load_config
    from tests.conftest import free_tcp_port
    from workers.perception.protocols import MaterialAnswer, MaterialGuess
    from workers.perception.sam3_tiny import TinySam3, write_tiny_sam3

    rows, q, m, grass = 524, 4, 16, 515  # the tiny vocabulary: "grass" is token 515
    logits = np.full((rows, q), -6.0, np.float32)
    masks = np.full((rows, q, m, m), -1.3, np.float32)
    logits[grass, 0] = 3.0
    masks[grass, 0, m // 2 :, :] = 2.9  # the lower half of the image
    model = write_tiny_sam3(
        tmp_path / "sam3",
        TinySam3(logits=logits, masks=masks, presence=np.full(rows, 5.0, np.float32)),
    )
    bag = write_bag(tmp_path, "mcap", scene=SCENE)
    cache_file = tmp_path / "cache.json"
    cfg_file = tmp_path / "cfg.toml"
    cfg_file.write_text(
        f'[vlm]\nbase_url = "http://127.0.0.1:{free_tcp_port()}/v1"\nmax_retries = 0\n'
        f'[cache]\npath = "{cache_file}"\n'
    )
    cache = cache_from_config(load_config(cfg_file), now_s=0.0)
    cache.update(
        MaterialAnswer(materials=(MaterialGuess(name="grass", mu=0.35),), latency_s=0, model="x"),
        0.0,
    )
    cache.save(cache_file)
    rc, stats, stdout, _ = run_map(
        capsys, bag.path, tmp_path / "out", "--perception", "--config", str(cfg_file),
        "--segmenter", "sam3-onnx", "--model-dir", str(model),
    )  # fmt: skip
    assert rc == 0, stdout
    assert "sam3-onnx in-process" in stdout
    assert stats["frames_segmented"] >= bag.counts["/camera/color/image_raw"] - 2
    assert stats["seg_failures"] == 0
    mu = np.load(tmp_path / "out" / "friction_mu.npy")
    known = np.isfinite(mu)
    assert known.sum() > 20
    np.testing.assert_allclose(mu[known], 0.35, atol=0.05)
    # a missing model folder is a usage error naming it
    rc, _, _, stderr = run_map(
        capsys, bag.path, tmp_path / "o2", "--perception", "--config", str(cfg_file),
        "--segmenter", "sam3-onnx", "--model-dir", str(tmp_path / "nope"),
    )  # fmt: skip
    assert rc == 2
    assert "nope" in stderr


def test_progress_bar_on_stderr(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = write_bag(tmp_path, "mcap", camera=False)
    rc, _, _, stderr = run_map(capsys, bag.path, tmp_path / "out", "--progress", "on")
    assert rc == 0
    assert "100.0 %" in stderr
    assert "scans" in stderr
    assert "x real time" in stderr


def test_paper_mode_asks_the_vlm_for_every_frame(tmp_path: Path) -> None:
    from service.bag_mapper import BagMapper
    from service.ros2.bag import Bag
    from service.runtime.config import ServiceConfig
    from workers.perception.fake import ScriptedRecognizer, ScriptedSegmenter
    from workers.perception.protocols import MaterialGuess

    bag = write_bag(tmp_path, "sqlite3", scene=SCENE)
    mask = np.zeros((48, 64), bool)
    mask[24:] = True
    vlm = ScriptedRecognizer([[MaterialGuess(name="snow", mu=0.2)]], repeat_last=True)
    seg = ScriptedSegmenter({"snow": (mask, 0.8)})
    cfg = ServiceConfig().replace(service={"mode": "paper"})
    mapper = BagMapper(cfg, world_frame="map", recognizer=vlm, segmenter=seg)
    with Bag(bag.path) as b:
        run = mapper.run(b, b.choose())
    frames = run.stats["frames_camera"]
    assert frames >= bag.counts["/camera/color/image_raw"] - 1
    assert run.stats["vlm_requests"] == len(vlm.calls) == frames  # one per frame, as the paper
    assert run.stats["frames_segmented"] == frames
    layers = mapper.layers()
    mu = layers["friction_mu"][np.isfinite(layers["friction_mu"])]
    assert mu.size > 20
    np.testing.assert_allclose(mu, 0.2, atol=0.05)
    assert not layers["assumed"].any()  # paper mode never assumes a friction


def test_geometry_only_in_paper_mode_leaves_traversability_unknown(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = write_bag(tmp_path, "mcap", scene=SCENE, camera=False)
    cfg = tmp_path / "paper.toml"
    cfg.write_text('[service]\nmode = "paper"\n')
    rc, stats, stdout, _ = run_map(capsys, bag.path, tmp_path / "out", "--config", str(cfg))
    assert rc == 0
    assert stats["mu_assumed"] is None
    assert stats["cells_known_slope"] > 1000
    assert stats["cells_known_traversability"] == 0
    assert "traversability unknown" in stdout


def test_a_killed_ros2_bag_record_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`ros2 bag record` killed: no metadata.yaml (written on close), the MCAP cut short."""
    bag = write_bag(tmp_path, "mcap-dir", scene=SCENE, camera=False)
    (bag.path / "metadata.yaml").unlink()
    (mcap,) = bag.path.glob("*.mcap")
    data = mcap.read_bytes()
    mcap.write_bytes(data[: int(len(data) * 0.7)])
    rc, stats, stdout, stderr = run_map(capsys, bag.path, tmp_path / "out")
    assert rc == 1
    assert "has no metadata.yaml" in stdout
    assert "has no summary" in stdout
    assert 0 < stats["scans"] < 20
    assert str(mcap) in stderr


def test_record_writes_the_grids_for_ros2_and_foxglove(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`--record OUT.mcap` (the ros2 helper's GridRecorder): the last OccupancyGrid is the
    written traversability, cell for cell, and the file re-opens with rosbags."""
    pytest.importorskip("foxglove")
    from rosbags.highlevel import AnyReader

    bag = write_bag(tmp_path, "mcap", scene=SCENE, camera=False, duration_s=3.0)
    out, rec = tmp_path / "out", tmp_path / "grids.mcap"
    rc, stats, stdout, _ = run_map(capsys, bag.path, out, "--record", str(rec))
    assert rc == 0, stdout
    assert rec.is_file()
    assert (tmp_path / "grids.foxglove.mcap").is_file()
    assert stats["recorded"]["traversability"] >= 3  # 1 Hz of bag time, and the end
    with AnyReader([rec]) as r:
        topics = {c.topic for c in r.connections}
        assert {"/traversability", "/traversability/slope", "/traversability/friction"} <= topics
        conns = [c for c in r.connections if c.topic == "/traversability"]
        msgs = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages(connections=conns)]
    assert len(msgs) == stats["recorded"]["traversability"]
    last = msgs[-1]
    trav = np.load(out / "traversability.npy")
    assert (last.info.height, last.info.width) == trav.shape
    np.testing.assert_array_equal(np.asarray(last.data, np.int8).reshape(trav.shape), trav)
    assert "recorded" in stdout


def test_no_scan_waits_for_a_pose_that_cannot_arrive(tmp_path: Path) -> None:
    """Offline nothing arrives while a scan waits for its pose: serve's ``pose_wait_s``
    must cost nothing. Before the fix each scan of ``bench bag`` waited the 50 ms for a
    pose after its stamp that the bag's reader could not deliver meanwhile: 1.6x real
    time against 8x (63 ms a scan of wall clock for 19 ms of CPU). With a 2 s wait
    configured, the bag's scans would take 2 s each."""
    from service.bag_mapper import BagMapper
    from service.ros2.bag import Bag
    from service.runtime.config import ServiceConfig

    bag = write_bag(tmp_path, "mcap", scene=SCENE, camera=False)
    cfg = ServiceConfig().replace(service={"pose_wait_s": 2.0})
    mapper = BagMapper(cfg, world_frame="map")
    with Bag(bag.path) as b:
        run = mapper.run(b, b.choose())
    assert run.stats["scans"] == bag.counts[TOPIC_POINTS] >= 5
    assert run.stats["no_pose"] == 0
    assert run.wall_s < 2.0, f"{run.wall_s:.2f} s for {run.stats['scans']} scans"


def test_each_scan_s_pose_is_found_once(tmp_path: Path) -> None:
    """The drain finds a scan's pose (interpolated once the TF has passed its stamp) and
    hands it to the geometry pipeline, which used to look the same pose up again
    (0.2-0.4 ms a scan of ``bench bag``'s mapping thread)."""
    from service.bag_mapper import BagMapper
    from service.ros2.bag import Bag
    from service.runtime.config import ServiceConfig

    bag = write_bag(tmp_path, "mcap", scene=SCENE, camera=False)
    mapper = BagMapper(ServiceConfig(), world_frame="map")
    with Bag(bag.path) as b:
        run = mapper.run(b, b.choose())
    assert run.stats["scans"] == bag.counts[TOPIC_POINTS] >= 5
    assert mapper.rt.poses.hits == run.stats["scans"]  # one lookup found each pose


async def test_the_offline_pose_lookup_takes_the_nearest_pose_at_once() -> None:
    """The last scan of a bag whose TF stops first: the nearest pose within the
    tolerance, without the wait serve makes for a pose after the stamp."""
    import asyncio

    from service.bag_mapper import BagMapper
    from service.runtime.config import ServiceConfig

    cfg = ServiceConfig().replace(service={"pose_wait_s": 5.0})
    rt = BagMapper(cfg, world_frame="map").rt
    T = np.eye(4)
    T[0, 3] = 1.5
    rt.poses.add("map", "lidar", 1_000_000_000, T)
    got = await asyncio.wait_for(rt.wait_pose("lidar", 1_020_000_000), timeout=1.0)
    assert got is not None
    np.testing.assert_allclose(got, T)
    # A velocity's lookup never takes the nearest pose.
    assert (
        await asyncio.wait_for(rt.wait_pose("lidar", 1_020_000_000, bracketed=True), timeout=1.0)
        is None
    )


async def test_a_scan_between_two_tf_stamps_waits_for_the_later_one_and_interpolates() -> None:
    """As serve's ``wait_pose`` (tests/test_wait_pose.py): a scan whose stamp lies between
    two TF messages takes the pose interpolated between them, not the earlier one that
    is already within the tolerance. The bag mapper holds it until the bag's TF has
    passed its stamp (the reader delivers the later TF after the scan)."""
    from schemas.messages import PointCloud
    from service.bag_mapper import BagMapper
    from service.runtime.config import ServiceConfig

    mapper = BagMapper(ServiceConfig(), world_frame="map")
    rt = mapper.rt
    used: list[np.ndarray[Any, Any]] = []  # the poses scans were integrated at
    integrate = rt.map.integrate_scan

    def record(points: Any, T: np.ndarray[Any, Any], *a: Any, **kw: Any) -> Any:
        used.append(T)
        return integrate(points, T, *a, **kw)

    rt.map.integrate_scan = record  # type: ignore[method-assign]

    def at(x: float) -> np.ndarray[Any, Any]:
        T = np.eye(4)
        T[0, 3], T[2, 3] = x, 1.0
        return T

    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-3, 3, (500, 2)), np.full(500, -1.0)]).astype(np.float32)
    rt.poses.add("map", "lidar", 1_000_000_000, at(0.0))
    mapper._newest_tf_ns = 1_000_000_000
    # 40 ms after that pose: within the 50 ms tolerance, but a later pose is yet to come.
    mapper._pending.append(PointCloud(stamp_ns=1_040_000_000, frame="lidar", xyz=pts, fields={}))
    await mapper._drain(final=False)
    assert len(mapper._pending) == 1  # held
    assert not used
    rt.poses.add("map", "lidar", 1_100_000_000, at(1.0))
    mapper._newest_tf_ns = 1_100_000_000
    await mapper._drain(final=False)
    assert not mapper._pending
    assert len(used) == 1
    assert used[0][0, 3] == pytest.approx(0.4, abs=1e-6)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_fusion_at_its_own_rate_writes_the_map_fusion_after_every_scan_writes(
    tmp_path: Path, storage: str
) -> None:
    """The bag mapper fuses every 0.5 s of bag time, not after every scan (1.9 -> 0.4
    CPU ms a scan of ``bench bag``): its outputs equal those of a pass after every scan,
    layer by layer. (A slide with cells still unfused: tests/test_long_drive.py.)"""
    from service.bag_mapper import BagMapper
    from service.ros2.bag import Bag
    from service.runtime.config import ServiceConfig

    bag = write_bag(tmp_path, storage, scene=SCENE, camera=False)
    cfg = ServiceConfig()
    out: list[dict[str, np.ndarray[Any, Any]]] = []
    for period in (0.0, 0.5):
        mapper = BagMapper(cfg, world_frame="map", fuse_period_s=period)
        with Bag(bag.path) as b:
            run = mapper.run(b, b.choose())
        assert run.stats["scans"] >= 5
        out.append(mapper.layers())
        if period:
            assert run.stats["trav_updates"] < run.stats["scans"]
    every, paced = out
    assert np.isfinite(every["slope_deg"]).sum() > 100
    assert (every["traversability"] >= 0).sum() > 100
    for name, layer in every.items():
        np.testing.assert_array_equal(paced[name], layer, err_msg=name)
