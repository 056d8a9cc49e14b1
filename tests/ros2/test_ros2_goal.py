"""RViz's "2D Goal Pose" answered: a PoseStamped on /goal_pose in, a nav_msgs/Path out.

The ROS 2 side is built from eclipse-zenoh and rosbags only (nothing of
``service.ros2``): the robot (``tests/ros2/test_ros2_in.py``'s ``Robot``:
rmw_zenoh keys, 33-byte attachments, publisher liveliness tokens by hand)
publishes ``/tf`` (``map -> odom -> base_link``) and goals; an independent
subscriber computes the Path key and type hash itself and decodes the CDR
with rosbags. Our side: the service's ``map/plan`` queryable
(``service.pipelines.planning.Planner``) on a hand-made map, its map stream
(``GridStream``) and the bridge, on one bus, a client of a router on loopback.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
from typing import Any

import numpy as np
import pytest
import zenoh

from schemas.grid import GridSpec
from schemas.messages import Transform
from service.pipelines.planning import Planner
from service.pipelines.streams import GridStream
from service.ros2.bridge import Ros2Bridge, Ros2Options
from service.ros2.errors import ConversionError
from service.ros2.goal import PATH, POSE_STAMPED, TfTree, goal_from_ros, path_cdr, path_poses
from service.runtime.bus import Bus, BusConfig
from service.runtime.keys import Keys
from tests.conftest import eventually
from tests.ros2.test_ros2_in import Robot
from tests.ros2.test_ros2_out import router, zconfig  # noqa: F401  (fixture)
from tests.ros2_bags import ros2_store
from workers.grid import Window

#: nav_msgs/msg/Path on Jazzy, as independent ROS 2 codecs pin it (rosbags computes the same).
PATH_HASH = "RIHS01_1957a5bb3cee5da65c4e52e52b65a93df227efce4c20f8458b36e73066ca334b"
STAMP = 1_700_000_000_250_000_000
TF = "tf2_msgs/msg/TFMessage"

# The map: 8 m x 5 m at 0.1 m; a lethal wall x in [3.0, 3.3) from y = 0 to 4 m (rows 0-39),
# the only way past it the gap above (rows 40-49).
SPEC = GridSpec(origin_x=0.0, origin_y=0.0, resolution=0.1, width=80, height=50)
ROBOT_XY = (1.0, 1.0)
GOAL_XY, GOAL_YAW = (6.04, 1.03), 0.5  # inside a cell: not on a boundary float error could flip
RADIUS_M = 0.3


def _map() -> np.ndarray:
    occ = np.full(SPEC.shape, 10, np.int8)
    occ[0:40, 30:33] = 100
    return occ


# --- the ROS side's messages (rosbags only) -----------------------------------------------


def _header(store: Any, stamp: int, frame: str) -> Any:
    t = store.types
    sec, nsec = divmod(stamp, 1_000_000_000)
    return t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame
    )


def _quat(store: Any, yaw: float) -> Any:
    q = store.types["geometry_msgs/msg/Quaternion"]
    return q(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def _goal(store: Any, x: float, y: float, yaw: float, frame: str = "map") -> bytes:
    t = store.types
    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0), orientation=_quat(store, yaw)
    )
    msg = t[POSE_STAMPED](header=_header(store, STAMP, frame), pose=pose)
    return bytes(store.serialize_cdr(msg, POSE_STAMPED))


def _tf(store: Any) -> bytes:
    """map -> odom (2, 0) turned 90 deg, odom -> base_link (1, 1): the robot at (1, 1) in map."""
    t = store.types

    def edge(parent: str, child: str, *, x: float, y: float, yaw: float, stamp: int) -> Any:
        return t["geometry_msgs/msg/TransformStamped"](
            header=_header(store, stamp, parent), child_frame_id=child,
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](x=x, y=y, z=0.0),
                rotation=_quat(store, yaw),
            ),
        )  # fmt: skip

    msg = t[TF](
        transforms=[
            edge("map", "odom", x=2.0, y=0.0, yaw=math.pi / 2, stamp=STAMP + 50_000_000),
            edge("odom", "base_link", x=1.0, y=1.0, yaw=0.0, stamp=STAMP),
        ]
    )
    return bytes(store.serialize_cdr(msg, TF))


class PathSide:
    """An independent ROS 2 subscriber of the Path topic, and the liveliness tokens."""

    def __init__(self, ep: str, store: Any) -> None:
        self.store = store
        self.session = zenoh.open(zconfig("client", connect=(ep,)))
        self.lock = threading.Lock()
        self.paths: list[Any] = []
        self.tokens: set[str] = set()
        h = store.hash_rihs01(PATH)
        self.key = f"0/traversability/plan/nav_msgs::msg::dds_::Path_/{h}"
        self._decl = [
            self.session.liveliness().declare_subscriber(
                "@ros2_lv/0/**", self._token, history=True
            ),
            self.session.declare_subscriber(self.key, self._path),
        ]

    def _token(self, s: zenoh.Sample) -> None:
        with self.lock:
            if s.kind == zenoh.SampleKind.PUT:
                self.tokens.add(str(s.key_expr))

    def _path(self, s: zenoh.Sample) -> None:
        msg = self.store.deserialize_cdr(s.payload.to_bytes(), PATH)
        with self.lock:
            self.paths.append(msg)

    def count(self) -> int:
        with self.lock:
            return len(self.paths)

    def last(self) -> Any:
        with self.lock:
            return self.paths[-1]

    def close(self) -> None:
        for d in reversed(self._decl):
            d.undeclare()  # type: ignore[no-untyped-call]
        self.session.close()  # type: ignore[no-untyped-call]


# --- units -------------------------------------------------------------------------------


def test_the_path_type_hash_is_the_one_ros_2_jazzy_uses() -> None:
    assert ros2_store().hash_rihs01(PATH) == PATH_HASH


def test_poses_start_at_the_robot_face_the_next_and_end_on_the_goals_heading() -> None:
    way = [[0.05, 0.05], [0.15, 0.15], [0.25, 0.15], [0.35, 0.15]]
    poses = path_poses(way, (0.02, 0.07), (0.38, 0.12), 1.2)
    assert poses.shape == (4, 3)
    np.testing.assert_allclose(poses[0, :2], [0.02, 0.07])
    np.testing.assert_allclose(poses[-1], [0.38, 0.12, 1.2])
    np.testing.assert_allclose(poses[1:3, :2], [[0.15, 0.15], [0.25, 0.15]])
    d = np.diff(poses[:, :2], axis=0)
    np.testing.assert_allclose(poses[:-1, 2], np.arctan2(d[:, 1], d[:, 0]))
    # The robot already in the goal's cell: two poses, robot then goal.
    same = path_poses([[0.05, 0.05]], (0.04, 0.05), (0.06, 0.05), -0.3)
    np.testing.assert_allclose(same, [[0.04, 0.05, 0.0], [0.06, 0.05, -0.3]], atol=1e-12)
    assert path_poses([], (0, 0), (1, 1), 0.0).shape == (0, 3)


def test_a_path_decodes_with_rosbags_with_its_header_on_every_pose() -> None:
    store = ros2_store()
    poses = np.array([[1.0, 2.0, 0.0], [1.1, 2.1, math.pi / 4], [1.2, 2.1, -2.0]])
    msg = store.deserialize_cdr(path_cdr(poses, frame="map", stamp_ns=STAMP), PATH)
    assert (msg.header.frame_id, msg.header.stamp.sec, msg.header.stamp.nanosec) == (
        "map", 1_700_000_000, 250_000_000
    )  # fmt: skip
    assert [p.header.frame_id for p in msg.poses] == ["map"] * 3
    q = msg.poses[2].pose.orientation
    assert math.atan2(2 * q.w * q.z, 1 - 2 * q.z * q.z) == pytest.approx(-2.0)
    assert msg.poses[1].pose.position.x == pytest.approx(1.1)
    empty = store.deserialize_cdr(path_cdr(np.zeros((0, 3)), frame="map", stamp_ns=0), PATH)
    assert (empty.header.frame_id, len(empty.poses)) == ("map", 0)


def test_a_goal_converts_and_a_broken_one_is_refused() -> None:
    store = ros2_store()
    g = goal_from_ros(store.deserialize_cdr(_goal(store, 6.0, 1.0, 2.5, "/map"), POSE_STAMPED))
    assert (g.frame, g.stamp_ns, g.x, g.y) == ("map", STAMP, 6.0, 1.0)
    assert g.yaw == pytest.approx(2.5)
    bad = store.deserialize_cdr(_goal(store, float("nan"), 1.0, 0.0), POSE_STAMPED)
    with pytest.raises(ConversionError, match="must be finite"):
        goal_from_ros(bad)
    zero = store.deserialize_cdr(_goal(store, 1.0, 1.0, 0.0), POSE_STAMPED)
    zero.pose.orientation.w = 0.0
    with pytest.raises(ConversionError, match="not a rotation"):
        goal_from_ros(zero)


def _tr(parent: str, child: str, xy: tuple[float, float], yaw: float, stamp: int) -> Transform:
    return Transform.from_translation_quaternion(
        stamp_ns=stamp, parent=parent, child=child, translation=(*xy, 0.0),
        quaternion_xyzw=(0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)),
    )  # fmt: skip


def test_the_tf_tree_chains_the_newest_edges_and_names_a_missing_one() -> None:
    tree = TfTree()
    t0 = 5_000_000_000
    tree.add(_tr("map", "odom", (2.0, 0.0), math.pi / 2, t0 + 200))
    tree.add(_tr("odom", "base_link", (1.0, 1.0), 0.0, t0 + 100))
    tree.add(_tr("base_link", "lidar", (0.2, 0.0), 0.0, 0), static=True)
    T, stamp = tree.lookup("map", "base_link")
    np.testing.assert_allclose(T[:2, 3], [1.0, 1.0], atol=1e-12)
    assert stamp == t0 + 100  # the oldest edge of the chain
    T, _ = tree.lookup("odom", "lidar")
    np.testing.assert_allclose(T[:2, 3], [1.2, 1.0], atol=1e-12)
    # A late sample (older than the held one) is ignored; a clock jump back replaces.
    tree.add(_tr("odom", "base_link", (5.0, 5.0), 0.0, t0 + 50))
    np.testing.assert_allclose(tree.lookup("odom", "base_link")[0][:2, 3], [1.0, 1.0])
    tree.add(_tr("odom", "base_link", (3.0, 0.0), 0.0, t0 - 2_000_000_000))
    np.testing.assert_allclose(tree.lookup("odom", "base_link")[0][:2, 3], [3.0, 0.0])
    with pytest.raises(LookupError, match=r"no transform map -> camera"):
        tree.lookup("map", "camera")


# --- over rmw_zenoh ------------------------------------------------------------------------


@pytest.mark.timeout(60)
async def test_a_goal_pose_over_rmw_zenoh_is_answered_with_a_path_around_the_wall(
    router: str,  # noqa: F811
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.WARNING, logger="service.ros2.bridge")
    keys = Keys()
    store = ros2_store()
    occ = _map()

    async def snapshot() -> tuple[GridSpec, np.ndarray]:
        return SPEC, occ.copy()

    await asyncio.to_thread(Planner.warm_up)
    ros = PathSide(router, store)
    robot = Robot(router)
    try:
        async with Bus.open(
            BusConfig(mode="client", connect=(router,), shared_memory=False)
        ) as bus:
            planner = Planner(snapshot)
            bus.queryable(keys.map_plan, planner)
            stream = GridStream(bus, keys.map_traversability, full_hz=2.0)
            stream.publish(
                SPEC, {"occupancy": occ}, {"occupancy": "occupancy"}, Window.full(SPEC.shape),
                stamp_ns=1,
            )  # fmt: skip
            bridge = Ros2Bridge(
                bus, keys,
                Ros2Options(lidar_topic="", color_topic="", depth_topic="", info_topic="",
                            odom_topic="", cmd_vel_topic="", tf_static_topic="",
                            plan_options={"radius_m": RADIUS_M}),
            )  # fmt: skip
            stop = asyncio.Event()
            task = asyncio.create_task(bridge.run(stop))
            robot.add("/goal_pose", POSE_STAMPED, latched=False)
            robot.add("/tf", TF, latched=False)
            try:
                # 1. No tf yet: the goal gets an empty Path and a warning naming why.
                def goal_until_answered(x: float, y: float, seen: int) -> Any:
                    def step() -> bool:
                        robot.put("/goal_pose", _goal(store, x, y, GOAL_YAW))
                        return ros.count() > seen

                    return step

                assert await eventually(goal_until_answered(*GOAL_XY, 0), timeout_s=10.0,
                                        interval_s=0.2)  # fmt: skip
                assert ros.last().poses == []
                assert "no robot pose" in caplog.text

                # 2. With the robot on tf: a path from the robot round the wall to the goal.
                def tf_and_goal() -> bool:
                    robot.put("/tf", _tf(store))
                    robot.put("/goal_pose", _goal(store, *GOAL_XY, GOAL_YAW))
                    return ros.count() > 0 and len(ros.last().poses) > 0

                assert await eventually(tf_and_goal, timeout_s=10.0, interval_s=0.2)
                path = ros.last()

                # 2b. The same goal given in odom (map -> odom: (2, 0), turned 90 deg).
                seen = ros.count()

                def odom_goal() -> bool:
                    odom_xy = (GOAL_XY[1], 2.0 - GOAL_XY[0])
                    robot.put("/goal_pose", _goal(store, *odom_xy, GOAL_YAW - math.pi / 2, "odom"))
                    return ros.count() > seen

                assert await eventually(odom_goal, timeout_s=5.0, interval_s=0.2)
                via_odom = ros.last()

                # 3. A goal on the wall: an empty Path again, the planner's reason logged.
                seen = ros.count()
                caplog.clear()
                assert await eventually(goal_until_answered(3.1, 1.0, seen), timeout_s=5.0,
                                        interval_s=0.2)  # fmt: skip
                blocked = ros.last()
                with ros.lock:
                    tokens = set(ros.tokens)
            finally:
                stop.set()
                await task
    finally:
        robot.close()
        ros.close()

    # Discovery: ROS 2 sees the Path publisher and the goal subscription with their types.
    assert any(
        f"/MP/%/%/travmap/%traversability%plan/nav_msgs::msg::dds_::Path_/{PATH_HASH}/:1:,1:"
        in t for t in tokens
    ), tokens  # fmt: skip
    goal_hash = store.hash_rihs01(POSE_STAMPED)
    assert any(
        f"/MS/%/%/travmap/%goal_pose/geometry_msgs::msg::dds_::PoseStamped_/{goal_hash}/" in t
        for t in tokens
    ), tokens

    # The path: in the map frame, stamped with the robot's pose (the older tf edge).
    assert path.header.frame_id == "map"
    assert path.header.stamp.sec * 1_000_000_000 + path.header.stamp.nanosec == STAMP
    xy = np.array([[p.pose.position.x, p.pose.position.y] for p in path.poses])
    yaw = np.array([2 * math.atan2(p.pose.orientation.z, p.pose.orientation.w)
                    for p in path.poses])  # fmt: skip
    assert {p.header.frame_id for p in path.poses} == {"map"}
    np.testing.assert_allclose(xy[0], ROBOT_XY, atol=1e-9)  # map -> odom -> base_link
    np.testing.assert_allclose(xy[-1], GOAL_XY, atol=1e-9)
    assert math.remainder(yaw[-1] - GOAL_YAW, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    d = np.diff(xy, axis=0)
    np.testing.assert_allclose(np.cos(yaw[:-1] - np.arctan2(d[:, 1], d[:, 0])), 1.0, atol=1e-9)
    # Consecutive poses are neighbouring cells (8-connected), none lethal or within the
    # footprint radius of the wall: it goes through the gap above the wall (y >= 4 m).
    steps = np.hypot(d[:, 0], d[:, 1])
    diagonal = math.sqrt(2) * SPEC.resolution
    assert steps[1:-1].max() <= diagonal + 1e-9
    # The ends are the robot's and the goal's own points, in their cells (half a diagonal).
    assert max(steps[0], steps[-1]) <= 1.5 * diagonal + 1e-9
    i, j = (np.asarray(v) for v in SPEC.world_to_cell((xy[:, 0], xy[:, 1])))
    assert (occ[i, j] < 100).all()
    wall = np.argwhere(occ == 100) * SPEC.resolution + SPEC.resolution / 2  # (y, x) centres
    gap = np.hypot(xy[:, None, 1] - wall[None, :, 0], xy[:, None, 0] - wall[None, :, 1]).min()
    assert gap > RADIUS_M
    assert xy[:, 1].max() >= 4.0 + RADIUS_M
    length = float(steps.sum())
    print(f"path: {len(xy)} poses, {length:.2f} m (straight line 5 m)")
    assert 8.0 < length < 10.0  # round the wall's end, not the 5 m straight line
    assert bridge.stats["plans"] >= 2
    end = via_odom.poses[-1].pose
    assert (end.position.x, end.position.y) == pytest.approx(GOAL_XY, abs=1e-9)
    end_yaw = 2 * math.atan2(end.orientation.z, end.orientation.w)
    assert math.remainder(end_yaw - GOAL_YAW, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    assert len(via_odom.poses) == len(path.poses)

    assert blocked.poses == []
    assert blocked.header.frame_id == "map"
    assert "goal_blocked" in caplog.text
    assert bridge.stats["plans_empty"] >= 2
    assert planner.found >= 1


def test_the_goal_options_parse_and_go_to_the_child_serve() -> None:
    import argparse

    from service.cli.serve import add_parser
    from service.ros2.cli import add_ros2_arguments, ros2_argv, ros2_options

    def serve(*argv: str) -> argparse.Namespace:
        parser = argparse.ArgumentParser()
        add_parser(parser.add_subparsers())
        return parser.parse_args(["serve", *argv])

    o = ros2_options(serve("--ros2"))
    assert (o.goal_topic, o.plan_topic, o.base_frame) == ("/goal_pose", None, "base_link")
    assert o.plan_options == {"radius_m": 0.3}
    demo = argparse.ArgumentParser()
    add_ros2_arguments(demo, ingest=False)
    args = demo.parse_args(["--ros2", "--ros-goal-topic", "/rviz_goal", "--ros-plan-topic",
                            "plan", "--ros-base-frame", "base_footprint", "--ros-plan-radius",
                            "0.45"])  # fmt: skip
    back = ros2_options(serve(*ros2_argv(args, ingest=False)))
    assert (back.goal_topic, back.plan_topic, back.base_frame) == (
        "/rviz_goal", "plan", "base_footprint"
    )  # fmt: skip
    assert back.plan_options == {"radius_m": 0.45}
    assert ros2_options(serve("--ros2", "--ros-goal-topic", "")).goal_topic == ""
    with pytest.raises(SystemExit):
        serve("--ros2", "--ros-plan-radius", "-1")
    replay = argparse.ArgumentParser()
    add_ros2_arguments(replay, ingest=False, goal=False)  # replay runs no bridge
    assert not hasattr(replay.parse_args(["--ros2"]), "ros_goal_topic")
