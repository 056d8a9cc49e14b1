"""ROS 2 wheel odometry and velocity commands in: nav_msgs/Odometry on /odom and
geometry_msgs/Twist or TwistStamped on /cmd_vel, live over rmw_zenoh and from a
rosbags-written bag, arriving as travmap Twists on sensors/odom and sensors/cmd_vel.

The live robot is tests/ros2/test_ros2_in.py's: rmw_zenoh keys, attachments
and liveliness tokens built by hand (rmw_zenoh_cpp's own wire format), CDR
from rosbags' Jazzy typestore.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from schemas.codec import decode
from schemas.messages import Twist
from service.cli.replay import replay
from service.ros2.bridge import Ros2Bridge, Ros2Options
from service.ros2.errors import ConversionError
from service.ros2.odometry import (
    ODOMETRY,
    TWIST,
    TWIST_STAMPED,
    twist_from_odometry,
    twist_from_ros,
)
from service.runtime.bus import Bus, BusConfig
from service.runtime.keys import Keys
from tests.conftest import eventually
from tests.ros2.test_ros2_in import Robot
from tests.ros2.test_ros2_out import router, zconfig  # noqa: F401  (fixture)
from tests.ros2_bags import ros2_store

STAMP = 1_700_000_000_123_456_789


def _header(store: Any, stamp: int, frame: str) -> Any:
    t = store.types
    sec, nsec = divmod(stamp, 1_000_000_000)
    return t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame
    )


def _vec(store: Any, x: float, y: float = 0.0, z: float = 0.0) -> Any:
    return store.types["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)


def _twist(store: Any, vx: float, wz: float) -> Any:
    return store.types["geometry_msgs/msg/Twist"](
        linear=_vec(store, vx), angular=_vec(store, 0, 0, wz)
    )


def _odometry(store: Any, stamp: int, vx: float, *, child: str = "base_link") -> Any:
    t = store.types
    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=0.0),
        orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
    )
    return t["nav_msgs/msg/Odometry"](
        header=_header(store, stamp, "odom"),
        child_frame_id=child,
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](
            twist=_twist(store, vx, 0.1), covariance=np.zeros(36)
        ),
    )


def test_odometry_and_commands_convert_with_their_frames_and_stamps() -> None:
    store = ros2_store()
    tw = twist_from_odometry(_odometry(store, STAMP, 0.6))
    assert tw.stamp_ns == STAMP
    assert tw.frame == "base_link"  # the twist's frame is the child frame (REP 105)
    np.testing.assert_allclose(tw.linear, [0.6, 0, 0])
    np.testing.assert_allclose(tw.angular, [0, 0, 0.1])
    stamped = store.types[TWIST_STAMPED](
        header=_header(store, STAMP, "base_footprint"), twist=_twist(store, -0.2, 0.0)
    )
    cmd = twist_from_ros(stamped, TWIST_STAMPED, now_ns=1)
    assert (cmd.stamp_ns, cmd.frame, cmd.linear[0]) == (STAMP, "base_footprint", -0.2)
    bare = twist_from_ros(_twist(store, 0.4, 0.0), TWIST, now_ns=42)
    assert (bare.stamp_ns, bare.frame) == (42, "base_link")
    with pytest.raises(ConversionError, match="child_frame_id is empty"):
        twist_from_odometry(_odometry(store, STAMP, 0.6, child=""))
    with pytest.raises(ConversionError, match=r"linear: must be finite"):
        twist_from_odometry(_odometry(store, STAMP, float("nan")))


async def test_odom_and_cmd_vel_from_a_rosbags_bag_reach_the_keys(tmp_path: Path) -> None:
    store = ros2_store()
    path = tmp_path / "odom.mcap"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c_odom = w.add_connection("/wheel/odom", ODOMETRY, typestore=store)
        c_cmd = w.add_connection("/cmd_vel", TWIST, typestore=store)
        for k in range(20):
            t = STAMP + k * 20_000_000
            w.write(c_odom, t, store.serialize_cdr(_odometry(store, t, 0.01 * k), ODOMETRY))
            w.write(c_cmd, t, store.serialize_cdr(_twist(store, 0.5, 0.0), TWIST))
    keys = Keys(robot="odombot")
    port_cfg = BusConfig(listen=("tcp/127.0.0.1:0",), shared_memory=False)
    async with Bus.open(port_cfg) as bus:
        got: dict[str, list[Twist]] = {"odom": [], "cmd": []}

        async def drain(key: str, out: list[Twist]) -> None:
            async for s in bus.subscribe(key, maxsize=64):
                out.append(decode(s.payload, Twist))

        tasks = [
            asyncio.create_task(drain(keys.odom, got["odom"])),
            asyncio.create_task(drain(keys.cmd_vel, got["cmd"])),
        ]
        try:
            stats = await replay(path, bus, keys, rate=0.0, keep_stamps=True)
            assert await eventually(lambda: len(got["odom"]) == 20 and len(got["cmd"]) == 20)
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
    assert stats.bad_messages == 0
    assert [round(float(m.linear[0]), 3) for m in got["odom"]] == [0.01 * k for k in range(20)]
    assert got["odom"][3].stamp_ns == STAMP + 3 * 20_000_000
    assert {m.frame for m in got["odom"]} == {"base_link"}
    # A bare Twist takes the bag's log time as its stamp.
    assert got["cmd"][5].stamp_ns == STAMP + 5 * 20_000_000


@pytest.mark.timeout(60)
async def test_odom_and_cmd_vel_over_rmw_zenoh_reach_the_keys(router: str) -> None:  # noqa: F811
    keys = Keys()
    store = ros2_store()
    async with Bus.open(BusConfig(mode="client", connect=(router,), shared_memory=False)) as bus:
        bridge = Ros2Bridge(
            bus, keys,
            Ros2Options(lidar_topic="", color_topic="", depth_topic="", info_topic="",
                        tf_topic="", tf_static_topic=""),
        )  # fmt: skip
        stop = asyncio.Event()
        task = asyncio.create_task(bridge.run(stop))
        odom: list[Twist] = []
        cmd: list[Twist] = []

        async def drain(key: str, out: list[Twist]) -> None:
            async for s in bus.subscribe(key, maxsize=64):
                out.append(decode(s.payload, Twist))

        drains = [
            asyncio.create_task(drain(keys.odom, odom)),
            asyncio.create_task(drain(keys.cmd_vel, cmd)),
        ]
        robot = Robot(router)
        try:
            robot.add("/odom", ODOMETRY, latched=False)
            robot.add("/cmd_vel", TWIST_STAMPED, latched=False)

            def send_and_count() -> bool:
                # Until the bridge's subscriptions are routed, puts go nowhere: resend.
                robot.put(
                    "/odom", bytes(store.serialize_cdr(_odometry(store, STAMP, 0.7), ODOMETRY))
                )
                msg = store.types[TWIST_STAMPED](
                    header=_header(store, STAMP, "base_link"), twist=_twist(store, 0.5, 0.2)
                )
                robot.put("/cmd_vel", bytes(store.serialize_cdr(msg, TWIST_STAMPED)))
                return bool(odom) and bool(cmd)

            assert await eventually(send_and_count, timeout_s=10.0, interval_s=0.1)
        finally:
            robot.close()
            stop.set()
            await task
            for t in drains:
                t.cancel()
            await asyncio.gather(*drains, return_exceptions=True)
    assert bridge.stats["ingest_errors"] == 0
    assert odom[0].stamp_ns == STAMP
    assert float(odom[0].linear[0]) == pytest.approx(0.7)
    assert cmd[0].frame == "base_link"
    assert float(cmd[0].angular[2]) == pytest.approx(0.2)
