"""``travmap serve --ros2 --record`` end to end: a ROS 2 robot in, Nav2's messages out, a file.

Everything as a user runs it: a router (rmw_zenohd's stand-in), the service
as a subprocess joining it with ``--ros2``, a robot replaying an Ouster bag
over rmw_zenoh keys, and an independent ROS 2-style subscriber. SIGINT stops
the service, which closes its recording; the recording re-opens with
rosbags and shows the ramp.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from service.ros2.synthetic import TOPIC_POINTS, RampScene
from tests.conftest import eventually, free_tcp_port
from tests.ros2.test_ros2_in import Robot
from tests.ros2.test_ros2_out import RosSide, router, store  # noqa: F401  (fixtures)
from tests.ros2_bags import write_bag

SCENE = RampScene()
ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.timeout(150)
async def test_serve_ros2_maps_a_robot_for_nav2_and_records(
    router: str,  # noqa: F811
    store: Any,  # noqa: F811
    tmp_path: Path,
) -> None:
    bag = write_bag(tmp_path, "mcap", scene=SCENE, duration_s=3.0, camera=False)
    out = tmp_path / "run.mcap"
    cmd = [
        sys.executable, "-m", "service", "serve", "--ros2",
        "--zenoh-mode", "client", "--zenoh-connect", router,
        "--vlm-url", f"http://127.0.0.1:{free_tcp_port()}/v1",
        "--ros-lidar-topic", TOPIC_POINTS, "--ros-color-topic", "", "--ros-depth-topic", "",
        "--ros-info-topic", "", "--record", str(out),
    ]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
    log = (tmp_path / "serve.log").open("wb")
    proc = await asyncio.create_subprocess_exec(
        *cmd, env=env, stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path
    )
    ros = RosSide(router, store)
    robot = Robot(router)
    try:
        # Up when its rmw_zenoh subscription token for the LiDAR shows (kernels warm first).
        assert await eventually(
            lambda: any("/MS/%/%/travmap/%os_cloud_node%points/" in t for t in ros.tokens),
            timeout_s=90.0,
        ), (tmp_path / "serve.log").read_text()
        with AnyReader([bag.path]) as reader:
            for c in reader.connections:
                robot.add(c.topic, c.msgtype, latched=c.topic == "/tf_static")
            await asyncio.sleep(0.5)
            t0, b0 = time.monotonic(), None
            for conn, stamp, raw in reader.messages():
                b0 = stamp if b0 is None else b0
                delay = (stamp - b0) / 1e9 - (time.monotonic() - t0)
                if delay > 0:
                    await asyncio.sleep(delay)
                robot.put(conn.topic, bytes(raw))
        assert await eventually(lambda: len(ros.grids) >= 2 and bool(ros.updates), timeout_s=10.0)
        grid = store.deserialize_cdr(ros.grids[-1][1], "nav_msgs/msg/OccupancyGrid")
        # Geometry only (no camera, so no friction): traversability stays unknown (-1)
        # unless [trav] mu_default is set; the slope grid below shows the ramp.
        assert grid.info.width * grid.info.height > 1000
        assert int(grid.data.min()) >= -1
        assert int(grid.data.max()) <= 100
    finally:
        robot.close()
        ros.close()
        proc.send_signal(signal.SIGINT)
        try:
            rc = await asyncio.wait_for(proc.wait(), 15.0)
        finally:
            if proc.returncode is None:
                proc.kill()
            log.close()
    assert rc == 0, (tmp_path / "serve.log").read_text()[-3000:]

    # The recording: rosbags reads it; the slope grid shows the ramp (15 deg = 17 units).
    with AnyReader([out]) as reader:
        topics = {c.topic for c in reader.connections}
        assert {"/traversability", "/traversability_updates", "/traversability/slope"} <= topics
        slopes = [
            reader.deserialize(raw, c.msgtype)
            for c, _, raw in reader.messages()
            if c.topic == "/traversability/slope"
        ]
    assert slopes
    last = slopes[-1]
    info = last.info
    cells = last.data.reshape(info.height, info.width).astype(float)
    xs = info.origin.position.x + (np.arange(info.width) + 0.5) * info.resolution
    ys = info.origin.position.y + (np.arange(info.height) + 0.5) * info.resolution
    gx, gy = np.meshgrid(xs, ys)
    x0, x1, y0, y1 = SCENE.ramp_cells()
    ramp = (cells >= 0) & (gx > x0) & (gx < x1) & (gy > y0) & (gy < y1)
    assert ramp.sum() > 100
    assert abs(float(np.median(cells[ramp])) * 0.9 - SCENE.ramp_deg) < 1.5
    fox = out.with_name("run.foxglove.mcap")
    assert await asyncio.to_thread(lambda: fox.stat().st_size) > 1000
