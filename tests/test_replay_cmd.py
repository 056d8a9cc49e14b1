"""``travmap replay``: a real bag onto real Zenoh sessions on loopback, decoded on arrival."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from schemas.codec import decode, read_publish_time
from schemas.messages import CameraInfo, DepthImage, Image, PointCloud, Transform
from service.cli.replay import replay
from service.pipelines import Orchestrator
from service.ros2.bag import Bag
from service.ros2.convert import cloud_from_ros
from service.ros2.synthetic import TOPIC_POINTS, RampScene
from service.runtime.bus import Bus, BusConfig
from service.runtime.config import ServiceConfig
from service.runtime.keys import Keys
from tests.conftest import eventually, free_tcp_port
from tests.ros2_bags import write_bag
from workers.perception.fake import ScriptedRecognizer, ScriptedSegmenter
from workers.perception.protocols import MaterialGuess


async def drain(sub: Any, into: list[Any], expect: type[Any]) -> None:
    async for s in sub:
        into.append((decode(s.payload, expect), s.attachment))


async def test_replay_publishes_decoded_messages(
    tmp_path: Path, bus: Bus, peer_config: BusConfig
) -> None:
    bag = write_bag(tmp_path, "mcap")
    keys = Keys(robot="bagbot")
    got: dict[str, list[Any]] = {
        k: [] for k in ("lidar", "tf", "tf_static", "color", "depth", "info")
    }
    types = {
        "lidar": PointCloud, "tf": Transform, "tf_static": Transform, "color": Image,
        "depth": DepthImage, "info": CameraInfo,
    }  # fmt: skip
    key_of = {
        "lidar": keys.lidar, "tf": keys.tf, "tf_static": keys.tf_static,
        "color": keys.camera_color, "depth": keys.camera_depth, "info": keys.camera_info,
    }  # fmt: skip
    tasks = [
        asyncio.create_task(drain(bus.subscribe(key_of[k], maxsize=512), got[k], types[k]))
        for k in got
    ]
    t0 = time.time_ns()
    try:
        async with Bus.open(peer_config) as robot:
            stats = await replay(bag.path, robot, keys, rate=4.0, start_delay_s=0.5)
        t1 = time.time_ns()
        n_scans = bag.counts[TOPIC_POINTS]
        assert await eventually(lambda: len(got["lidar"]) == n_scans, timeout_s=5.0)
        assert await eventually(lambda: len(got["tf"]) == 2 * bag.counts["/tf"], timeout_s=2.0)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    assert stats.error is None
    assert stats.bad_messages == 0
    assert stats.sent[keys.lidar] == n_scans
    # rate 4: the 2 s bag plays in ~0.5 s, not 2 s and not at once
    assert 0.45 < stats.play_s < 1.2
    # the clouds are the bag's returns, restamped onto the wall clock
    with Bag(bag.path) as b:
        first = next(ev for ev in b.events(b.choose()) if ev.kind == "lidar")
        want = cloud_from_ros(first.msg).cloud
    cloud, attachment = got["lidar"][0]
    np.testing.assert_array_equal(cloud.xyz, want.xyz)
    assert cloud.frame == "os_lidar"
    offset = cloud.stamp_ns - want.stamp_ns
    assert t0 - bag.start_ns <= offset <= t1 - bag.start_ns  # moved onto the wall clock
    assert read_publish_time(attachment) is not None
    # TF chain and mounts arrive as single transforms with the same offset
    pairs = {(m.parent, m.child) for m, _ in got["tf"]}
    assert pairs == {("map", "odom"), ("odom", "base_link")}
    statics = {(m.parent, m.child) for m, _ in got["tf_static"]}
    assert ("base_link", "os_lidar") in statics
    tf0 = min(m.stamp_ns for m, _ in got["tf"])
    assert tf0 - offset == bag.start_ns
    # camera frames decoded: rgb8 colour, float32 depth, intrinsics
    assert got["color"]
    assert got["depth"]
    assert got["info"]
    img = got["color"][0][0]
    assert (img.encoding, img.data.shape) == ("rgb8", (48, 64, 3))
    assert got["depth"][0][0].data.dtype == np.float32
    assert got["info"][0][0].K[0, 0] == pytest.approx(64 * 0.8)


async def test_a_running_service_maps_the_replayed_ramp(tmp_path: Path) -> None:
    """The real orchestrator on one session, the replay on another: the ramp appears live."""
    scene = RampScene(ramp_deg=12.0)
    bag = write_bag(tmp_path, "sqlite3", scene=scene, duration_s=3.0)
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys()
    cfg = ServiceConfig()
    mask = np.ones((48, 64), bool)
    vlm = ScriptedRecognizer(
        [[MaterialGuess(name="concrete", mu=0.7, confidence=0.9)]], repeat_last=True
    )
    seg = ScriptedSegmenter({"concrete": (mask, 0.9)})
    async with Bus.open(BusConfig(listen=(ep,), shared_memory=False)) as sbus:
        orch = Orchestrator(cfg, sbus, keys, vlm, seg)
        stop = asyncio.Event()
        service = asyncio.create_task(orch.run(stop))
        try:
            async with Bus.open(BusConfig(connect=(ep,), shared_memory=False)) as robot:
                stats = await replay(bag.path, robot, keys, rate=1.0, start_delay_s=1.0)
            # Both ends share this process (and 2 busy cores): the service's bounded LiDAR
            # queue may drop some scans, as it would on a slow robot computer.
            n = bag.counts[TOPIC_POINTS]
            assert await eventually(lambda: orch.stats["scans"] >= n // 2, timeout_s=5.0), (
                orch.stats,
                sbus.stats(),
            )
        finally:
            stop.set()
            await service
    assert stats.error is None
    assert orch.stats["no_pose"] == 0
    spec = orch.map.spec
    assert spec is not None
    alpha = np.degrees(orch.map.layers["alpha"])
    h, w = alpha.shape
    xs = spec.origin_x + (np.arange(w) + 0.5) * spec.resolution
    ys = spec.origin_y + (np.arange(h) + 0.5) * spec.resolution
    gx, gy = np.meshgrid(xs, ys)
    x0, x1, y0, y1 = scene.ramp_cells()
    ramp = (gx > x0) & (gx < x1) & (gy > y0) & (gy < y1) & np.isfinite(alpha)
    assert ramp.sum() > 50
    assert abs(float(np.median(alpha[ramp])) - 12.0) < 1.0
    assert orch.stats["frames_camera"] > 0  # the camera pairs reached the friction pipeline


def test_replay_cli_bad_bag_and_rate(tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "service", "replay"]
    r = subprocess.run(
        [*cmd, str(tmp_path / "none.mcap")], capture_output=True, text=True, timeout=60, check=False
    )
    assert r.returncode == 2
    assert "no such file" in r.stderr
    r = subprocess.run(
        [*cmd, "x.mcap", "--rate", "-1"], capture_output=True, text=True, timeout=60, check=False
    )
    assert r.returncode == 2
    assert "must be >= 0" in r.stderr


async def test_loop_moves_stamps_forward(tmp_path: Path, bus: Bus, peer_config: BusConfig) -> None:
    bag = write_bag(tmp_path, "mcap", camera=False, duration_s=1.0)
    keys = Keys()
    got: list[Any] = []
    task = asyncio.create_task(drain(bus.subscribe(keys.lidar, maxsize=256), got, PointCloud))
    try:
        async with Bus.open(peer_config) as robot:
            stats = await replay(bag.path, robot, keys, rate=0.0, loops=2, start_delay_s=0.5)
        n = bag.counts[TOPIC_POINTS]
        assert await eventually(lambda: len(got) == 2 * n, timeout_s=5.0)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    assert stats.loops == 2
    stamps = [m.stamp_ns for m, _ in got]
    assert stamps == sorted(stamps), [(s - stamps[0]) // 1_000_000 for s in stamps]
    assert len(set(stamps)) == 2 * n  # the second pass is not a repeat of the first
    assert stamps[n] - stamps[n - 1] > 0


async def test_replay_a_ros1_bag(tmp_path: Path, bus: Bus, peer_config: BusConfig) -> None:
    bag = write_bag(tmp_path, "ros1", camera=False, duration_s=1.0)
    keys = Keys()
    got: list[Any] = []
    task = asyncio.create_task(drain(bus.subscribe(keys.lidar, maxsize=64), got, PointCloud))
    try:
        async with Bus.open(peer_config) as robot:
            stats = await replay(bag.path, robot, keys, rate=0.0, start_delay_s=0.5)
        assert await eventually(lambda: len(got) == bag.counts[TOPIC_POINTS], timeout_s=5.0)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    assert stats.error is None
    assert got[0][0].frame == "os_lidar"
    assert len(got[0][0]) > 1000


def test_replay_ros2_onto_rmw_zenoh_keys(tmp_path: Path) -> None:
    """`travmap replay --ros2` (a real process) through a router on loopback: an
    independent subscriber (eclipse-zenoh and rosbags only) gets the bag's PointCloud2
    CDR on rmw_zenoh's key with the 33-byte attachment, and the publisher's token."""
    import json
    import threading

    import zenoh
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    bag = write_bag(tmp_path, "mcap", camera=False, duration_s=1.0)
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"

    def zcfg(mode: str, **eps: list[str]) -> Any:
        cfg = zenoh.Config()
        settings = {"mode": mode, "scouting/multicast/enabled": False,
                    "scouting/gossip/enabled": False, "transport/shared_memory/enabled": False,
                    **{f"{k}/endpoints": v for k, v in eps.items()}}  # fmt: skip
        for k, v in settings.items():
            cfg.insert_json5(k, json.dumps(v))
        return cfg

    got: list[tuple[str, bytes, bytes | None]] = []
    lock = threading.Lock()

    def on_sample(s: Any) -> None:
        with lock:
            att = s.attachment.to_bytes() if s.attachment is not None else None
            got.append((str(s.key_expr), s.payload.to_bytes(), att))

    router = zenoh.open(zcfg("router", listen=[ep]))
    client = zenoh.open(zcfg("client", connect=[ep]))
    try:
        sub = client.declare_subscriber("0/os_cloud_node/points/**", on_sample)
        tokens = client.liveliness().declare_subscriber("@ros2_lv/0/**", lambda s: None)
        time.sleep(0.3)
        r = subprocess.run(
            # 1.5 s for the router to route the publisher's declaration to our subscriber:
            # 0.5 s lost the first scan with 4 test workers on 2 cores.
            [sys.executable, "-m", "service", "replay", str(bag.path), "--ros2", "--rate", "4",
             "--zenoh-connect", ep, "--zenoh-mode", "client", "--start-delay", "1.5"],
            capture_output=True, text=True, timeout=90, check=False,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and len(got) < bag.counts[TOPIC_POINTS]:
            time.sleep(0.05)
        tokens.undeclare()
        sub.undeclare()
    finally:
        client.close()  # type: ignore[no-untyped-call]
        router.close()  # type: ignore[no-untyped-call]
    assert len(got) == bag.counts[TOPIC_POINTS]
    key, cdr, att = got[0]
    want_hash = store.hash_rihs01("sensor_msgs/msg/PointCloud2")
    assert key == f"0/os_cloud_node/points/sensor_msgs::msg::dds_::PointCloud2_/{want_hash}"
    assert att is not None
    assert len(att) == 33
    seqs = [int.from_bytes(a[:8], "little") for _, _, a in got if a is not None]
    assert seqs == list(range(1, len(got) + 1))
    msg = store.deserialize_cdr(cdr, "sensor_msgs/msg/PointCloud2")
    assert (msg.height, msg.width, msg.point_step) == (64, 512, 48)
    assert msg.header.frame_id == "os_lidar"
    assert "os_cloud_node" in r.stdout


def test_replay_ros2_refuses_a_ros1_bag(tmp_path: Path) -> None:
    bag = write_bag(tmp_path, "ros1", camera=False, duration_s=0.5)
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    r = subprocess.run(
        [sys.executable, "-m", "service", "replay", str(bag.path), "--ros2",
         "--zenoh-listen", ep, "--start-delay", "0"],
        capture_output=True, text=True, timeout=90, check=False,
    )  # fmt: skip
    assert r.returncode == 2
    assert "ROS 1 bag" in r.stderr
