"""ROS 2 sensors in: a robot publishing over rmw_zenoh's wire format is mapped by the service.

The robot side is built from eclipse-zenoh and rosbags only: it replays a
synthetic Ouster bag (``tests/ros2_bags.py``) onto rmw_zenoh keys it
computes itself, with 33-byte attachments, publisher liveliness tokens and,
for ``/tf_static``, a caching advanced publisher (TRANSIENT_LOCAL, as
rmw_zenoh does). The service (orchestrator + bridge on one bus) is a client
of a router on loopback; the test reads the service's own map streams.
"""

from __future__ import annotations

import asyncio
import struct
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import xxhash
import zenoh
import zenoh.ext
from rosbags.highlevel import AnyReader

from schemas.codec import decode
from schemas.messages import GridMap, GridWindow
from schemas.windows import GridAssembler
from service.perception import PoolSegmenter as ZenohSegmenter
from service.pipelines import Orchestrator
from service.ros2.bridge import Ros2Bridge, Ros2Options
from service.ros2.synthetic import TOPIC_POINTS, RampScene
from service.runtime.bus import Bus, BusConfig
from service.runtime.config import ServiceConfig
from service.runtime.keys import Keys
from tests.conftest import eventually, free_tcp_port
from tests.ros2.test_ros2_out import router, zconfig  # noqa: F401  (fixture)
from tests.ros2_bags import ros2_store, write_bag
from workers.perception.openai_vlm import OpenAIVLM

SCENE = RampScene()


class Robot:
    """ROS 2 publishers as rmw_zenoh makes them (keys, tokens, attachments), by hand."""

    def __init__(self, ep: str) -> None:
        self.session = zenoh.open(zconfig("client", connect=(ep,)))
        self.zid = str(self.session.zid())
        self.store = ros2_store()
        self.pubs: dict[str, tuple[Any, bytes, list[int]]] = {}
        self.tokens: list[Any] = [
            self.session.liveliness().declare_token(f"@ros2_lv/0/{self.zid}/0/0/NN/%/%/ouster")
        ]

    def add(self, topic: str, msgtype: str, *, latched: bool) -> None:
        pkg, _, name = msgtype.split("/")
        dds = f"{pkg}::msg::dds_::{name}_"
        h = self.store.hash_rihs01(msgtype)
        key = f"0/{topic.lstrip('/')}/{dds}/{h}"
        qos = ":1:,1:,:,:,," if latched else "2::,5:,:,:,,"
        eid = len(self.pubs) + 1
        token = (
            f"@ros2_lv/0/{self.zid}/0/{eid}/MP/%/%/ouster/{topic.replace('/', '%')}/{dds}/{h}/{qos}"
        )
        self.tokens.append(self.session.liveliness().declare_token(token))
        gid = xxhash.xxh3_128_intdigest(token.encode()).to_bytes(16, "little")
        if latched:
            pub = zenoh.ext.declare_advanced_publisher(
                self.session, key, cache=zenoh.ext.CacheConfig(1), publisher_detection=True,
                sample_miss_detection=zenoh.ext.MissDetectionConfig(
                    heartbeat=None, sporadic_heartbeat=0.5
                ),
            )  # fmt: skip
        else:
            pub = self.session.declare_publisher(key)
        self.pubs[topic] = (pub, gid, [0])

    def put(self, topic: str, cdr: bytes) -> None:
        pub, gid, seq = self.pubs[topic]
        seq[0] += 1
        pub.put(cdr, attachment=struct.pack("<qqB", seq[0], time.time_ns(), 16) + gid)

    def close(self) -> None:
        for p, _, _ in self.pubs.values():
            p.undeclare()
        for t in self.tokens:
            t.undeclare()
        self.session.close()  # type: ignore[no-untyped-call]


def slope_deg_by_region(grid: GridMap) -> tuple[np.ndarray, np.ndarray]:
    alpha = np.degrees(np.asarray(grid.layers["alpha"], dtype=np.float64))
    gx, gy = grid.spec.cell_centers()
    x0, x1, y0, y1 = SCENE.ramp_cells()
    known = np.isfinite(alpha)
    ramp = known & (gx > x0) & (gx < x1) & (gy > y0) & (gy < y1)
    off = (gx < SCENE.ramp_x0 - 1.0) | (np.abs(gy) > SCENE.ramp_half_width + 1.0)
    flat = known & off & (np.hypot(gx, gy) < 10.0)
    return alpha[ramp], alpha[flat]


@pytest.mark.timeout(90)
async def test_a_ros2_robot_over_rmw_zenoh_is_mapped(router: str, tmp_path: Path) -> None:  # noqa: F811
    bag = write_bag(tmp_path, "mcap", scene=SCENE, duration_s=3.0, camera=False)
    keys = Keys()
    vport = free_tcp_port()  # no VLM runs: there is no camera
    cfg = ServiceConfig().replace(vlm={"base_url": f"http://127.0.0.1:{vport}/v1"})
    slope = GridAssembler()
    async with Bus.open(BusConfig(mode="client", connect=(router,), shared_memory=False)) as bus:
        vlm = OpenAIVLM(base_url=cfg.vlm.base_url, timeout_s=5.0)
        orch = Orchestrator(cfg, bus, keys, vlm, ZenohSegmenter(bus, keys, timeout_s=1.0))
        bridge = Ros2Bridge(
            bus, keys,
            Ros2Options(lidar_topic=TOPIC_POINTS, color_topic="", depth_topic="", info_topic=""),
        )  # fmt: skip
        stop = asyncio.Event()
        tasks = [asyncio.create_task(orch.run(stop)), asyncio.create_task(bridge.run(stop))]
        sub = bus.subscribe(Keys.stream(keys.map_slope), maxsize=256)

        async def watch() -> None:
            async for s in sub:
                msg = decode(s.payload)
                assert isinstance(msg, GridMap | GridWindow)
                slope.push(msg)

        watcher = asyncio.create_task(watch())
        robot = Robot(router)
        try:
            # The service's subscriptions show up as rmw_zenoh tokens a robot can see.
            seen: set[str] = set()
            watch_tokens = robot.session.liveliness().declare_subscriber(
                "@ros2_lv/0/**", lambda s: seen.add(str(s.key_expr)), history=True
            )
            wanted = (
                "/MS/%/%/travmap/%os_cloud_node%points/sensor_msgs::msg::dds_::PointCloud2_/",
                "/MS/%/%/travmap/%tf/tf2_msgs::msg::dds_::TFMessage_/",
                "/MS/%/%/travmap/%tf_static/tf2_msgs::msg::dds_::TFMessage_/",
            )
            assert await eventually(
                lambda: all(any(w in t for t in seen) for w in wanted), timeout_s=5.0
            ), seen
            # tf_static is TRANSIENT_LOCAL (tf2's static listener), /tf is reliable depth 100.
            assert any(t.endswith(":1:,1:,:,:,,") and "%tf_static" in t for t in seen)
            watch_tokens.undeclare()
            with AnyReader([bag.path]) as reader:
                for c in reader.connections:
                    robot.add(c.topic, c.msgtype, latched=c.topic == "/tf_static")
                await asyncio.sleep(0.5)  # declarations propagate
                t0, b0 = time.monotonic(), None
                for conn, stamp, raw in reader.messages():
                    b0 = stamp if b0 is None else b0
                    # At the bag's pace: the service maps live, as on the robot.
                    delay = (stamp - b0) / 1e9 - (time.monotonic() - t0)
                    if delay > 0:
                        await asyncio.sleep(delay)
                    robot.put(conn.topic, bytes(raw))
            assert await eventually(lambda: orch.stats["scans"] >= 10, timeout_s=10.0)
            await asyncio.sleep(1.5)  # the last windows and a full grid
        finally:
            robot.close()
            stop.set()
            await asyncio.gather(*tasks)
            watcher.cancel()
            await asyncio.gather(watcher, return_exceptions=True)
            await vlm.aclose()

    assert bridge.stats["ingest_errors"] == 0
    assert bridge.stats["ingest_received"] >= 25 + 60  # 30 scans, 61 tf, 1 tf_static
    assert orch.stats["scans"] >= 20
    grid = slope.grid
    assert grid is not None
    assert slope.windows > 0  # windows, not only full grids
    ramp, flat = slope_deg_by_region(grid)
    assert ramp.size > 100
    assert flat.size > 300
    assert abs(float(np.median(ramp)) - SCENE.ramp_deg) < 1.0
    assert float(np.percentile(flat, 95)) < 1.5
