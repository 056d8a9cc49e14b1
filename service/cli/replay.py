"""``travmap replay BAG``: publish a bag onto travmap's Zenoh keys, at the bag's pace x ``--rate``.

A running ``travmap serve`` (same ``--robot``, reachable through the Zenoh
options) then maps it live, as if the robot were driving. Topics are chosen
as in ``travmap map`` (by type, each overridable) and converted with
:mod:`service.ros2.convert`:

=====================  ===================================  =========================
bag topic              key (under travmap/<robot>/)         message
=====================  ===================================  =========================
PointCloud2            sensors/lidar                        PointCloud (returns only)
Image / Compressed     sensors/camera/color, .../depth      Image / DepthImage
CameraInfo             sensors/camera/info                  CameraInfo
/tf                    tf                                   one Transform each
/tf_static             tf_static                            one Transform each
nav_msgs/Odometry      sensors/odom                         Twist (base frame)
Twist[Stamped]         sensors/cmd_vel                      Twist
=====================  ===================================  =========================

Stamps are moved to the wall clock at the start (as a live robot's would
be; ``--keep-stamps`` keeps the bag's), and forward by the bag's length on
each ``--loop``, so the service's pose buffer always sees time advance.
Static transforms are re-sent every second, so a service started later
still gets its sensor mounts. LiDAR, TF and camera info are sent with
congestion control BLOCK, camera frames with DROP.

With ``--ros2`` the same topics go out as ROS 2 instead, over rmw_zenoh
(:mod:`service.ros2.rmw_zenoh`: keys, attachments, liveliness tokens, each
topic with the QoS its driver would offer), under their own names and
types, the bag's CDR unchanged — for a rosbag2 bag (a ROS 1 bag's messages
are not ROS 2 types: refused). Stamps are then kept as recorded.

Exit status: 0 done (or stopped with Ctrl-C), 1 the bag broke mid-way, 2
bad options or a bag that cannot be opened.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import sys
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["ReplayStats", "add_parser", "main", "replay"]

log = logging.getLogger(__name__)

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2
STATIC_PERIOD_S = 1.0


def add_parser(sub: Any) -> argparse.ArgumentParser:
    from service.cli.serve import add_common_bus_arguments

    p: argparse.ArgumentParser = sub.add_parser(
        "replay",
        help="publish a rosbag2 / ROS 1 bag onto travmap's Zenoh keys (for a live serve)",
        description=(
            "Publish a bag's LiDAR, camera and TF onto travmap/<robot>/... at the bag's "
            "timing x --rate, so a running `travmap serve` maps it live."
        ),
    )
    p.add_argument(
        "bag", type=Path, metavar="BAG", help="rosbag2 folder, .mcap, .db3 or ROS 1 .bag"
    )
    p.add_argument(
        "--rate", type=_rate, default=1.0, metavar="R",
        help="playback speed: 1 real time, 2 twice as fast, 0 as fast as possible (default 1)",
    )  # fmt: skip
    p.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C")
    p.add_argument(
        "--keep-stamps", action="store_true", help="keep the bag's stamps (default: wall clock)"
    )
    p.add_argument("--lidar-topic", metavar="TOPIC", help="PointCloud2 topic (default: the first)")
    p.add_argument("--color-topic", metavar="TOPIC", help="colour Image/CompressedImage topic")
    p.add_argument("--depth-topic", metavar="TOPIC", help="depth Image topic")
    p.add_argument("--info-topic", metavar="TOPIC", help="CameraInfo topic")
    p.add_argument(
        "--start-delay", type=float, default=0.5, metavar="S",
        help="wait this long after joining before the first message (declarations propagate)",
    )  # fmt: skip
    from service.ros2.cli import add_ros2_arguments

    add_common_bus_arguments(p)
    add_ros2_arguments(p, ingest=False, goal=False)
    p.set_defaults(func=main)
    return p


def _rate(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        msg = f"not a number: {text!r}"
        raise argparse.ArgumentTypeError(msg) from None
    if not (math.isfinite(v) and v >= 0):
        msg = f"must be >= 0 (0: as fast as possible), got {text!r}"
        raise argparse.ArgumentTypeError(msg)
    return v


@dataclass(slots=True)
class ReplayStats:
    """What a replay sent: messages per key, conversions that failed, loops done."""

    sent: dict[str, int] = field(default_factory=dict)
    bad_messages: int = 0
    loops: int = 0
    wall_s: float = 0.0
    play_s: float = 0.0  # from each loop's first message to its last, summed
    error: str | None = None


def _restamp(msg: Any, offset: int) -> Any:
    """The same travmap message with ``stamp_ns`` moved by ``offset`` ns (arrays shared)."""
    import dataclasses

    return dataclasses.replace(msg, stamp_ns=msg.stamp_ns + offset) if offset else msg


async def _paced(
    bag: Any,
    choice: Any,
    *,
    rate: float,
    loops: int,
    stop: asyncio.Event,
    stats: ReplayStats,
    on_pass: Callable[[int], None] | None = None,
) -> AsyncIterator[Any]:
    """The chosen events, pass after pass (``loops``, 0 forever), each at its log
    time from the pass's start / ``rate`` (0: as fast as possible, yielding to
    the loop between events). ``on_pass(n)`` runs as pass n starts. Counts
    passes and play time in ``stats``; a damaged bag ends the replay with
    ``stats.error`` (what was read before the damage was played)."""
    from service.ros2.errors import BagError

    n = 0
    while not stop.is_set() and (loops == 0 or n < loops):
        wall0 = time.perf_counter()
        if on_pass is not None:
            on_pass(n)
        try:
            for ev in bag.events(choice):
                if stop.is_set():
                    break
                if rate > 0:
                    delay = wall0 + (ev.log_ns - bag.start_ns) / 1e9 / rate - time.perf_counter()
                    # Behind the bag's pace too: a signal handler runs only when the loop does.
                    await asyncio.sleep(max(0.0, delay))
                else:
                    await asyncio.sleep(0)  # let the bus and Ctrl-C in
                yield ev
        except BagError as exc:
            stats.error = str(exc)
            break
        n += 1
        stats.loops = n
        stats.play_s += time.perf_counter() - wall0


async def replay(
    bag_path: Path,
    bus: Any,
    keys: Any,
    *,
    rate: float = 1.0,
    loops: int = 1,
    keep_stamps: bool = False,
    topics: dict[str, str | None] | None = None,
    stop: asyncio.Event | None = None,
    start_delay_s: float = 0.0,
    ros2: Any = None,
) -> ReplayStats:
    """Publish ``bag_path`` on ``bus`` under ``keys``; ``loops`` 0 = until ``stop`` is set.

    Raises BagError when the bag cannot be opened or its topics not chosen;
    a bag that breaks mid-way ends the replay with ``stats.error`` set.
    ``ros2``: a :class:`service.ros2.rmw_zenoh.Ros2Node` (open) to publish the
    bag's CDR on, as ROS 2 topics, instead of travmap's keys.
    """
    from schemas.codec import encode, publish_time
    from schemas.messages import DepthImage, Image
    from service.ros2.bag import Bag
    from service.ros2.convert import (
        camera_info_from_ros,
        cloud_from_ros,
        compressed_image_from_ros,
        image_from_ros,
        transforms_from_ros,
    )
    from service.ros2.errors import BagError, ConversionError
    from service.ros2.odometry import twist_from_odometry, twist_from_ros

    stop = stop or asyncio.Event()
    stats = ReplayStats()
    pubs = {
        "lidar": bus.publisher(keys.lidar, congestion="block"),
        "color": bus.publisher(keys.camera_color, congestion="drop"),
        "depth": bus.publisher(keys.camera_depth, congestion="drop"),
        "info": bus.publisher(keys.camera_info, congestion="block"),
        "tf": bus.publisher(keys.tf, congestion="block"),
        "tf_static": bus.publisher(keys.tf_static, congestion="block"),
        "odom": bus.publisher(keys.odom, congestion="block"),
        "cmd_vel": bus.publisher(keys.cmd_vel, congestion="block"),
    }
    statics: dict[tuple[str, str], Any] = {}

    def send(role: str, payload: bytes, *, attachment: bytes | None = None) -> None:
        pubs[role].put(payload, attachment=attachment)
        key = pubs[role].key
        stats.sent[key] = stats.sent.get(key, 0) + 1

    from service.ros2.kernels import warm_up

    warm_up()  # numba's first call would otherwise stall the first scan
    t_start = time.perf_counter()
    with Bag(bag_path) as bag:
        choice = bag.choose(**(topics or {}))
        if ros2 is not None:
            if bag.format == "ros1":
                msg = f"{bag_path}: --ros2 republishes CDR; a ROS 1 bag holds ROS 1 messages"
                raise BagError(msg)
            return await _replay_ros2(
                bag, choice, ros2, rate=rate, loops=loops, stop=stop,
                start_delay_s=start_delay_s, stats=stats, t0=t_start,
            )  # fmt: skip
        log.info("replaying %s: %s", bag_path, choice.describe())
        span = max(bag.end_ns - bag.start_ns, 1)
        if start_delay_s > 0:
            await asyncio.sleep(start_delay_s)
        last_static = -math.inf
        offset = 0

        def start_pass(n: int) -> None:
            nonlocal offset
            # Each pass starts after the previous one ended in stamp time (1 s gap), even
            # when --rate > 1 plays faster than the stamps advance.
            after = offset + span + 1_000_000_000 if n else 0
            offset = after if keep_stamps else max(time.time_ns() - bag.start_ns, after)

        async for ev in _paced(
            bag, choice, rate=rate, loops=loops, stop=stop, stats=stats, on_pass=start_pass
        ):
            try:
                if ev.kind == "lidar":
                    cloud = _restamp(cloud_from_ros(ev.msg).cloud, offset)
                    send("lidar", encode(cloud), attachment=publish_time(time.time_ns()))
                elif ev.kind in ("color", "depth"):
                    compressed = not hasattr(ev.msg, "encoding")
                    conv = compressed_image_from_ros if compressed else image_from_ros
                    img = conv(ev.msg)
                    want = Image if ev.kind == "color" else DepthImage
                    if not isinstance(img, want):
                        raise ConversionError(f"{ev.topic} holds {type(img).__name__}")
                    send(ev.kind, encode(_restamp(img, offset)))
                elif ev.kind == "info":
                    send("info", encode(_restamp(camera_info_from_ros(ev.msg), offset)))
                elif ev.kind == "odom":
                    send("odom", encode(_restamp(twist_from_odometry(ev.msg), offset)))
                elif ev.kind == "cmd_vel":
                    # A bare Twist has no stamp: it takes its log time, as a recorder saw it.
                    tw = twist_from_ros(ev.msg, ev.msgtype, now_ns=ev.log_ns)
                    send("cmd_vel", encode(_restamp(tw, offset)))
                else:
                    for tf in transforms_from_ros(ev.msg):
                        if ev.kind == "tf_static":
                            statics[(tf.parent, tf.child)] = tf
                        send(ev.kind, encode(_restamp(tf, offset)))
            except ConversionError as exc:
                stats.bad_messages += 1
                log.warning("skipping a message on %s: %s", ev.topic, exc)
            now = time.perf_counter()
            if statics and now - last_static > STATIC_PERIOD_S:
                last_static = now
                for tf in statics.values():
                    send("tf_static", encode(tf))
    stats.wall_s = time.perf_counter() - t_start
    return stats


async def _replay_ros2(
    bag: Any,
    choice: Any,
    node: Any,
    *,
    rate: float,
    loops: int,
    stop: asyncio.Event,
    start_delay_s: float,
    stats: ReplayStats,
    t0: float,
) -> ReplayStats:
    """The chosen topics' CDR onto rmw_zenoh publishers, at the bag's pace x ``rate``."""
    from service.ros2.rmw_zenoh import qos_for

    pubs: dict[str, Any] = {}
    if start_delay_s > 0:
        await asyncio.sleep(start_delay_s)
    async for ev in _paced(bag, choice, rate=rate, loops=loops, stop=stop, stats=stats):
        pub = pubs.get(ev.topic)
        if pub is None:
            qos = qos_for(ev.topic, ev.msgtype)
            pub = pubs[ev.topic] = node.publisher(ev.topic, ev.msgtype, qos)
        pub.put(bytes(ev.raw))
        stats.sent[pub.key] = stats.sent.get(pub.key, 0) + 1
    stats.wall_s = time.perf_counter() - t0
    return stats


def main(args: argparse.Namespace) -> int:
    from service.cli.serve import install_stop_signals
    from service.ros2.bag import Bag
    from service.ros2.cli import RMW_ZENOH_ROUTER, ros2_options
    from service.ros2.errors import BagError
    from service.runtime.bus import Bus, BusConfig, BusError
    from service.runtime.keys import Keys

    try:
        fmt = Bag(args.bag).format  # the path and format, checked before joining the network
        keys = Keys(robot=args.robot or "robot")
        opts = ros2_options(args)
        if opts is not None and fmt == "ros1":
            msg = f"{args.bag}: --ros2 republishes CDR; a ROS 1 bag holds ROS 1 messages"
            raise BagError(msg)
        if opts is not None and not args.zenoh_connect:
            # As serve: rmw_zenoh's nodes meet at their router; we join it as a client.
            args.zenoh_connect = [RMW_ZENOH_ROUTER]
            args.zenoh_mode = args.zenoh_mode or "client"
        config = BusConfig.from_args(args)
    except BagError as exc:
        print(f"travmap replay: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (TypeError, ValueError) as exc:
        print(f"travmap replay: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    topics = {
        "lidar": args.lidar_topic, "color": args.color_topic,
        "depth": args.depth_topic, "info": args.info_topic,
    }  # fmt: skip

    async def run() -> ReplayStats:
        stop = asyncio.Event()
        install_stop_signals(stop)
        async with Bus.open(config) as bus:
            node = None
            if opts is not None:
                from service.ros2.rmw_zenoh import Ros2Node

                node = Ros2Node(
                    bus, name="travmap_replay", namespace=opts.namespace, domain=opts.domain,
                    style=opts.style,
                ).open()  # fmt: skip
            try:
                return await replay(
                    args.bag, bus, keys, rate=args.rate, loops=0 if args.loop else 1,
                    keep_stamps=args.keep_stamps, topics=topics, stop=stop,
                    start_delay_s=args.start_delay, ros2=node,
                )  # fmt: skip
            finally:
                if node is not None:
                    node.close()

    try:
        stats = asyncio.run(run())
    except BagError as exc:
        print(f"travmap replay: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except BusError as exc:
        print(f"travmap replay: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    sent = ", ".join(f"{k} {v}" for k, v in stats.sent.items()) or "nothing"
    print(
        f"replayed {args.bag} {stats.loops}x in {stats.wall_s:.1f} s: {sent}; "
        f"{stats.bad_messages} bad messages skipped"
    )
    if stats.error:
        print(f"travmap replay: error: {stats.error}", file=sys.stderr)
        return EXIT_FAILURE
    return EXIT_OK
