"""The live page's click-to-plan without a simulator: ``/api/plan`` and Foxglove's plan.

A real ``map/plan`` queryable (service.pipelines.planning.Planner on a
hand-made map) on one loopback Zenoh session; the monitor's planner
(service.cli.monitor._planner) on another, asking it from the robot's pose
in a LiveMap; the web server on real HTTP and WebSocket; Foxglove's bridge
on its real server, read with the plain ``foxglove.sdk.v1`` client of
tests/integration/test_live_view.py. The page's own click is tested in
Chromium there, on the simulator's map.
"""

from __future__ import annotations

import asyncio
import json
import math
import struct
import time

import httpx
import numpy as np
import pytest
from integration.test_live_view import FoxgloveClient

from schemas.grid import GridSpec
from schemas.messages import Transform
from service.cli.monitor import _planner
from service.cli.plan import query_plan
from service.pipelines.planning import Planner
from service.runtime.bus import Bus
from service.runtime.keys import Keys
from service.web.live import LiveMap
from workers.planning import PlanParams, plan_world
from workers.traversability import to_occupancy_int8

SPEC = GridSpec(origin_x=0.0, origin_y=0.0, resolution=0.1, width=40, height=30, frame="map")
ROBOT = (0.55, 0.55)
GOAL = (0.55, 2.55)  # across a lethal wall on row 15, columns 0-29: the path goes round it


def _trav() -> np.ndarray:
    t = np.full((30, 40), 10.4, np.float32)
    t[15, :30] = 100.0
    return t


async def _snapshot() -> tuple[GridSpec, np.ndarray]:
    return SPEC, to_occupancy_int8(_trav())


def _pose(x: float, y: float) -> Transform:
    m = np.eye(4)
    m[:3, 3] = (x, y, 0.0)
    return Transform(stamp_ns=time.time_ns(), parent="map", child="base_link", matrix=m)


async def _reachable(peer_bus: Bus, keys: Keys) -> None:
    deadline = time.monotonic() + 10.0
    while not await peer_bus.get(keys.map_plan, b"{}", timeout_s=0.5):
        assert time.monotonic() < deadline, "the queryable never answered"
        await asyncio.sleep(0.05)


@pytest.mark.timeout(60)
async def test_a_goal_is_planned_from_the_robot_shown_to_pages_and_foxglove(
    bus: Bus, peer_bus: Bus
) -> None:
    from websockets.asyncio.client import connect

    from service.web.foxglove_bridge import FoxgloveBridge
    from service.web.goal import GoalPlanner
    from service.web.server import WebServer

    keys = Keys()
    Planner.warm_up()
    bus.queryable(keys.map_plan, Planner(_snapshot))
    await _reachable(peer_bus, keys)
    live = LiveMap()
    plan = _planner(peer_bus, keys, live, 0.1)
    async with (
        GoalPlanner(live, plan, replan_period_s=0.1) as goal,
        WebServer(live, port=0, goal=goal) as web,
        FoxgloveBridge(live, port=0, goal=goal) as fox_server,
        httpx.AsyncClient(timeout=10.0) as http,
    ):
        api = web.url + "api/plan"
        # Before tf: nothing to plan from (409), and the page is told why.
        early = await http.get(api, params={"x": GOAL[0], "y": GOAL[1]})
        assert early.status_code == 409
        assert "no robot pose" in early.json()["error"]
        assert (await http.get(api, params={"x": "nan", "y": "1"})).status_code == 400
        assert (await http.get(api)).json() is None  # no plan yet

        # The robot drove here: the plan starts at its newest pose, not where the path began.
        live.on_tf(_pose(2.05, 0.55))
        live.on_tf(_pose(*ROBOT))
        assert len(live.path) == 2
        async with connect(f"ws://127.0.0.1:{web.port}/ws") as ws:
            hello = json.loads(await ws.recv())
            assert hello["plan"] is True
            r = await http.get(api, params={"x": GOAL[0], "y": GOAL[1]})
            assert r.status_code == 200
            reply = r.json()
            plans = []  # what the page is sent, among pose, path and health frames
            while not plans or plans[-1] is None:
                msg = await asyncio.wait_for(ws.recv(), 15.0)
                if isinstance(msg, str) and json.loads(msg)["type"] == "plan":
                    plans.append(json.loads(msg)["plan"])
            pushed = plans[-1]
        # Planned from the robot's pose, and exactly what map/plan answers for that request.
        assert reply["found"] is True
        assert reply["start"] == list(ROBOT)
        assert reply["goal"] == list(GOAL)
        expect = plan_world(to_occupancy_int8(_trav()), SPEC, ROBOT, GOAL, PlanParams(radius_m=0.1))
        assert reply["cost"] == pytest.approx(expect["cost"], rel=1e-12)
        assert reply["waypoints"] == expect["waypoints"]
        assert max(x for x, _ in reply["waypoints"]) >= 3.05 - 1e-9  # round the wall
        direct = await query_plan(
            peer_bus, keys, {"start": list(ROBOT), "goal": list(GOAL), "options": {"radius_m": 0.1}}
        )
        assert direct["length_m"] == reply["length_m"]
        assert pushed["cost"] == reply["cost"]
        assert (await http.get(api)).json()["cost"] == reply["cost"]

        # Foxglove: the waypoints as poses facing along the path, the rest as JSON.
        async with connect(
            f"ws://127.0.0.1:{fox_server.port}", subprotocols=["foxglove.sdk.v1"], max_size=2**24
        ) as ws:
            fox = FoxgloveClient(ws)
            await fox.advertised({"/travmap/plan", "/travmap/plan_info"})
            assert fox.channels["/travmap/plan"]["schemaName"] == "foxglove.PosesInFrame"
            # One after the other: a late subscriber of either channel gets the plan too.
            await fox.subscribe("/travmap/plan", 1)
            poses = await fox.next_message(1)
            await fox.subscribe("/travmap/plan_info", 2)
            info = await fox.next_message(2)
            # Cleared on the page: Foxglove's line goes too.
            assert (await http.get(api, params={"clear": 1})).status_code == 200
            cleared = await fox.next_message(1)
            cleared_info = await fox.next_message(2)
            assert list(cleared.poses) == []
            assert cleared_info["code"] == "cleared"
            r = await http.get(api, params={"x": GOAL[0], "y": GOAL[1]})
            assert r.json()["cost"] == reply["cost"]
        assert poses.frame_id == "map"
        xy = [[p.position.x, p.position.y] for p in poses.poses]
        np.testing.assert_allclose(xy, reply["waypoints"], rtol=0, atol=1e-9)
        p0, p1 = reply["waypoints"][:2]
        q = poses.poses[0].orientation
        assert 2 * math.atan2(q.z, q.w) == pytest.approx(math.atan2(p1[1] - p0[1], p1[0] - p0[0]))
        assert info["cost"] == reply["cost"]
        assert info["length_m"] == reply["length_m"]
        assert "waypoints" not in info

        # The robot drives on: within replan_move_m (0.25 m) the plan stays, beyond it the
        # goal is planned again from where the robot is now.
        live.on_tf(_pose(0.70, 0.55))
        await asyncio.sleep(0.5)
        assert goal.replans == 0
        assert live.plan["start"] == list(ROBOT)
        live.on_tf(_pose(1.05, 0.55))
        for _ in range(100):
            if live.plan["start"] != list(ROBOT):
                break
            await asyncio.sleep(0.05)
        assert live.plan["start"] == [1.05, 0.55]
        assert live.plan["goal"] == list(GOAL)
        assert live.plan["cost"] < reply["cost"]  # 0.5 m nearer, on the same 10.4 ground
        assert goal.replans == 1

        # Foxglove's 3D panel publishes a goal (its publish tool, JSON on a client channel):
        # planned from the robot like a click, and the plan comes back on /travmap/plan.
        # What the app sends, as in the open-source Foxglove Studio's successor (Lichtblick):
        # players/FoxgloveWebSocketPlayer/index.ts #advertiseChannel advertises
        # {topic, encoding: "json" (the server's), schemaName} and publish() sends
        # JSON.stringify(msg); panels/ThreeDeeRender/publish.ts makePoseMessage /
        # makePointMessage make {header: {stamp, frame_id: <fixed frame>}, pose | point}.
        async with connect(
            f"ws://127.0.0.1:{fox_server.port}", subprotocols=["foxglove.sdk.v1"], max_size=2**24
        ) as ws:
            fox = FoxgloveClient(ws)
            await fox.advertised({"/travmap/plan"})
            await fox.subscribe("/travmap/plan", 1)
            await fox.next_message(1)  # the current plan, on subscribing
            for cid, topic, schema in (
                (1, "/move_base_simple/goal", "geometry_msgs/PoseStamped"),
                (2, "/clicked_point", "geometry_msgs/msg/PointStamped"),
            ):
                await ws.send(
                    json.dumps(
                        {
                            "op": "advertise",
                            "channels": [
                                {
                                    "id": cid,
                                    "topic": topic,
                                    "encoding": "json",
                                    "schemaName": schema,
                                }
                            ],
                        }
                    )
                )
            await asyncio.sleep(0.2)  # the advertisement before the data (one socket, in order)
            await ws.send(
                b"\x01"
                + struct.pack("<I", 2)
                + json.dumps(
                    {
                        "header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "odom"},
                        "point": {"x": 2.05, "y": 2.55, "z": 0.0},
                    }
                ).encode()
            )  # another frame: refused
            await ws.send(
                b"\x01"
                + struct.pack("<I", 1)
                + json.dumps(
                    {
                        "header": {"stamp": {"sec": 0, "nsec": 0}, "frame_id": "map"},
                        "pose": {
                            "position": {"x": 2.05, "y": 2.55, "z": 0.0},
                            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                        },
                    }
                ).encode()
            )
            published = await fox.next_message(1)
        end = [published.poses[-1].position.x, published.poses[-1].position.y]
        assert end == pytest.approx([2.05, 2.55])
        assert goal.goal == (2.05, 2.55)
        assert live.plan["goal"] == [2.05, 2.55]
        assert live.plan["start"] == [1.05, 0.55]  # from the robot
        assert (fox_server.goals_taken, fox_server.goals_refused) == (1, 1)

        # A goal off the map: an answer (no path, and why), kept and shown like a path.
        off = (await http.get(api, params={"x": 9.0, "y": 1.0})).json()
        assert (off["found"], off["code"]) == (False, "goal_outside")
        assert live.plan is not None
        assert live.plan["code"] == "goal_outside"
        assert (await http.get(api, params={"clear": 1})).status_code == 200
        assert live.plan is None


async def test_the_page_says_why_when_no_service_plans(bus: Bus) -> None:
    from service.web.goal import GoalPlanner
    from service.web.server import WebServer

    live = LiveMap()
    live.on_tf(_pose(*ROBOT))
    goal = GoalPlanner(live, _planner(bus, Keys(robot="nobody"), live, 0.3))
    async with WebServer(live, port=0, goal=goal) as web, httpx.AsyncClient(timeout=10.0) as http:
        r = await http.get(web.url + "api/plan", params={"x": 1, "y": 1})
        assert r.status_code == 502
        assert "no travmap service answered" in r.json()["error"]
        assert live.plan is None
    async with WebServer(live, port=0) as web, httpx.AsyncClient(timeout=10.0) as http:
        r = await http.get(web.url + "api/plan", params={"x": 1, "y": 1})
        assert r.status_code == 503


def test_a_bad_plan_radius_is_named() -> None:
    from service.cli.monitor import MonitorOptions

    for bad in (-0.1, math.nan, math.inf):
        with pytest.raises(ValueError, match="plan_radius_m must be a finite number >= 0"):
            MonitorOptions(plan_radius_m=bad)
    assert MonitorOptions(plan_radius_m=0.0).plan_radius_m == 0.0


def test_a_published_goal_is_read_in_the_map_frame_only() -> None:
    from service.web.goal import goal_from_message

    pose = {"header": {"frame_id": "map"}, "pose": {"position": {"x": 1.5, "y": -2.0, "z": 0}}}
    assert goal_from_message("geometry_msgs/PoseStamped", json.dumps(pose).encode(), "map") == (
        1.5, -2.0,
    )  # fmt: skip
    point = json.dumps({"header": {"frame_id": "/map"}, "point": {"x": 3, "y": 4, "z": 0}})
    assert goal_from_message("geometry_msgs/msg/PointStamped", point.encode(), "map") == (3.0, 4.0)
    for schema, data, why in (
        ("geometry_msgs/PoseWithCovarianceStamped", b"{}", "PoseStamped or PointStamped"),
        ("geometry_msgs/PoseStamped", b"not json", "unreadable"),
        ("geometry_msgs/PoseStamped", b'{"pose": {}}', "unreadable"),
        ("geometry_msgs/PoseStamped", json.dumps({**pose, "header": {"frame_id": "odom"}}).encode(),
         "frame 'odom'"),
        ("geometry_msgs/PointStamped", b'{"point": {"x": NaN, "y": 0}}', "not finite"),
    ):  # fmt: skip
        with pytest.raises(ValueError, match=why):
            goal_from_message(schema, data, "map")
