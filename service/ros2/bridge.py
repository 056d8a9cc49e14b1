"""The ROS 2 bridge: our map out as Nav2's messages, ROS 2 sensors in, over rmw_zenoh.

It runs beside the service on the same :class:`~service.runtime.bus.Bus` (or in a
process of its own on the same network) and talks to the service only
through the bus, like any other subscriber:

**Out.** It subscribes to our map streams (``map/traversability/**``,
``map/slope/**``, ``map/friction/**``, with history, so it starts from the
cached full grids), keeps each with a :class:`~schemas.windows.GridAssembler`
and publishes, as ROS 2 node ``/<namespace>/travmap``:

* ``<topic>`` (default ``/traversability``) ``nav_msgs/OccupancyGrid``, the
  full grid at ``full_hz`` (default 1 Hz) when it changed, at once when the
  map's extent changed, and to every new subscriber from the TRANSIENT_LOCAL
  cache (depth 1: what Nav2's StaticLayer asks for by default);
* ``<topic>_updates`` ``map_msgs/OccupancyGridUpdate``, one per changed
  window, as the windows arrive (sensor rate) — Nav2's StaticLayer with
  ``subscribe_to_updates: true`` pastes them in — and, ``resend_s`` after
  each full grid, the cells changed since that grid was captured, once more
  (see "Nav2's StaticLayer" below);
* ``<topic>/slope`` and ``<topic>/friction`` (and their ``_updates``): the
  slope and friction layers as OccupancyGrids, scaled to 0..100 as
  :mod:`service.ros2.occupancy` documents;
* optionally ``<topic>/grid_map`` ``grid_map_msgs/GridMap`` with every
  layer (float32), at ``full_hz``.

**Nav2's StaticLayer** (navigation2 jazzy, ``static_layer.cpp``) applies
only the first full grid at once: ``incomingMap`` buffers every later one
and ``updateBounds``, in the costmap's next update cycle
(``update_frequency``, default 5 Hz), processes it. An update that arrives in
between is pasted into the layer's old grid and then overwritten by the
buffered grid, which was captured before it: without more, its cells stay
stale until the next full grid (up to ``1 / full_hz`` + a cycle). So after
every full grid the bridge collects the windows it sends, and ``resend_s``
later (more than one update cycle plus the link's latency: the layer has
applied the grid by then) sends their bounding box once more with the cells
as they are then. A change then reaches the costmap within
``resend_s`` + one cycle. ``tests/ros2/nav2_static_layer.py`` models the
layer and its update cycle from the Nav2 source; ``test_nav2_stream.py``
feeds it from this bridge.

**Puts off the loop.** Every ROS 2 put goes through one
:class:`~service.runtime.put_thread.PutThread` (in order; a topic's KEEP_LAST depth
waiting at most, the oldest pushed out and counted ``ros2_put_dropped``),
and its KEEP_LAST publishers use Zenoh's DROP as rmw_zenoh does: a stalled
subscriber link (a Nav2 process stopped in a debugger, a Wi-Fi link at its
limit) costs the service's event loop nothing.

Why a subscriber and not a hook in the publisher: the bridge then needs
nothing from the service but its keys, can run in another process (or
host), and what ROS 2 sees is exactly what every other subscriber sees. It
costs one msgpack decode per window (small) and per full grid (1 Hz).

**In.** With ``ingest``, it subscribes (with subscriber tokens, so ROS 2
publishers see a match) to a PointCloud2 topic, a colour Image (or
CompressedImage: a topic ending in ``/compressed``), a depth Image, a
CameraInfo, ``/tf`` and ``/tf_static``, converts them with
:mod:`service.ros2.convert` and publishes the results on our sensor keys,
where the service's pipelines take them. Static transforms are re-sent every
``static_period_s``, so a service that subscribes after they arrived still
gets them. A message that does not convert is counted (``ingest_errors``)
and logged once per topic; the bridge carries on.

**Goals in, paths out.** With a ``goal_topic`` (default ``/goal_pose``, what
RViz's "2D Goal Pose" publishes; on whether or not ``ingest`` is), every
``geometry_msgs/PoseStamped`` there is answered on ``plan_topic`` (default
``<topic>/plan``: ``/traversability/plan``) with a ``nav_msgs/Path``,
TRANSIENT_LOCAL depth 1 (a late Path display set to Transient Local still
sees the last plan). The start is the robot's current pose: the newest
``map -> ... -> base_frame`` chain on our ``tf`` / ``tf_static`` keys
(:class:`~service.ros2.goal.TfTree`; filled by this bridge's ``/tf``
ingest, or by the simulator). A goal in another frame (``odom``) is moved
into the map frame on the same tree. The path is planned by the service's
``map/plan`` queryable (:mod:`service.pipelines.planning`), not here, so
there is one planner; the request carries ``plan_options`` (the footprint
radius, ...). When there is no path (no robot pose yet, no map, the goal
off the map or on a lethal cell, no way through) an **empty** Path goes out,
so RViz clears the old line, and a warning names the reason; the counters
``goals``, ``plans`` and ``plans_empty`` count them.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from schemas.codec import decode, encode, publish_time
from schemas.errors import SchemaError
from schemas.messages import GridMap, GridWindow, Transform
from schemas.windows import GridAssembler
from service.ros2.errors import Ros2Error
from service.ros2.goal import (
    PATH,
    POSE_STAMPED,
    Goal,
    TfTree,
    goal_from_ros,
    path_cdr,
    path_poses,
    yaw_of,
)
from service.ros2.msgdefs import GRID_MAP, OCCUPANCY_GRID, OCCUPANCY_GRID_UPDATE, typestore
from service.ros2.occupancy import (
    friction_to_occupancy,
    grid_map_cdr,
    occupancy_grid_cdr,
    occupancy_update_cdr,
    slope_to_occupancy,
)
from service.ros2.odometry import (
    ODOMETRY,
    TWIST,
    TWIST_STAMPED,
    twist_from_odometry,
    twist_from_ros,
)
from service.ros2.rmw_zenoh import (
    MAP_QOS,
    SENSOR_QOS,
    TF_QOS,
    TF_STATIC_QOS,
    KeyStyle,
    QoS,
    Ros2Node,
    Ros2Publisher,
    Ros2Subscription,
    msgtype_of_dds,
    rmw_zenoh_congestion,
)
from service.runtime.bus import Bus, Publisher, Sample, Subscription
from service.runtime.keys import Keys
from service.runtime.put_thread import PutThread

__all__ = ["Ros2Bridge", "Ros2Options"]

log = logging.getLogger(__name__)

_POINTCLOUD2: Final = "sensor_msgs/msg/PointCloud2"
_IMAGE: Final = "sensor_msgs/msg/Image"
_COMPRESSED: Final = "sensor_msgs/msg/CompressedImage"
_CAMERA_INFO: Final = "sensor_msgs/msg/CameraInfo"
_TF: Final = "tf2_msgs/msg/TFMessage"


@dataclass(frozen=True, kw_only=True, slots=True)
class Ros2Options:
    """How travmap appears on ROS 2 (``--ros2`` and its options).

    Topic names without a leading ``/`` are relative to ``namespace``.
    An empty input topic turns that input off.
    """

    domain: int = 0
    namespace: str = "/"
    node: str = "travmap"
    topic: str = "/traversability"
    style: KeyStyle = "rmw_zenoh"
    full_hz: float = 1.0
    grid_map: bool = False
    ingest: bool = True
    lidar_topic: str = "/points"
    color_topic: str = "/camera/color/image_raw"
    depth_topic: str = "/camera/depth/image_rect_raw"
    info_topic: str = "/camera/color/camera_info"
    tf_topic: str = "/tf"
    tf_static_topic: str = "/tf_static"
    #: Wheel odometry (nav_msgs/Odometry) and velocity commands (Twist and TwistStamped).
    odom_topic: str = "/odom"
    cmd_vel_topic: str = "/cmd_vel"
    static_period_s: float = 2.0
    #: Seconds after a full grid to send again what changed since it was captured
    #: (0: never). More than the Nav2 costmap's update period (1 / update_frequency;
    #: 0.2 s by default) plus the link's latency; resends later than ``1 / full_hz``
    #: are not needed (the next full grid has those cells) and are skipped.
    resend_s: float = 0.25
    #: Goals in (geometry_msgs/PoseStamped; "" turns planning off) and the
    #: nav_msgs/Path out (None: ``<topic>/plan``).
    goal_topic: str = "/goal_pose"
    plan_topic: str | None = None
    #: The robot's frame: the path starts at ``T_map_base``'s origin.
    base_frame: str = "base_link"
    #: ``options`` of each ``map/plan`` request (``workers.planning.PlanParams`` fields).
    plan_options: dict[str, Any] | None = None
    #: How long to wait for the service's ``map/plan`` answer, s.
    plan_timeout_s: float = 2.0

    def __post_init__(self) -> None:
        if not self.full_hz > 0:
            msg = f"Ros2Options.full_hz must be > 0, got {self.full_hz}"
            raise ValueError(msg)
        if not self.resend_s >= 0:
            msg = f"Ros2Options.resend_s must be >= 0 s (0: off), got {self.resend_s}"
            raise ValueError(msg)
        if not self.topic:
            msg = "Ros2Options.topic must not be empty"
            raise ValueError(msg)
        if not self.plan_timeout_s > 0:
            msg = f"Ros2Options.plan_timeout_s must be > 0 s, got {self.plan_timeout_s}"
            raise ValueError(msg)
        if self.goal_topic and not self.base_frame.strip("/"):
            msg = "Ros2Options.base_frame must not be empty (the robot's frame on tf)"
            raise ValueError(msg)
        if self.plan_topic == "":
            msg = "Ros2Options.plan_topic must not be empty (None: <topic>/plan)"
            raise ValueError(msg)


@dataclass(frozen=True, slots=True)
class _Out:
    """One of our map streams on ROS 2: the layer to send and how to make it int8."""

    name: str
    layer: str
    to_int8: Callable[[Any], Any]


def _occupancy(values: Any) -> Any:
    return np.asarray(values, dtype=np.int8)


class Ros2Bridge:
    """See the module docstring. ``await bridge.run(stop)``; counters in ``stats``."""

    def __init__(self, bus: Bus, keys: Keys, options: Ros2Options | None = None) -> None:
        self.bus = bus
        self.keys = keys
        self.opts = options or Ros2Options()
        self.stats: Counter[str] = Counter()
        self.node = Ros2Node(
            bus,
            name=self.opts.node,
            namespace=self.opts.namespace,
            domain=self.opts.domain,
            style=self.opts.style,
        )
        self._streams: dict[str, _Out] = {
            keys.map_traversability: _Out("traversability", "occupancy", _occupancy),
            keys.map_slope: _Out("slope", "alpha", slope_to_occupancy),
            keys.map_friction: _Out("friction", "mu", friction_to_occupancy),
        }
        self._asm: dict[str, GridAssembler] = {k: GridAssembler() for k in self._streams}
        self._full_pubs: dict[str, Ros2Publisher] = {}
        self._update_pubs: dict[str, Ros2Publisher] = {}
        self._grid_map: Ros2Publisher | None = None
        self._sent_seq: dict[str, int] = {}
        self._sent_spec: dict[str, Any] = {}
        self._static: dict[str, Transform] = {}
        self._sensor_pubs: dict[str, Publisher] = {}
        self._warned: set[str] = set()
        self._tasks: list[asyncio.Task[None]] = []
        self._subs: list[Subscription] = []
        self._puts: PutThread | None = None
        # Per stream: the box (i0, i1, j0, j1) of the windows sent since the last full
        # grid, while its resend is due; and the timer of that resend.
        self._since_full: dict[str, tuple[int, int, int, int] | None] = {}
        self._resend_timer: dict[str, asyncio.TimerHandle] = {}
        self.tf = TfTree()
        self._plan_pub: Ros2Publisher | None = None

    # -- topics ---------------------------------------------------------------------
    def topic_of(self, stream_key: str) -> str:
        """The ROS 2 topic of one of our map streams (resolved: absolute)."""
        base = self.node.resolve(self.opts.topic)
        name = self._streams[stream_key].name
        return base if name == "traversability" else f"{base}/{name}"

    def _publisher(self, topic: str, msgtype: str, qos: QoS) -> Ros2Publisher:
        # KEEP_LAST: DROP, as rmw_zenoh declares it; a stalled subscriber loses samples
        # (the next full grid repairs them) instead of holding the put thread for 5 s.
        return self.node.publisher(topic, msgtype, qos, congestion=rmw_zenoh_congestion(qos))

    def _open_outputs(self) -> None:
        for key in self._streams:
            topic = self.topic_of(key)
            self._full_pubs[key] = self._publisher(topic, OCCUPANCY_GRID, MAP_QOS)
            # Nav2's StaticLayer subscribes to <map topic>_updates, reliable and volatile.
            self._update_pubs[key] = self._publisher(
                f"{topic}_updates", OCCUPANCY_GRID_UPDATE, QoS(depth=10)
            )
        if self.opts.grid_map:
            topic = f"{self.node.resolve(self.opts.topic)}/grid_map"
            self._grid_map = self._publisher(topic, GRID_MAP, MAP_QOS)

    # -- life cycle -----------------------------------------------------------------
    async def run(self, stop: asyncio.Event) -> None:
        """Bridge until ``stop`` is set; withdraws every token and entity on the way out."""
        self.node.open()
        self._puts = PutThread(f"ros2-put {self.opts.node}")
        try:
            self._open_outputs()
            for key in self._streams:
                sub = self.bus.subscribe(Keys.stream(key), maxsize=256, history=1)
                self._subs.append(sub)
                self._spawn(self._map_stream(key, sub), f"ros2-out {key}")
            self._spawn(self._full_loop(), "ros2-full")
            if self.opts.ingest:
                self._open_inputs()
            if self.opts.goal_topic:
                self._open_goals()
            await stop.wait()
        finally:
            for t in self._tasks:
                t.cancel()
            for h in self._resend_timer.values():
                h.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            for sub in self._subs:
                sub.close()
            # What is queued still goes out (the last full grid), a stalled link aside.
            await asyncio.to_thread(self._puts.close, 2.0)
            self.node.close()
            for p in self._sensor_pubs.values():
                p.close()

    def _spawn(self, coro: Awaitable[None], name: str) -> None:
        self._tasks.append(asyncio.ensure_future(coro))
        self._tasks[-1].set_name(name)

    # -- out ------------------------------------------------------------------------
    async def _map_stream(self, key: str, sub: Any) -> None:
        asm = self._asm[key]
        async for sample in sub:
            try:
                msg = decode(sample.payload)
            except SchemaError as exc:
                self._count_error(f"map {key}", exc)
                continue
            if not isinstance(msg, GridMap | GridWindow):
                continue
            if not asm.push(msg):
                continue
            if self._sent_spec.get(key) != asm.spec:
                # A new extent: Nav2 must get the full grid before any update of it.
                self._publish_full(key)
            elif isinstance(msg, GridWindow):
                self._publish_update(key, msg.layers, msg.window, msg)
            elif msg.window is not None:
                # A full grid also says what changed since the previous update: send that
                # window now too, rather than wait for the next full ROS grid.
                i0, i1, j0, j1 = msg.window
                part = {k: v[i0:i1, j0:j1] for k, v in msg.layers.items()}
                self._publish_update(key, part, msg.window, msg)

    def _publish_update(
        self,
        key: str,
        layers: dict[str, Any],
        window: tuple[int, int, int, int],
        msg: GridMap | GridWindow,
    ) -> None:
        out = self._streams[key]
        i0, i1, j0, j1 = window
        if out.layer not in layers or i1 <= i0 or j1 <= j0:
            return
        self._send_update(key, out.to_int8(layers[out.layer]), window, msg.stamp_ns, msg.spec.frame)
        if key in self._since_full:
            box = self._since_full[key]
            self._since_full[key] = window if box is None else (
                min(box[0], i0), max(box[1], i1), min(box[2], j0), max(box[3], j1)
            )  # fmt: skip

    def _send_update(
        self,
        key: str,
        values: Any,
        window: tuple[int, int, int, int],
        stamp_ns: int,
        frame: str,
    ) -> None:
        i0, _, j0, _ = window
        cdr = occupancy_update_cdr(
            np.ascontiguousarray(values), x=j0, y=i0, stamp_ns=stamp_ns, frame=frame
        )
        pub = self._update_pubs[key]
        self._put(pub, cdr)
        self.stats["ros2_updates"] += 1
        self.stats["ros2_update_bytes"] += len(cdr)

    def _put(self, pub: Ros2Publisher, cdr: bytes) -> None:
        """Hand the put to the put thread (never waits); depth: the topic's KEEP_LAST."""
        assert self._puts is not None, "the bridge is not running"
        self._puts.submit(pub.topic, functools.partial(pub.put, cdr), depth=max(pub.qos.depth, 1))

    def _resend(self, key: str, spec: Any) -> None:
        """The windows sent since the last full grid, once more, now that Nav2 applied it."""
        self._resend_timer.pop(key, None)
        box = self._since_full.pop(key, None)
        grid = self._asm[key].grid
        out = self._streams[key]
        if box is None or grid is None or grid.spec != spec or out.layer not in grid.layers:
            return  # nothing sent since, or a new extent (whose full grid has it all)
        i0, i1, j0, j1 = box
        values = out.to_int8(grid.layers[out.layer][i0:i1, j0:j1])
        self._send_update(key, values, box, grid.stamp_ns, grid.spec.frame)
        self.stats["ros2_resends"] += 1

    def _publish_full(self, key: str) -> None:
        grid = self._asm[key].grid
        out = self._streams[key]
        if grid is None or out.layer not in grid.layers:
            return
        cdr = occupancy_grid_cdr(
            out.to_int8(grid.layers[out.layer]), grid.spec, stamp_ns=grid.stamp_ns
        )
        self._put(self._full_pubs[key], cdr)
        self._sent_seq[key] = grid.seq
        self._sent_spec[key] = grid.spec
        self.stats["ros2_grids"] += 1
        self.stats["ros2_grid_bytes"] += len(cdr)
        # Nav2 applies this grid in its next update cycle; what is sent until then is
        # pasted into the old grid and lost, so it goes again once the grid is in.
        old = self._resend_timer.pop(key, None)
        if old is not None:
            old.cancel()  # this grid has every cell that resend would have sent
        self._since_full.pop(key, None)
        if 0 < self.opts.resend_s < 1.0 / self.opts.full_hz:
            self._since_full[key] = None
            self._resend_timer[key] = asyncio.get_running_loop().call_later(
                self.opts.resend_s, self._resend, key, grid.spec
            )

    async def _full_loop(self) -> None:
        period = 1.0 / self.opts.full_hz
        while True:
            await asyncio.sleep(period)
            for key, asm in self._asm.items():
                grid = asm.grid
                if grid is not None and self._sent_seq.get(key) != grid.seq:
                    self._publish_full(key)
            if self._grid_map is not None:
                self._publish_grid_map()

    def _publish_grid_map(self) -> None:
        assert self._grid_map is not None
        grids = [a.grid for a in self._asm.values() if a.grid is not None]
        if not grids:
            return
        spec = grids[0].spec
        layers: dict[str, Any] = {}
        for g in grids:
            if g.spec != spec:
                continue
            for name, arr in g.layers.items():
                values = np.asarray(arr, dtype=np.float32)
                if g.kinds[name] == "occupancy":
                    values = np.where(values < 0, np.float32(np.nan), values)
                layers[name] = values
        self._put(
            self._grid_map, grid_map_cdr(layers, spec, stamp_ns=max(g.stamp_ns for g in grids))
        )
        self.stats["ros2_grid_maps"] += 1

    # -- in -------------------------------------------------------------------------
    def _open_inputs(self) -> None:
        o, k = self.opts, self.keys
        plan: list[tuple[str, str, QoS, str]] = [
            (o.lidar_topic, _POINTCLOUD2, SENSOR_QOS, k.lidar),
            (o.color_topic, _COMPRESSED if o.color_topic.endswith("/compressed") else _IMAGE,
             SENSOR_QOS, k.camera_color),
            (o.depth_topic, _IMAGE, SENSOR_QOS, k.camera_depth),
            (o.info_topic, _CAMERA_INFO, QoS(depth=10), k.camera_info),
            (o.tf_topic, _TF, TF_QOS, k.tf),
            (o.tf_static_topic, _TF, TF_STATIC_QOS, k.tf_static),
            (o.odom_topic, ODOMETRY, QoS(depth=50), k.odom),
            (o.cmd_vel_topic, TWIST, QoS(depth=10), k.cmd_vel),
            (o.cmd_vel_topic, TWIST_STAMPED, QoS(depth=10), k.cmd_vel),
        ]  # fmt: skip
        for topic, msgtype, qos, our_key in plan:
            if not topic:
                continue
            if our_key not in self._sensor_pubs:
                drop = our_key in (k.camera_color, k.camera_depth)
                self._sensor_pubs[our_key] = self.bus.publisher(
                    our_key, congestion="drop" if drop else "block"
                )
            maxsize = 256 if msgtype in (_TF, ODOMETRY) else 4
            sub = self.node.subscription(topic, msgtype, qos, maxsize=maxsize)
            self._spawn(self._ingest(sub, our_key), f"ros2-in {topic}")
        if o.tf_static_topic:
            self._spawn(self._static_loop(), "ros2-tf-static")

    async def _ingest(self, sub: Ros2Subscription, our_key: str) -> None:
        store = typestore()
        pub = self._sensor_pubs[our_key]
        static = our_key == self.keys.tf_static
        async for sample in sub:
            self.stats["ingest_received"] += 1
            try:
                msgtype = self._msgtype(sample, sub)
                ros = store.deserialize_cdr(sample.payload, msgtype)
                out = self._convert(ros, msgtype, our_key)
            except (Ros2Error, ValueError, KeyError, IndexError, TypeError, AssertionError) as exc:
                # rosbags raises a variety of errors for truncated or foreign CDR.
                self._count_error(sub.topic, exc)
                continue
            now = publish_time(time.time_ns())
            for m in out:
                if static and isinstance(m, Transform):
                    self._static[m.child] = m
                pub.put(encode(m), attachment=now)
                self.stats["ingest_published"] += 1

    def _msgtype(self, sample: Sample, sub: Ros2Subscription) -> str:
        if self.opts.style == "ros2dds":
            return sub.msgtype
        parts = sample.key.split("/")
        return msgtype_of_dds(parts[-2]) if len(parts) >= 4 else sub.msgtype

    def _convert(self, ros: Any, msgtype: str, our_key: str) -> list[Any]:
        from schemas.messages import DepthImage, Image
        from service.ros2.convert import (
            camera_info_from_ros,
            cloud_from_ros,
            compressed_image_from_ros,
            image_from_ros,
            transforms_from_ros,
        )

        k = self.keys
        if msgtype == _POINTCLOUD2:
            return [cloud_from_ros(ros, fields=("intensity", "ring")).cloud]
        if msgtype == _TF:
            return list(transforms_from_ros(ros))
        if msgtype == _CAMERA_INFO:
            return [camera_info_from_ros(ros)]
        if msgtype in (_IMAGE, _COMPRESSED):
            img = image_from_ros(ros) if msgtype == _IMAGE else compressed_image_from_ros(ros)
            want = DepthImage if our_key == k.camera_depth else Image
            if not isinstance(img, want):
                msg = f"expected a {want.__name__} here, got a {type(img).__name__}"
                raise Ros2Error(msg)
            return [img]
        if msgtype == ODOMETRY:
            return [twist_from_odometry(ros)]
        if msgtype in (TWIST, TWIST_STAMPED):
            return [twist_from_ros(ros, msgtype, now_ns=time.time_ns())]
        msg = f"no conversion for {msgtype}"
        raise Ros2Error(msg)

    async def _static_loop(self) -> None:
        pub = self._sensor_pubs[self.keys.tf_static]
        while True:
            await asyncio.sleep(self.opts.static_period_s)
            for tf in list(self._static.values()):
                pub.put(encode(tf))

    def _count_error(self, where: str, exc: BaseException) -> None:
        self.stats["ingest_errors" if not where.startswith("map ") else "map_errors"] += 1
        if where not in self._warned:
            self._warned.add(where)
            log.warning("ros2 bridge: skipping a bad message on %s: %s", where, exc)

    # -- goals in, paths out ----------------------------------------------------------
    def plan_topic(self) -> str:
        """The Path topic (resolved): ``plan_topic``, or ``<topic>/plan``."""
        default = f"{self.node.resolve(self.opts.topic)}/plan"
        return self.node.resolve(self.opts.plan_topic or default)

    def map_frame(self) -> str:
        """The map's frame: the traversability grid's, or ``map`` before any grid came."""
        grid = self._asm[self.keys.map_traversability].grid
        return grid.spec.frame if grid is not None else "map"

    def _open_goals(self) -> None:
        # Latched, depth 1: the last plan for a late subscriber that asks for it.
        self._plan_pub = self._publisher(self.plan_topic(), PATH, MAP_QOS)
        for key, static in ((self.keys.tf, False), (self.keys.tf_static, True)):
            sub = self.bus.subscribe(key, maxsize=256)
            self._subs.append(sub)
            self._spawn(self._tf_in(sub, key, static=static), f"ros2-goal tf {key}")
        goals = self.node.subscription(self.opts.goal_topic, POSE_STAMPED, QoS(depth=10))
        self._spawn(self._goal_loop(goals), f"ros2-goal {goals.topic}")

    async def _tf_in(self, sub: Subscription, key: str, *, static: bool) -> None:
        async for sample in sub:
            try:
                t = decode(sample.payload, Transform)
            except SchemaError as exc:
                self._count_error(f"map {key}", exc)
                continue
            self.tf.add(t, static=static)

    async def _goal_loop(self, sub: Ros2Subscription) -> None:
        store = typestore()
        async for sample in sub:
            self.stats["goals"] += 1
            try:
                goal = goal_from_ros(store.deserialize_cdr(sample.payload, POSE_STAMPED))
            except (Ros2Error, ValueError, KeyError, IndexError, TypeError, AssertionError) as exc:
                self._count_error(sub.topic, exc)
                self._publish_path(None, self.map_frame(), time.time_ns(), f"bad goal: {exc}")
                continue
            await self.answer_goal(goal)

    async def answer_goal(self, goal: Goal) -> dict[str, Any] | None:
        """Plan from the robot to ``goal`` on the service and publish the Path.

        Returns the service's reply (None when no request was made); an
        empty Path and a warning when there is no path.
        """
        from service.cli.plan import PlanError, query_plan

        frame = self.map_frame()
        now = time.time_ns()
        try:
            T_robot, robot_stamp = self.tf.lookup(frame, self.opts.base_frame.strip("/"))
        except LookupError as exc:
            self._publish_path(None, frame, now, f"no robot pose: {exc}")
            return None
        stamp = robot_stamp if robot_stamp is not None else now
        start = (float(T_robot[0, 3]), float(T_robot[1, 3]))
        gx, gy, gyaw = goal.x, goal.y, goal.yaw
        if goal.frame not in ("", frame):
            try:
                T_goal, _ = self.tf.lookup(frame, goal.frame)
            except LookupError as exc:
                self._publish_path(None, frame, stamp, f"the goal's frame: {exc}")
                return None
            p = T_goal @ np.array([goal.x, goal.y, 0.0, 1.0])
            gx, gy, gyaw = float(p[0]), float(p[1]), goal.yaw + yaw_of(T_goal)
        request = {"start": list(start), "goal": [gx, gy], "options": self.opts.plan_options or {}}
        try:
            reply = await query_plan(
                self.bus, self.keys, request, timeout_s=self.opts.plan_timeout_s
            )
        except PlanError as exc:
            self._publish_path(None, frame, stamp, str(exc))
            return None
        if reply.get("frame", frame) != frame:
            why = (
                f"the service planned in frame {reply['frame']!r}, the robot's pose is in {frame!r}"
            )
            self._publish_path(None, frame, stamp, why)
            return reply
        if not reply["found"]:
            self._publish_path(None, frame, stamp, f"{reply['code']}: {reply['reason']}")
            return reply
        poses = path_poses(reply["waypoints"], start, (gx, gy), gyaw)
        self._publish_path(poses, frame, stamp, None)
        w = reply.get("worst_cell") or {}
        log.info(
            "ros2 bridge: plan to (%.2f, %.2f): %d poses, %.2f m, cost %.2f, worst occupancy %s",
            gx, gy, len(poses), reply["length_m"], reply["cost"], w.get("occupancy"),
        )  # fmt: skip
        return reply

    def _publish_path(self, poses: Any, frame: str, stamp_ns: int, reason: str | None) -> None:
        assert self._plan_pub is not None, "planning is off (no goal_topic)"
        cdr = path_cdr(poses if poses is not None else np.zeros((0, 3)), frame=frame,
                       stamp_ns=stamp_ns)  # fmt: skip
        self._put(self._plan_pub, cdr)
        if reason is None:
            self.stats["plans"] += 1
            return
        self.stats["plans_empty"] += 1
        # Every goal is one click: each unanswered one is worth its own line.
        log.warning("ros2 bridge: no path for the goal, sent an empty Path: %s", reason)

    def counters(self) -> dict[str, int]:
        out = dict(self.stats)
        if self._puts is not None:
            for name, value in self._puts.stats.items():
                out[f"ros2_put_{name}"] = value
        for key, asm in self._asm.items():
            for name, value in asm.counters().items():
                out[f"{self._streams[key].name}_{name}"] = value
        return out
