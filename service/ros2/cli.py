"""The ``--ros2`` options, shared by ``serve``, ``demo`` and ``replay``.

``add_ros2_arguments(parser)`` adds them, ``ros2_options(args)`` turns them
into :class:`~service.ros2.bridge.Ros2Options` (None without ``--ros2``),
``ros2_argv(args)`` gives them back as arguments for a child process (the
demo starts ``serve`` that way). ``add_record_argument`` adds ``--record``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any, Final

__all__ = [
    "RMW_ZENOH_ROUTER",
    "add_record_argument",
    "add_ros2_arguments",
    "ros2_argv",
    "ros2_options",
]

#: The footprint radius of the goal's plans (m): travmap plan's default.
DEFAULT_PLAN_RADIUS_M: Final = 0.3

#: Where rmw_zenoh's nodes expect their router (``ros2 run rmw_zenoh_cpp rmw_zenohd``).
RMW_ZENOH_ROUTER: Final = "tcp/localhost:7447"

_TOPIC_FLAGS: Final = (
    ("lidar", "/points", "sensor_msgs/PointCloud2 in"),
    (
        "color",
        "/camera/color/image_raw",
        "colour Image in (a topic ending /compressed: CompressedImage)",
    ),
    ("depth", "/camera/depth/image_rect_raw", "depth Image in (16UC1 mm or 32FC1 m)"),
    ("info", "/camera/color/camera_info", "CameraInfo in"),
    ("odom", "/odom", "nav_msgs/Odometry in (wheel odometry: friction learnt from slip)"),
    ("cmd-vel", "/cmd_vel", "geometry_msgs/Twist or TwistStamped in (commanded velocity)"),
)


def _domain(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        msg = f"not a ROS domain id: {text!r}"
        raise argparse.ArgumentTypeError(msg) from None
    if not 0 <= value <= 232:
        msg = f"ROS domain id must be in 0..232, got {value}"
        raise argparse.ArgumentTypeError(msg)
    return value


def _radius(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        msg = f"not a radius in metres: {text!r}"
        raise argparse.ArgumentTypeError(msg) from None
    if not (value >= 0 and value < float("inf")):
        msg = f"a footprint radius must be >= 0 m, got {text}"
        raise argparse.ArgumentTypeError(msg)
    return value


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        msg = f"must be > 0, got {text}"
        raise argparse.ArgumentTypeError(msg)
    return value


def add_ros2_arguments(
    parser: argparse.ArgumentParser, *, ingest: bool = True, goal: bool = True
) -> None:
    """Add ``--ros2`` and its options (a group of their own).

    ingest: also offer the input topics (``replay`` and ``demo`` publish the
    sensors themselves and may leave them out). goal: offer the goal-to-path
    options (where a bridge runs: ``serve``, ``demo``; not ``replay``).
    """
    g = parser.add_argument_group(
        "ROS 2 (rmw_zenoh, no ROS needed)",
        "Publish the map as nav_msgs/OccupancyGrid (+ map_msgs/OccupancyGridUpdate) for Nav2, "
        "take sensors from ROS 2 nodes"
        + (", and answer goal poses with paths" if goal else "")
        + ". Without --zenoh-* options, --ros2 joins rmw_zenoh's "
        f"router at {RMW_ZENOH_ROUTER} as a client.",
    )
    g.add_argument("--ros2", action="store_true", help="speak ROS 2 over rmw_zenoh")
    g.add_argument(
        "--ros-domain",
        type=_domain,
        default=None,
        metavar="N",
        help="ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID or 0)",
    )
    g.add_argument(
        "--ros-topic",
        default="/traversability",
        metavar="TOPIC",
        help="the OccupancyGrid topic (default /traversability); updates on TOPIC_updates, "
        "slope and friction on TOPIC/slope and TOPIC/friction",
    )
    g.add_argument(
        "--ros-namespace",
        default="/",
        metavar="NS",
        help="node namespace; relative topic names go under it (default /)",
    )
    g.add_argument(
        "--ros-key-style",
        choices=("rmw_zenoh", "ros2dds"),
        default="rmw_zenoh",
        help="rmw_zenoh keys (default), or zenoh-bridge-ros2dds keys (topic, raw CDR)",
    )
    g.add_argument(
        "--ros-full-hz",
        type=_positive,
        default=1.0,
        metavar="HZ",
        help="full OccupancyGrid rate (default 1); changed windows go out as updates at once",
    )
    g.add_argument(
        "--ros-grid-map",
        action="store_true",
        help="also publish grid_map_msgs/GridMap with every layer on TOPIC/grid_map",
    )
    if goal:
        g.add_argument(
            "--ros-goal-topic",
            default="/goal_pose",
            metavar="TOPIC",
            help="geometry_msgs/PoseStamped goals in (RViz's '2D Goal Pose'); each is answered "
            "with a nav_msgs/Path from the robot's pose on --ros-plan-topic, planned by the "
            "service's map/plan; an empty Path (and a warning) when there is none "
            "(default /goal_pose; '' to turn planning off)",
        )
        g.add_argument(
            "--ros-plan-topic",
            default=None,
            metavar="TOPIC",
            help="the nav_msgs/Path out (default TOPIC/plan: /traversability/plan), "
            "TRANSIENT_LOCAL depth 1, in the map frame",
        )
        g.add_argument(
            "--ros-base-frame",
            default="base_link",
            metavar="FRAME",
            help="the robot's frame on tf: the path starts at map -> FRAME (default base_link)",
        )
        g.add_argument(
            "--ros-plan-radius",
            type=_radius,
            default=DEFAULT_PLAN_RADIUS_M,
            metavar="M",
            help="robot footprint radius for the goal's plans, m: cells this close to a lethal "
            f"one are impassable (default {DEFAULT_PLAN_RADIUS_M}, as travmap plan)",
        )
    if ingest:
        g.add_argument(
            "--ros-no-ingest", action="store_true", help="publish only; take no ROS 2 sensors"
        )
        for name, default, text in _TOPIC_FLAGS:
            g.add_argument(
                f"--ros-{name}-topic",
                default=default,
                metavar="TOPIC",
                help=f"{text} (default {default}; '' to skip)",
            )


def add_record_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--record",
        type=Path,
        metavar="OUT.mcap",
        help="record the output grids: OUT.mcap (rosbag2 MCAP: ros2 bag play, rosbags) and "
        "OUT.foxglove.mcap (foxglove.Grid, for Foxglove)",
    )


def ros2_options(args: argparse.Namespace) -> Any:
    """The :class:`~service.ros2.bridge.Ros2Options` of ``args``, or None without ``--ros2``."""
    if not getattr(args, "ros2", False):
        return None
    from service.ros2.bridge import Ros2Options

    domain = args.ros_domain
    if domain is None:
        env = os.environ.get("ROS_DOMAIN_ID", "0") or "0"
        domain = _domain(env)

    def topic(name: str) -> str:
        default = next(d for n, d, _ in _TOPIC_FLAGS if n == name)
        value: str = getattr(args, f"ros_{name.replace('-', '_')}_topic", default)
        return value

    planning: dict[str, Any] = {}
    if hasattr(args, "ros_goal_topic"):
        planning = {
            "goal_topic": args.ros_goal_topic,
            "plan_topic": args.ros_plan_topic or None,
            "base_frame": args.ros_base_frame,
            "plan_options": {"radius_m": args.ros_plan_radius},
        }
    return Ros2Options(
        **planning,
        domain=domain,
        namespace=args.ros_namespace,
        topic=args.ros_topic,
        style=args.ros_key_style,
        full_hz=args.ros_full_hz,
        grid_map=args.ros_grid_map,
        ingest=not getattr(args, "ros_no_ingest", False),
        lidar_topic=topic("lidar"),
        color_topic=topic("color"),
        depth_topic=topic("depth"),
        info_topic=topic("info"),
        odom_topic=topic("odom"),
        cmd_vel_topic=topic("cmd-vel"),
    )


def ros2_argv(args: argparse.Namespace, *, ingest: bool = True) -> list[str]:
    """``args``' ROS 2 options as command-line arguments (empty without ``--ros2``)."""
    if not getattr(args, "ros2", False):
        return []
    out = ["--ros2", "--ros-topic", args.ros_topic, "--ros-namespace", args.ros_namespace]
    if args.ros_domain is not None:
        out += ["--ros-domain", str(args.ros_domain)]
    out += ["--ros-key-style", args.ros_key_style, "--ros-full-hz", str(args.ros_full_hz)]
    if args.ros_grid_map:
        out.append("--ros-grid-map")
    if hasattr(args, "ros_goal_topic"):
        out += ["--ros-goal-topic", args.ros_goal_topic, "--ros-base-frame", args.ros_base_frame]
        out += ["--ros-plan-radius", repr(args.ros_plan_radius)]
        if args.ros_plan_topic:
            out += ["--ros-plan-topic", args.ros_plan_topic]
    if not ingest or getattr(args, "ros_no_ingest", False):
        out.append("--ros-no-ingest")
    else:
        for name, default, _ in _TOPIC_FLAGS:
            out += [f"--ros-{name}-topic", getattr(args, f"ros_{name}_topic", default)]
    return out
