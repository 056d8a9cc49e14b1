"""``travmap monitor --web/--foxglove`` against the real service fed by the simulator, on loopback.

The service is the real :class:`~service.orchestrator.Orchestrator` on one
Zenoh session, the robot is :func:`service.sim_node.run_sim_node` on another
(the short two-ramp scene of test_service.py), and the monitor is
:func:`service.cli.monitor.run_monitor` on a third, like an operator's
laptop. The page is loaded in headless Chromium (driven over the DevTools
protocol); Foxglove is spoken to with a plain ``websockets`` client using
the ``foxglove.sdk.v1`` subprotocol, decoding the protobuf with the schema
the server advertises. The tests share one drive (the module's ``drive``
fixture: one service and simulator run; the page's test first, the
monitor's restart last, as it loses the robot's pose). Both views also plan:
a goal set on the page (a shift-click in Chromium, ``/api/plan`` for
Foxglove's test) is planned from the robot's pose by the service's
``map/plan``, drawn and sent to Foxglove.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import io
import json
import math
import os
import struct
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import pytest_asyncio
from integration.test_service import SMALL_CAMERA, SMALL_LIDAR, _scene

from schemas.codec import decode, encode
from schemas.messages import CellExplanationMsg, CellQuery, GridMap, GridWindow
from schemas.windows import GridAssembler
from service.cli.demo import free_port
from service.cli.monitor import MAP_TOPICS, MonitorOptions, MonitorState, run_monitor
from service.cli.plan import query_plan
from service.perception import PoolSegmenter as ZenohSegmenter
from service.pipelines import Orchestrator
from service.render import LAYERS, lut
from service.runtime.bus import Bus, BusConfig
from service.runtime.config import ServiceConfig
from service.runtime.keys import Keys
from service.sim_node import run_sim_node
from service.web.live import pose_xy_yaw
from workers.perception.openai_vlm import OpenAIVLM
from workers.sim.scene import Scene

# One event loop for the module: the drive fixture's sessions live across its tests, which
# xdist keeps on one worker.
pytestmark = [pytest.mark.asyncio(loop_scope="module"), pytest.mark.xdist_group("test_live_view")]

REPO = Path(__file__).resolve().parents[2]
#: Set to write the page's screenshot to docs/ (the README's picture): `make docs-screenshot`.
DOCS_SHOT = os.environ.get("TRAVMAP_DOCS_SCREENSHOT") == "1"
RAMP_CELL = (5.4, 2.1)  # on the snow ramp (16.15 deg, mu 0.20)


@dataclass
class Env:
    keys: Keys
    sbus: Bus
    orch: Orchestrator
    state: MonitorState
    urls: dict[str, str]
    last: dict[str, GridMap] = field(default_factory=dict)
    restart_monitor: Any = None


async def _monitor(
    ep: str, options: MonitorOptions, state: MonitorState, stop: asyncio.Event
) -> tuple[asyncio.Task[int], dict[str, str]]:
    got: asyncio.Future[dict[str, str]] = asyncio.get_running_loop().create_future()
    task = asyncio.create_task(
        run_monitor(
            BusConfig(mode="client", connect=(ep,), shared_memory=False), state.keys, options,
            out=io.StringIO(), stop=stop, ready=got.set_result, state=state,
        )
    )  # fmt: skip
    done, _ = await asyncio.wait([task, got], timeout=45.0, return_when=asyncio.FIRST_COMPLETED)
    assert got in done, f"the monitor did not start: {task.result() if task.done() else '?'}"
    return task, got.result()


@contextlib.asynccontextmanager
async def live_run(
    scene: Scene, *, web: bool = True, foxglove: bool = False, rate: float = 1.0
) -> AsyncIterator[Env]:
    """Service + monitor up, the robot driven through ``scene``; yields after the run."""
    port, vport = free_port(), free_port()
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys()
    cfg = ServiceConfig().replace(
        vlm={"base_url": f"http://127.0.0.1:{vport}/v1", "min_interval_s": 0.2}
    )
    # A router with clients, as deployed (deploy/): the router forwards the robot's tf to
    # the monitor; two peers behind a router would not hear each other without gossip.
    async with Bus.open(BusConfig(mode="router", listen=(ep,), shared_memory=False)) as sbus:
        vlm = OpenAIVLM(base_url=cfg.vlm.base_url, timeout_s=20.0)
        orch = Orchestrator(cfg, sbus, keys, vlm, ZenohSegmenter(sbus, keys, timeout_s=2.0))
        stop_service, stop_monitor = asyncio.Event(), asyncio.Event()
        service = asyncio.create_task(orch.run(stop_service))
        state = MonitorState(keys=keys)
        options = MonitorOptions(
            interval_s=0.5,
            web=("127.0.0.1", 0) if web else None,
            foxglove=("127.0.0.1", free_port()) if foxglove else None,
        )
        monitor, urls = await _monitor(ep, options, state, stop_monitor)
        env = Env(keys=keys, sbus=sbus, orch=orch, state=state, urls=urls)

        async def restart_monitor() -> None:
            """Stop the monitor and start a new one on the same web port (a monitor restart)."""
            nonlocal monitor, stop_monitor
            stop_monitor.set()
            assert await asyncio.wait_for(monitor, 10.0) == 0
            web_port = int(env.urls["web page"].rstrip("/").rsplit(":", 1)[1])
            stop_monitor = asyncio.Event()
            env.state = MonitorState(keys=keys)
            again = MonitorOptions(interval_s=0.5, web=("127.0.0.1", web_port))
            monitor, env.urls = await _monitor(ep, again, env.state, stop_monitor)

        env.restart_monitor = restart_monitor
        # What the service published, as any subscriber on its own session sees it: each
        # stream's full grids and windows, assembled by the schema's own GridAssembler.
        subs = {
            t: sbus.subscribe(Keys.stream(f"{keys.root}/{t}"), maxsize=256, history=1)
            for t in MAP_TOPICS
        }

        async def keep(topic: str) -> None:
            asm = GridAssembler()
            async for s in subs[topic]:
                msg = decode(s.payload)
                assert isinstance(msg, GridMap | GridWindow)
                if asm.push(msg) and asm.grid is not None:
                    env.last[topic] = asm.grid

        keepers = [asyncio.create_task(keep(t)) for t in MAP_TOPICS]
        try:
            await run_sim_node(
                scene, BusConfig(mode="client", connect=(ep,), shared_memory=False), rate=rate,
                vlm_port=vport,
                vlm_latency_s=(0.5, 0.5), seg_latency_s=0.05, mu_noise=0.05, camera=SMALL_CAMERA,
                lidar=SMALL_LIDAR,
            )  # fmt: skip
            await asyncio.sleep(1.5)  # the last grids (friction and confidence are rate-capped)
            yield env
        finally:
            for t in keepers:
                t.cancel()
            stop_monitor.set()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(monitor, 10.0)
            stop_service.set()
            await service
            await vlm.aclose()


#: The page's plan line, #ff00ff (service/web/static/app.js, PLAN_COLOR): in no layer's table.
PLAN_RGB = (255, 0, 255)
#: The footprint radius the monitor plans the page's goals with (MonitorOptions.plan_radius_m).
PLAN_RADIUS_M = 0.3


def _robot_xy(env: Env) -> tuple[float, float]:
    assert env.state.live is not None
    assert env.state.live.pose is not None
    x, y, _ = pose_xy_yaw(env.state.live.pose)
    return x, y


async def _plannable_goal(env: Env, near: tuple[float, float]) -> tuple[float, float]:
    """A free known cell centre near ``near`` that map/plan reaches from the robot (metres)."""
    trav = env.last["map/traversability"]
    occ, spec = trav.layers["occupancy"], trav.spec
    ii, jj = np.nonzero((occ >= 0) & (occ <= 30))
    xy = np.column_stack([spec.origin_x + (jj + 0.5) * spec.resolution,
                          spec.origin_y + (ii + 0.5) * spec.resolution])  # fmt: skip
    order = np.argsort(np.hypot(xy[:, 0] - near[0], xy[:, 1] - near[1]))
    start = list(_robot_xy(env))
    for k in order[:40:4]:
        goal = [float(v) for v in xy[k]]
        req = {"start": start, "goal": goal, "options": {"radius_m": PLAN_RADIUS_M}}
        if (await query_plan(env.sbus, env.keys, req, timeout_s=5.0))["found"]:
            return goal[0], goal[1]
    msg = f"no plannable goal near {near} from the robot at {start}"
    raise AssertionError(msg)


async def _same_plan_from_the_service(env: Env, plan: dict[str, Any]) -> None:
    """``plan`` starts at the robot and is what map/plan answers for its start and goal."""
    res = env.last["map/traversability"].spec.resolution
    assert plan["found"] is True, plan["reason"]
    assert plan["start"] == pytest.approx(_robot_xy(env), abs=1e-6)
    wp = plan["waypoints"]
    assert math.dist(wp[0], plan["start"]) <= res  # the cell centres of start and goal
    assert math.dist(wp[-1], plan["goal"]) <= res
    req = {"start": plan["start"], "goal": plan["goal"], "options": {"radius_m": PLAN_RADIUS_M}}
    direct = await query_plan(env.sbus, env.keys, req, timeout_s=5.0)
    assert direct["cost"] == pytest.approx(plan["cost"], rel=1e-9)
    assert direct["length_m"] == pytest.approx(plan["length_m"], rel=1e-9)
    assert direct["waypoints"] == wp
    assert plan["params"]["radius_m"] == PLAN_RADIUS_M
    # Never onto a lethal or unknown cell of the map the service published.
    trav = env.last["map/traversability"]
    cells = [trav.spec.world_to_cell((x, y)) for x, y in wp]
    occ = np.array([trav.layers["occupancy"][int(i), int(j)] for i, j in cells])
    assert ((occ >= 0) & (occ < 100)).all()


def _lut_colors(layer: str) -> set[tuple[int, int, int]]:
    return {tuple(int(v) for v in c) for c in LAYERS[layer].colors()[1:]}


def _png(data: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    return np.ascontiguousarray(img[..., ::-1])  # RGB


def _count_colors(rgb: np.ndarray, colors: set[tuple[int, int, int]]) -> int:
    flat = rgb.reshape(-1, 3).astype(np.int64)
    keys = flat[:, 0] << 16 | flat[:, 1] << 8 | flat[:, 2]
    want = np.array([r << 16 | g << 8 | b for r, g, b in colors], dtype=np.int64)
    return int(np.isin(keys, want).sum())


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def drive() -> AsyncIterator[Env]:
    """The drive the module's tests share: the short two-ramp scene from (0, 0) to (8, 0),
    the monitor serving the page and Foxglove; yields once the robot stopped."""
    async with live_run(_scene(waypoints=[[0.0, 0.0], [8.0, 0.0]]), foxglove=True) as env:
        yield env


@pytest.mark.timeout(180)
async def test_page_shows_the_map_explains_a_ramp_cell_and_plans(
    chromium: str, tmp_path: Path, drive: Env
) -> None:
    from service.web.chromium import Chromium

    env = drive
    async with Chromium.launch(binary=chromium) as browser:
        url = env.urls["web page"]
        await browser.goto(url)
        await browser.wait_for("document.body.dataset.seq > 0", timeout_s=15.0)
        trav = env.last["map/traversability"]

        # The monitor's reconstruction (full grids + windows) equals the service's grids,
        # layer by layer, and its traversability is the service's map itself.
        assert env.state.live is not None
        for topic in MAP_TOPICS:
            mine, theirs = env.state.live.layers[topic].grid, env.last[topic]
            assert mine.seq == theirs.seq, topic
            assert mine.spec == theirs.spec
            for name, arr in theirs.layers.items():
                np.testing.assert_array_equal(mine.layers[name], arr, err_msg=f"{topic}/{name}")
        occ = env.orch.rt.map.layers["trav"]
        from workers.traversability import to_occupancy_int8

        np.testing.assert_array_equal(trav.layers["occupancy"], to_occupancy_int8(occ))

        # The page drew the service's newest traversability grid.
        await browser.wait_for(f"document.body.dataset.seq == {trav.seq}", timeout_s=5.0)
        shot = _png(await browser.screenshot())
        if DOCS_SHOT:
            (REPO / "docs").mkdir(exist_ok=True)
        r = await browser.evaluate(
            "(() => { const b = document.getElementById('map').getBoundingClientRect();"
            " const l = document.getElementById('legend').getBoundingClientRect();"
            " return [b.left, b.top, b.width, b.height, l.left, l.top, l.width, l.height]; })()"
        )
        mx, my, mw, mh, lx, ly, lw, lh = (round(v) for v in r)
        map_px = shot[my : my + mh, mx : mx + mw]
        known = int((trav.layers["occupancy"] >= 0).sum())
        trav_colors = _lut_colors("traversability")
        # Not blank: the known cells' colours cover at least their share of the map's pixels.
        n_colored = _count_colors(map_px, trav_colors)
        assert n_colored > 0.5 * known, (n_colored, known)
        assert len({tuple(p) for p in map_px.reshape(-1, 3)[::7].tolist()}) > 5
        # Unknown is grey; the legend holds the whole ramp (both ends) from the same table.
        assert _count_colors(map_px, {(90, 90, 90)}) > 1000
        legend_px = shot[ly : ly + lh, lx : lx + lw]
        colors = LAYERS["traversability"].colors()
        for code in (1, 128, 255):
            c = tuple(int(v) for v in colors[code])
            assert _count_colors(legend_px, {c}) > 0, (code, c)
        text = await browser.evaluate("document.body.innerText")
        for word in ("legend: O_trav", "unknown", "interpolated", "service", "workers", " m"):
            assert word in text, word
        # The robot's pose and path came from tf: it ends near the end of the drive (8, 0).
        pose = await browser.wait_for(
            "__travmap.pose && __travmap.path.length > 10 && __travmap.pose"
        )
        assert pose["x"] == pytest.approx(8.0, abs=0.5)
        assert pose["y"] == pytest.approx(0.0, abs=0.3)
        assert "sim-segmenter" in text  # the worker (gone after the run: "(gone)")

        # Hovering the ramp cell shows its alpha and mu, as the service explains them.
        answer = await env.sbus.get(
            env.keys.map_explain, encode(CellQuery(x=RAMP_CELL[0], y=RAMP_CELL[1])), timeout_s=2.0
        )
        fields = decode(answer[0].payload, CellExplanationMsg).fields
        assert isinstance(fields["alpha_deg"], float)
        assert isinstance(fields["mu"], float)
        assert fields["alpha_deg"] == pytest.approx(16.15, abs=3.0)
        x, y = await browser.evaluate(f"__travmap.worldToPage({RAMP_CELL[0]}, {RAMP_CELL[1]})")
        await browser.mouse_move(x, y)
        alpha = await browser.wait_for(
            "document.querySelector('#explain td[data-field=alpha]')?.innerText"
        )
        mu = await browser.evaluate(
            "document.querySelector('#explain td[data-field=mu]').innerText"
        )
        assert alpha == f"{fields['alpha_deg']:.1f} deg"
        assert mu == f"{fields['mu']:.3f}"
        cell = await browser.evaluate(
            "document.querySelector('#explain td[data-field=cell]').innerText"
        )
        assert f"i={fields['i']} j={fields['j']}" in cell
        # A plain click pins the cell, as before; it sets no goal.
        await browser.click(x, y)
        await browser.wait_for("__travmap.pinned", timeout_s=2.0)
        assert await browser.evaluate("__travmap.plan === null && __travmap.goalAsked === null")

        # Click to plan: a shift-click sets the goal, the path is drawn from the robot with
        # its cost, and it is what map/plan answers (here from the service's own session).
        goal = await _plannable_goal(env, near=(3.0, 1.0))
        gx, gy = await browser.evaluate(f"__travmap.worldToPage({goal[0]}, {goal[1]})")
        await browser.click(gx, gy, shift=True)
        plan = await browser.wait_for(
            "__travmap.plan && !__travmap.goalAsked && __travmap.plan", timeout_s=10.0
        )
        await _same_plan_from_the_service(env, plan)
        # The goal is where the click landed: within a pixel or two of the cell centre.
        assert plan["goal"] == pytest.approx(goal, abs=0.1)
        shown = await browser.evaluate(
            "[...document.querySelectorAll('#plan td[data-field]')]"
            ".map((td) => [td.dataset.field, td.innerText])"
        )
        shown = dict(shown)
        assert shown["cost"] == f"{plan['cost']:.2f}"
        assert shown["length"] == f"{plan['length_m']:.2f} m"
        assert shown["cells"] == str(len(plan["waypoints"]))
        await asyncio.sleep(0.2)  # the next frame draws it
        shot_bytes = await browser.screenshot()
        shot = _png(shot_bytes)
        # The magenta line runs along the waypoints (sampled between the ends, where the
        # robot's arrow and the goal's ring cover it).
        wp = plan["waypoints"]
        hits = 0
        inner = wp[len(wp) // 5 : len(wp) - len(wp) // 5]
        for px, py in inner:
            cx, cy = await browser.evaluate(f"__travmap.worldToPage({px}, {py})")
            near = shot[round(cy) - 1 : round(cy) + 2, round(cx) - 1 : round(cx) + 2]
            hits += _count_colors(near, {PLAN_RGB}) > 0
        assert hits >= 0.9 * len(inner), (hits, len(inner))
        assert _count_colors(shot, {PLAN_RGB}) > 2 * len(wp)
        (tmp_path / "live_page.png").write_bytes(shot_bytes)
        if DOCS_SHOT:
            (REPO / "docs" / "live_page.png").write_bytes(shot_bytes)

        # "set goal" on: a plain click sets the goal too. "clear" forgets it, here and in
        # the monitor (every view).
        await browser.evaluate("document.getElementById('goal-mode').click()")
        goal2 = await _plannable_goal(env, near=(6.5, -0.8))
        gx, gy = await browser.evaluate(f"__travmap.worldToPage({goal2[0]}, {goal2[1]})")
        await browser.click(gx, gy)
        plan2 = await browser.wait_for(
            "__travmap.plan && !__travmap.goalAsked && "
            f"Math.abs(__travmap.plan.goal[0] - {goal2[0]}) < 0.1 && __travmap.plan",
            timeout_s=10.0,
        )
        await _same_plan_from_the_service(env, plan2)
        await browser.evaluate("document.getElementById('plan-clear').click()")
        await browser.wait_for(
            "__travmap.plan === null && document.getElementById('plan').innerText"
            ".includes('no goal set')",
            timeout_s=5.0,
        )
        assert env.state.live is not None
        for _ in range(100):
            if env.state.live.plan is None:
                break
            await asyncio.sleep(0.05)
        assert env.state.live.plan is None

        # A layer switch redraws with that layer's colours.
        await browser.evaluate("document.querySelector('button[data-layer=slope]').click()")
        await browser.wait_for("__travmap.drawnSeq.slope > 0", timeout_s=5.0)
        await asyncio.sleep(0.3)
        slope_px = _png(await browser.screenshot())[my : my + mh, mx : mx + mw]
        assert _count_colors(slope_px, _lut_colors("slope")) > 0.5 * known
        legend = await browser.evaluate("document.getElementById('legend-title').innerText")
        assert "slope (deg)" in legend

        # The material layer: ids from map/friction, their names learnt from map/explain.
        await browser.evaluate("document.querySelector('button[data-layer=material]').click()")
        names = await browser.wait_for(
            "Object.values(__travmap.names).join(',').includes('snow') && "
            "document.getElementById('legend-extra').innerText",
            timeout_s=10.0,
        )
        assert "white snow" in names
        assert "grey concrete" in names


class _Json:
    @staticmethod
    def FromString(data: bytes) -> Any:
        return json.loads(data)


class FoxgloveClient:
    """Enough of the foxglove.sdk.v1 protocol to subscribe and decode protobuf messages."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.channels: dict[str, dict[str, Any]] = {}
        self._classes: dict[int, Any] = {}
        self._inbox: dict[int, list[bytes]] = {}

    async def advertised(self, topics: set[str], timeout_s: float = 10.0) -> None:
        async def read() -> None:
            while not topics <= set(self.channels):
                msg = await self.ws.recv()
                if isinstance(msg, str):
                    m = json.loads(msg)
                    if m.get("op") == "advertise":
                        for ch in m["channels"]:
                            self.channels[ch["topic"]] = ch

        await asyncio.wait_for(read(), timeout_s)

    def _message_class(self, ch: dict[str, Any]) -> Any:
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

        fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(ch["schema"]))
        pool = descriptor_pool.DescriptorPool()
        pending = list(fds.file)
        while pending:  # dependencies first, whatever order they came in
            f = pending.pop(0)
            try:
                pool.Add(f)
            except TypeError:
                pending.append(f)
        return message_factory.GetMessageClass(pool.FindMessageTypeByName(ch["schemaName"]))

    async def subscribe(self, topic: str, sub_id: int) -> None:
        ch = self.channels[topic]
        assert ch["encoding"] in ("protobuf", "json"), ch["encoding"]
        if ch["encoding"] == "json":
            self._classes[sub_id] = _Json
        else:
            self._classes[sub_id] = self._message_class(ch)
        await self.ws.send(json.dumps(
            {"op": "subscribe", "subscriptions": [{"id": sub_id, "channelId": ch["id"]}]}
        ))  # fmt: skip

    async def next_message(self, sub_id: int, timeout_s: float = 10.0) -> Any:
        async def read() -> Any:
            # Messages of other subscriptions wait in their inbox.
            while not self._inbox.get(sub_id):
                msg = await self.ws.recv()
                if isinstance(msg, bytes) and msg[0] == 0x01:
                    sid = struct.unpack_from("<I", msg, 1)[0]
                    self._inbox.setdefault(sid, []).append(msg[13:])
            return self._classes[sub_id].FromString(self._inbox[sub_id].pop(0))

        return await asyncio.wait_for(read(), timeout_s)


@pytest.mark.timeout(120)
async def test_foxglove_client_receives_grids_matching_the_service_map(drive: Env) -> None:
    import httpx
    from websockets.asyncio.client import connect

    env = drive
    url = env.urls["foxglove"]
    async with connect(url, subprotocols=["foxglove.sdk.v1"], max_size=2**26) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        fox = FoxgloveClient(ws)
        topics = {"/travmap/traversability", "/travmap/slope", "/tf", "/travmap/path",
                  "/travmap/lidar", "/travmap/health", "/travmap/friction",
                  "/travmap/confidence", "/travmap/materials"}  # fmt: skip
        await fox.advertised(topics)
        assert fox.channels["/travmap/traversability"]["schemaName"] == "foxglove.Grid"
        await fox.subscribe("/travmap/traversability", 1)
        await fox.subscribe("/travmap/slope", 2)
        await fox.subscribe("/tf", 3)
        await fox.subscribe("/travmap/lidar", 4)
        await fox.subscribe("/travmap/health", 5)
        grid = await fox.next_message(1)
        slope = await fox.next_message(2)
        tf = await fox.next_message(3)
        cloud = await fox.next_message(4)
        health = await fox.next_message(5)
        # A goal set on the page (its /api/plan, as a shift-click asks) reaches Foxglove.
        goal = await _plannable_goal(env, near=(1.5, 1.0))
        async with httpx.AsyncClient(timeout=10.0) as http:
            r = await http.get(env.urls["web page"] + "api/plan",
                               params={"x": goal[0], "y": goal[1]})  # fmt: skip
        assert r.status_code == 200, r.text
        plan = r.json()
        await _same_plan_from_the_service(env, plan)
        await fox.subscribe("/travmap/plan", 6)
        await fox.subscribe("/travmap/plan_info", 7)
        plan_poses = await fox.next_message(6)
        plan_info = await fox.next_message(7)

    trav = env.last["map/traversability"]
    spec = trav.spec
    assert grid.column_count == spec.width
    assert grid.cell_size.x == pytest.approx(spec.resolution)
    assert (grid.pose.position.x, grid.pose.position.y) == pytest.approx(
        (spec.origin_x, spec.origin_y)
    )
    assert grid.frame_id == spec.frame
    names = [f.name for f in grid.fields]
    assert names == ["value", "red", "green", "blue", "alpha"]
    cells = np.frombuffer(
        grid.data, dtype=[("value", "<f4"), ("rgb", "u1", 3), ("alpha", "u1")]
    ).reshape(len(grid.data) // grid.row_stride, grid.column_count)
    occ = trav.layers["occupancy"]
    assert cells.shape == occ.shape
    known = occ >= 0
    assert known.sum() > 100
    np.testing.assert_array_equal(cells["value"][known], occ[known].astype(np.float32))
    assert np.isnan(cells["value"][~known]).all()
    assert (cells["alpha"][~known] == 0).all()
    # The colours are the shared table's: code = 1 + round(value / 100 * 254).
    code = 1 + np.rint(occ[known] / 100.0 * 254).astype(np.int64)
    np.testing.assert_array_equal(cells["rgb"][known], lut("trav")[code])

    slope_cells = np.frombuffer(slope.data, dtype=[("value", "<f4"), ("rgba", "u1", 4)])
    alpha = env.last["map/slope"].layers["alpha"]
    np.testing.assert_allclose(
        slope_cells["value"].reshape(alpha.shape), np.degrees(alpha), rtol=1e-5,
        equal_nan=True,
    )  # fmt: skip
    frames = {(t.parent_frame_id, t.child_frame_id) for t in tf.transforms}
    assert ("map", "base_link") in frames
    pose = next(t for t in tf.transforms if t.child_frame_id == "base_link")
    assert 0.0 <= pose.translation.x <= 8.5  # somewhere on the drive from x=0 to x=8
    assert ("base_link", "lidar") in frames  # the mount, from tf_static
    # The scan, every k-th point: 32 beams x 256 columns fit, so all of them came.
    n_points = len(cloud.data) // cloud.point_stride
    assert cloud.frame_id == "lidar"
    assert 0 < n_points <= 32 * 256
    xyz = np.frombuffer(cloud.data, "<f4").reshape(n_points, 3)
    assert np.isfinite(xyz).all()
    assert health["service"] == "up"
    assert health["nodes"]["travmap"]["counters"]["scans"] > 10
    # The plan: its waypoints as poses in the map frame, its cost and length as JSON.
    assert fox.channels["/travmap/plan"]["schemaName"] == "foxglove.PosesInFrame"
    assert plan_poses.frame_id == spec.frame
    xy = [[p.position.x, p.position.y] for p in plan_poses.poses]
    np.testing.assert_allclose(xy, plan["waypoints"], rtol=0, atol=1e-9)
    assert plan_info["cost"] == plan["cost"]
    assert plan_info["length_m"] == plan["length_m"]
    assert plan_info["start"] == plan["start"]
    assert plan_info["goal"] == plan["goal"]


@pytest.mark.timeout(120)
async def test_the_page_reconnects_after_the_monitor_restarts(chromium: str, drive: Env) -> None:
    """Last in the module: the monitor that comes back never hears the (stopped) robot's tf."""
    from service.web.chromium import Chromium

    async with Chromium.launch(binary=chromium) as browser:
        await browser.goto(drive.urls["web page"])
        await browser.wait_for("document.body.dataset.seq > 0", timeout_s=15.0)
        # A page that opens late is sent the plan the others drew (the last test's goal).
        await browser.wait_for("__travmap.plan && __travmap.plan.found", timeout_s=5.0)
        # The monitor restarts (as with its service on the robot): the page reconnects alone,
        # and forgets the plan the old monitor held.
        await drive.restart_monitor()
        await browser.wait_for("__travmap.reconnects >= 1 && __travmap.connected", timeout_s=15.0)
        await browser.wait_for("__travmap.health && __travmap.health.service === 'up'")
        assert await browser.evaluate("__travmap.plan === null")
