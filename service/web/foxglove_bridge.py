"""``travmap monitor --foxglove``: the live map for Foxglove, over foxglove-sdk's WebSocket server.

Offline: the SDK serves ``ws://HOST:PORT`` (subprotocol ``foxglove.sdk.v1``)
and Foxglove (desktop or app.foxglove.dev) connects to it with "Open
connection -> Foxglove WebSocket". Channels (all in the ``map`` frame unless
said):

==========================  ====================  ===========================================
topic                       schema                what
==========================  ====================  ===========================================
/travmap/traversability     foxglove.Grid         O_trav 0..100 (``value``), NaN unknown
/travmap/slope              foxglove.Grid         slope, degrees
/travmap/friction           foxglove.Grid         mu
/travmap/confidence         foxglove.Grid         confidence 0..1
/tf                         foxglove.FrameTrans.  ``map -> base_link`` (``tf``) and the mounts
/travmap/path               foxglove.PosesInFrame the robot's path so far
/travmap/plan               foxglove.PosesInFrame the plan to the goal set on the web page:
                                                  the waypoints, each facing the next
                                                  (empty when no path was found)
/travmap/plan_info          JSON                  that plan's reply without its waypoints:
                                                  found, code, reason, length_m, cost,
                                                  worst_cell, start, goal, params
                                                  (code ``cleared`` once the goal is)
/travmap/lidar              foxglove.PointCloud   the newest scan, every k-th point (sensor frame)
/travmap/health             JSON                  the health panel's data (rates, drops, ...)
/travmap/materials          JSON                  the VLM's newest materials (name, mu, conf.)
==========================  ====================  ===========================================

Goals from Foxglove: with a :class:`~service.web.goal.GoalPlanner` the server
offers ``clientPublish`` (JSON), so the 3D panel's publish tool sets the goal
as a shift-click on the page does: a *Pose* (``geometry_msgs/PoseStamped``,
default topic ``/move_base_simple/goal``) or a *Point* (``PointStamped``,
``/clicked_point``) in the map frame, on any topic. The plan comes back on
``/travmap/plan``.

Every grid carries five fields per cell: ``value`` (float32, the layer in
its display unit, NaN unknown) and ``red``, ``green``, ``blue``, ``alpha``
(uint8): the colours of :mod:`service.render`, so Foxglove's "RGBA fields"
colour mode shows the same colours as the PNGs and the web page (the layout
in deploy/foxglove/ selects it); unknown cells are transparent.

Nothing is encoded for a channel nobody subscribed to (``has_sinks``), so an
idle bridge costs almost nothing.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
import time
from typing import Any, Final

import numpy as np
import numpy.typing as npt
from foxglove.websocket import ServerListener

from service.render import LayerStyle, codes
from service.web.goal import GoalPlanner, PlanLookupError, goal_from_message
from service.web.live import LayerState, LiveMap

__all__ = ["GRID_LAYERS", "TOPICS", "FoxgloveBridge", "grid_cells", "layout"]

log = logging.getLogger(__name__)

#: The layers sent as foxglove.Grid, and their topics.
GRID_LAYERS: Final = ("traversability", "slope", "friction", "confidence")
TOPICS: Final = {
    **{name: f"/travmap/{name}" for name in GRID_LAYERS},
    "tf": "/tf",
    "path": "/travmap/path",
    "plan": "/travmap/plan",
    "plan_info": "/travmap/plan_info",
    "lidar": "/travmap/lidar",
    "health": "/travmap/health",
    "materials": "/travmap/materials",
}
#: At most this many points of a scan are sent.
MAX_CLOUD_POINTS: Final = 20_000
#: Seconds between two checks for changes (grids are sent at most this often per layer).
PERIOD_S: Final = 0.1
CELL_STRIDE: Final = 8  # float32 value + 4 x uint8 colour


def grid_cells(style: LayerStyle, raw: npt.NDArray[Any]) -> bytes:
    """The Grid's ``data``: per cell float32 value (display unit, NaN unknown) then RGBA uint8.

    Rows in grid order (row 0 = lowest y), which is what foxglove.Grid expects
    with the grid's pose at the grid's lower-left corner.
    """
    values = style.values(raw).astype(np.float32)
    c = codes(style, values)
    rgb = style.colors()[c]
    h, w = values.shape
    out = np.empty((h, w, CELL_STRIDE), dtype=np.uint8)
    out[..., :4] = values.reshape(h, w, 1).view(np.uint8)
    out[..., 4:7] = rgb
    out[..., 7] = np.where(c == 0, 0, 255)
    return out.tobytes()


class _Listener(ServerListener):
    """The SDK's callbacks (called on its threads): note which topics got a new subscriber.

    The map is state, not a stream: a new subscriber gets the current grids at
    once, instead of waiting for the next change.
    """

    def __init__(self, on_goal: Any = None) -> None:
        self._lock = threading.Lock()
        self._topics: set[str] = set()
        #: (client id, client channel id) -> the schema name it advertised
        self._client_channels: dict[tuple[int, int], str] = {}
        #: called (on the SDK's thread) with (schema name, JSON bytes) of a client's message
        self._on_goal = on_goal

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self._topics.add(str(channel.topic))

    def on_client_advertise(self, client: Any, channel: Any) -> None:
        with self._lock:
            self._client_channels[(int(client.id), int(channel.id))] = str(channel.schema_name)

    def on_client_unadvertise(self, client: Any, client_channel_id: int) -> None:
        with self._lock:
            self._client_channels.pop((int(client.id), int(client_channel_id)), None)

    def on_message_data(self, client: Any, client_channel_id: int, data: bytes) -> None:
        with self._lock:
            schema = self._client_channels.get((int(client.id), int(client_channel_id)))
        if schema is not None and self._on_goal is not None:
            self._on_goal(schema, bytes(data))

    def take(self) -> set[str]:
        with self._lock:
            out, self._topics = self._topics, set()
        return out


class FoxgloveBridge:
    """Publishes ``live`` on a foxglove-sdk WebSocket server at ``host:port`` (0: any port)."""

    def __init__(
        self,
        live: LiveMap,
        *,
        host: str = "127.0.0.1",
        port: int = 8765,
        goal: GoalPlanner | None = None,
    ) -> None:
        self.live = live
        self.goal = goal
        #: goals Foxglove published that were planned / refused (wrong type, frame, no pose)
        self.goals_taken = 0
        self.goals_refused = 0
        self.host, self._port = host, port
        self._server: Any = None
        self._task: asyncio.Task[None] | None = None
        self._seen: dict[str, int] = {}
        self.sent: dict[str, int] = dict.fromkeys(TOPICS, 0)

    @property
    def port(self) -> int:
        return int(self._server.port) if self._server is not None else self._port

    async def start(self) -> None:
        """Start the server and the publishing task; OSError when the port cannot be bound."""
        import foxglove
        from foxglove import channels as fc
        from foxglove.websocket import Capability

        self._ctx = foxglove.Context()
        self._loop = asyncio.get_running_loop()
        self._listener = _Listener(self._goal_message if self.goal is not None else None)
        publish = self.goal is not None  # clients may publish goals (JSON, as Foxglove does)
        try:
            self._server = foxglove.start_server(
                name="travmap", host=self.host, port=self._port, context=self._ctx,
                server_listener=self._listener,
                capabilities=[Capability.ClientPublish] if publish else None,
                supported_encodings=["json"] if publish else None,
            )  # fmt: skip
        except Exception as exc:  # the SDK raises its own error type for a bind failure
            msg = f"cannot start the Foxglove server on {self.host}:{self._port}: {exc}"
            raise OSError(msg) from None
        ctx = self._ctx
        self._grids = {name: fc.GridChannel(TOPICS[name], context=ctx) for name in GRID_LAYERS}
        self._tf = fc.FrameTransformsChannel(TOPICS["tf"], context=ctx)
        self._path = fc.PosesInFrameChannel(TOPICS["path"], context=ctx)
        self._plan = fc.PosesInFrameChannel(TOPICS["plan"], context=ctx)
        self._plan_info = foxglove.Channel(TOPICS["plan_info"], context=ctx)
        self._cloud = fc.PointCloudChannel(TOPICS["lidar"], context=ctx)
        self._health = foxglove.Channel(TOPICS["health"], context=ctx)
        self._materials = foxglove.Channel(TOPICS["materials"], context=ctx)
        self._task = asyncio.create_task(self._run())

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
        if self._server is not None:
            self._server.stop()

    async def __aenter__(self) -> FoxgloveBridge:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def _run(self) -> None:
        last_health = 0.0
        while True:
            await asyncio.sleep(PERIOD_S)
            try:
                self.publish_changes()
                if time.monotonic() - last_health >= 1.0:
                    last_health = time.monotonic()
                    self._log_health()
            except Exception:
                # One bad message must not end the bridge; it is logged and the next tick tries.
                log.exception("foxglove bridge: publishing failed")

    def _goal_message(self, schema: str, data: bytes) -> None:
        """A client's message (the SDK's thread): plan to it on the event loop."""
        self._loop.call_soon_threadsafe(self._take_goal, schema, data)

    def _take_goal(self, schema: str, data: bytes) -> None:
        assert self.goal is not None
        trav = self.live.layers.get("map/traversability")
        frame = trav.grid.spec.frame if trav is not None else "map"
        try:
            x, y = goal_from_message(schema, data, frame)
        except ValueError as exc:
            self.goals_refused += 1
            log.warning("foxglove: ignored a published goal: %s", exc)
            return
        task = asyncio.ensure_future(self.goal.set(x, y))
        task.add_done_callback(self._goal_done)

    def _goal_done(self, task: asyncio.Future[dict[str, Any]]) -> None:
        if task.cancelled():
            return
        exc = task.exception()
        if isinstance(exc, PlanLookupError):
            self.goals_refused += 1
            log.warning("foxglove: cannot plan to the published goal: %s", exc)
        elif exc is not None:
            log.error("foxglove: planning a published goal failed", exc_info=exc)
        else:
            self.goals_taken += 1

    def _due(self, key: str, version: int) -> bool:
        if self._seen.get(key) == version:
            return False
        self._seen[key] = version
        return True

    def publish_changes(self) -> None:
        """Log whatever changed since the last call to the channels someone listens to."""
        live = self.live
        by_topic = {t: k for k, t in TOPICS.items()}
        for topic in self._listener.take():
            self._seen.pop(by_topic.get(topic, ""), None)  # send it again, now
        for name in GRID_LAYERS:
            style, st = live.layer(name)
            ch = self._grids[name]
            if st is not None and ch.has_sinks() and self._due(name, st.version):
                msg = self._grid(style, st)
                if msg is not None:
                    ch.log(msg, log_time=st.pub_ns)
                    self.sent[name] += 1
        tf_version = live.pose_version * 1000 + len(live.statics)
        if live.pose is not None and self._tf.has_sinks() and self._due("tf", tf_version):
            self._tf.log(self._transforms())
            self.sent["tf"] += 1
        if self._path.has_sinks() and self._due("path", live.path_version):
            self._path.log(self._poses())
            self.sent["path"] += 1
        plan = live.plan
        if plan is None and live.plan_version:  # cleared: an empty path, and why
            plan = {"found": False, "code": "cleared", "reason": "the goal was cleared",
                    "waypoints": []}  # fmt: skip
        if plan is not None and self._plan.has_sinks() and self._due("plan", live.plan_version):
            self._plan.log(self._plan_poses(plan))
            self.sent["plan"] += 1
        if (
            plan is not None
            and self._plan_info.has_sinks()
            and self._due("plan_info", live.plan_version)
        ):
            from service.web.server import _json_safe

            info = {k: v for k, v in plan.items() if k != "waypoints"}
            self._plan_info.log(json.dumps(_json_safe(info)))
            self.sent["plan_info"] += 1
        if (
            live.cloud is not None
            and self._cloud.has_sinks()
            and self._due("lidar", live.cloud_version)
        ):
            self._cloud.log(self._points())
            self.sent["lidar"] += 1
        m = live.materials
        if (
            m is not None
            and self._materials.has_sinks()
            and self._due("materials", live.materials_version)
        ):
            self._materials.log({
                "stamp_ns": m.stamp_ns, "source": m.source, "latency_s": m.latency_s,
                "materials": [{"name": x.name, "mu": x.mu, "confidence": x.confidence}
                              for x in m.materials],
            })  # fmt: skip
            self.sent["materials"] += 1

    def _log_health(self) -> None:
        if self._health.has_sinks():
            from service.web.server import _json_safe

            self._health.log(json.dumps(_json_safe(self.live.health_json())))
            self.sent["health"] += 1

    # -- messages ----------------------------------------------------------------------

    @staticmethod
    def _stamp(ns: int) -> Any:
        from foxglove.messages import Timestamp

        return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)

    def _grid(self, style: LayerStyle, st: LayerState) -> Any:
        from foxglove.messages import (
            Grid,
            PackedElementField,
            PackedElementFieldNumericType,
            Pose,
            Quaternion,
            Vector2,
            Vector3,
        )

        raw = st.grid.layers.get(style.field)
        if raw is None:
            return None
        spec = st.grid.spec
        u8 = PackedElementFieldNumericType.Uint8
        fields = [PackedElementField(name="value", offset=0,
                                     type=PackedElementFieldNumericType.Float32)]  # fmt: skip
        fields += [
            PackedElementField(name=n, offset=4 + k, type=u8)
            for k, n in enumerate(("red", "green", "blue", "alpha"))
        ]
        return Grid(
            timestamp=self._stamp(st.grid.stamp_ns),
            frame_id=spec.frame,
            pose=Pose(
                position=Vector3(x=spec.origin_x, y=spec.origin_y, z=0.0),
                orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
            ),
            column_count=spec.width,
            cell_size=Vector2(x=spec.resolution, y=spec.resolution),
            row_stride=spec.width * CELL_STRIDE,
            cell_stride=CELL_STRIDE,
            fields=fields,
            data=grid_cells(style, raw),
        )

    def _transforms(self) -> Any:
        from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Vector3

        out = []
        for t in [self.live.pose, *self.live.statics.values()]:
            if t is None:
                continue
            tr, q = t.translation, t.quaternion_xyzw
            out.append(
                FrameTransform(
                    timestamp=self._stamp(t.stamp_ns),
                    parent_frame_id=t.parent,
                    child_frame_id=t.child,
                    translation=Vector3(x=float(tr[0]), y=float(tr[1]), z=float(tr[2])),
                    rotation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
                )
            )
        return FrameTransforms(transforms=out)

    def _poses(self) -> Any:
        from foxglove.messages import Pose, PosesInFrame, Quaternion, Vector3

        frame = self.live.pose.parent if self.live.pose is not None else "map"
        z = float(self.live.pose.matrix[2, 3]) if self.live.pose is not None else 0.0
        ident = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
        return PosesInFrame(
            timestamp=self._stamp(time.time_ns()),
            frame_id=frame,
            poses=[Pose(position=Vector3(x=x, y=y, z=z), orientation=ident)
                   for x, y in self.live.path],
        )  # fmt: skip

    def _plan_poses(self, reply: dict[str, Any]) -> Any:
        """The plan's waypoints as poses in its frame, each facing the next (the last as
        the one before it): Foxglove draws them as a line, or as arrows."""
        from foxglove.messages import Pose, PosesInFrame, Quaternion, Vector3

        pts = [(float(x), float(y)) for x, y in reply.get("waypoints") or []]
        z = float(self.live.pose.matrix[2, 3]) if self.live.pose is not None else 0.0
        poses = []
        for k, (x, y) in enumerate(pts):
            a, b = (pts[k], pts[k + 1]) if k + 1 < len(pts) else (pts[k - 1], pts[k])
            half = 0.5 * math.atan2(b[1] - a[1], b[0] - a[0]) if len(pts) > 1 else 0.0
            q = Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))
            poses.append(Pose(position=Vector3(x=x, y=y, z=z), orientation=q))
        return PosesInFrame(timestamp=self._stamp(time.time_ns()),
                            frame_id=str(reply.get("frame") or "map"), poses=poses)  # fmt: skip

    def _points(self) -> Any:
        from foxglove.messages import (
            PackedElementField,
            PackedElementFieldNumericType,
            PointCloud,
            Pose,
            Quaternion,
            Vector3,
        )

        cloud = self.live.cloud
        assert cloud is not None
        xyz = cloud.xyz
        step = max(1, math.ceil(len(xyz) / MAX_CLOUD_POINTS))
        pts = np.ascontiguousarray(xyz[::step], dtype=np.float32)
        f32 = PackedElementFieldNumericType.Float32
        return PointCloud(
            timestamp=self._stamp(cloud.stamp_ns),
            frame_id=cloud.frame,
            pose=Pose(position=Vector3(x=0.0, y=0.0, z=0.0),
                      orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
            point_stride=12,
            fields=[PackedElementField(name=n, offset=4 * k, type=f32)
                    for k, n in enumerate("xyz")],
            data=pts.tobytes(),
        )  # fmt: skip


def layout() -> dict[str, Any]:
    """The Foxglove layout of deploy/foxglove/travmap.json: a 3D map with the
    four grids (traversability shown, the rest one click away), the path, the
    pose and the scan; the health and materials as raw messages beside it."""
    import foxglove.layouts as fl

    def grid(visible: bool) -> fl.BaseRendererGridTopicSettings:
        return fl.BaseRendererGridTopicSettings(
            visible=visible, color_mode="rgba-fields", frame_locked=True, draw_behind=True
        )

    topics: dict[str, Any] = {TOPICS[n]: grid(n == "traversability") for n in GRID_LAYERS}
    topics[TOPICS["path"]] = fl.BaseRendererPosesTopicSettings(visible=True)
    # The plan as a magenta line, as the page draws it (the path is the default style).
    topics[TOPICS["plan"]] = fl.BaseRendererPosesTopicSettings(
        visible=True, type="line", line_width=0.08, gradient=("#ff00ff", "#ff00ff")
    )
    topics[TOPICS["lidar"]] = fl.BaseRendererPointCloudTopicSettings(visible=True)
    three = fl.ThreeDeePanel(
        title="travmap: map, path, scan",
        config=fl.ThreeDeeConfig(
            follow_tf="map", fixed_frame="map", topics=topics,
            camera_state=fl.ThreeDeeCameraState(perspective=False, distance=40.0),
        ),
    )  # fmt: skip
    side = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(proportion=2, content=fl.RawMessagesPanel(
                title="health", config=fl.RawMessagesConfig(topic_path=TOPICS["health"],
                                                            expansion="all"))),
            fl.SplitItem(proportion=1, content=fl.RawMessagesPanel(
                title="VLM materials", config=fl.RawMessagesConfig(
                    topic_path=TOPICS["materials"], expansion="all"))),
            fl.SplitItem(proportion=1, content=fl.RawMessagesPanel(
                title="plan: length, cost, worst cell", config=fl.RawMessagesConfig(
                    topic_path=TOPICS["plan_info"], expansion="all"))),
        ],
    )  # fmt: skip
    lay = fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[fl.SplitItem(proportion=3, content=three), fl.SplitItem(proportion=1,
                                                                          content=side)],
        )
    )  # fmt: skip
    out: dict[str, Any] = json.loads(lay.to_json())
    return out
