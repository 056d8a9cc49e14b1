"""``travmap map BAG --out DIR``: the whole pipeline over a bag, as fast as the machine allows.

Reads rosbag2 (sqlite3 ``.db3`` or ``.mcap``; a bag folder or one file) and
ROS 1 ``.bag``; picks the LiDAR, colour, depth and camera-info topics by type
(each overridable) and reads every TF topic; maps in the world frame
(``--world-frame``, default ``map``, else ``odom`` when the bag has no
``map``); and writes the conventions of ``travmap grid``:

* ``slope_deg.npy`` float32, NaN unknown; ``friction_mu.npy`` float32, NaN
  unknown; ``traversability.npy`` int8, -1 unknown, 0..100 (Nav2's
  OccupancyGrid scale); row i, column j is the cell centred at
  ``x = origin_x + (j + 0.5) * resolution``, ``y = origin_y + (i + 0.5) * resolution``;
* ``grid.json``: ``{origin_x, origin_y, resolution, width, height, frame}``;
* ``slope_deg.png``, ``friction_mu.png``, ``traversability.png``: north-up
  previews with a legend, unknown in grey.

Perception: ``map`` runs no VLM or segmenter in-process yet, so it is
geometry-only: friction stays unknown and traversability assumes
``--mu`` (default: ``trav.mu_default`` from the config, else 0.4) on every
cell with a slope; the output and the JSON say so.

Exit status: 0 done; 1 the bag broke mid-way (the outputs hold what was
mapped before, the error names the file and what was wrong); 2 bad options,
config or a bag that cannot be opened.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["add_parser", "main"]

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2

GEOMETRY_ONLY_MU = 0.4
"""mu assumed on every slope cell when no friction is measured (a conservative value)."""

_PREVIEWS = (
    # name, title, vmin, vmax, unit, colour map
    ("slope_deg", "slope", 0.0, 45.0, "deg", "viridis"),
    ("friction_mu", "friction", 0.0, 1.0, "mu", "viridis"),
    ("traversability", "traversability (0 free .. 100 lethal)", 0.0, 100.0, "", "trav"),
)


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "map",
        help="map a rosbag2 / ROS 1 bag offline (slope, friction, traversability)",
        description=(
            "Run the mapping pipeline over a bag as fast as the machine allows and write "
            "slope_deg/friction_mu/traversability .npy + .png and grid.json. Topics are "
            "found by type; TF chains map -> odom -> base_link -> sensor."
        ),
    )
    p.add_argument(
        "bag", type=Path, metavar="BAG", help="rosbag2 folder, .mcap, .db3 or ROS 1 .bag"
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory")
    p.add_argument(
        "--json", action="store_true", help="print the stats as JSON on the last stdout line"
    )
    p.add_argument(
        "--config", metavar="FILE", help="TOML configuration (see `travmap config --print`)"
    )
    p.add_argument(
        "--world-frame",
        metavar="FRAME",
        help="frame the map is built in (default: grid.frame, 'map'; 'odom' if the bag has no map)",
    )
    p.add_argument("--lidar-topic", metavar="TOPIC", help="PointCloud2 topic (default: the first)")
    p.add_argument("--color-topic", metavar="TOPIC", help="colour Image/CompressedImage topic")
    p.add_argument("--depth-topic", metavar="TOPIC", help="depth Image topic (16UC1 mm or 32FC1 m)")
    p.add_argument("--info-topic", metavar="TOPIC", help="CameraInfo topic")
    p.add_argument(
        "--mu",
        type=_mu,
        metavar="MU",
        help=(
            "geometry-only: friction assumed on every slope cell "
            f"(default trav.mu_default, else {GEOMETRY_ONLY_MU})"
        ),
    )
    p.add_argument(
        "--progress",
        choices=("auto", "on", "off"),
        default="auto",
        help="progress bar on stderr (auto: when stderr is a terminal)",
    )
    p.set_defaults(func=main)
    return p


def _mu(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        msg = f"not a number: {text!r}"
        raise argparse.ArgumentTypeError(msg) from None
    if not (math.isfinite(v) and 0 <= v <= 1.5):
        msg = f"must be in [0, 1.5], got {text!r}"
        raise argparse.ArgumentTypeError(msg)
    return v


class _Progress:
    """A one-line progress bar on stderr: bag time read, scans, speed."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.t0 = time.perf_counter()
        self.tty = sys.stderr.isatty()
        self.last_tenth = -1

    def __call__(self, done_s: float, total_s: float, stats: dict[str, int]) -> None:
        if not self.enabled:
            return
        frac = min(1.0, done_s / total_s) if total_s > 0 else 1.0
        wall = time.perf_counter() - self.t0
        speed = done_s / wall if wall > 0 else 0.0
        bar = "#" * int(frac * 30)
        line = (
            f"[{bar:<30}] {100 * frac:5.1f} %  {done_s:6.1f} / {total_s:.1f} s of bag, "
            f"{stats['scans']} scans, {speed:.1f}x real time"
        )
        if self.tty:
            sys.stderr.write("\r" + line)
            if frac >= 1.0:
                sys.stderr.write("\n")
        elif int(frac * 10) != self.last_tenth:
            self.last_tenth = int(frac * 10)
            sys.stderr.write(line + "\n")
        sys.stderr.flush()


class _UsageError(Exception):
    pass


def main(args: argparse.Namespace) -> int:
    try:
        rc, lines, stats = _run(args)
    except _UsageError as exc:
        print(f"travmap map: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print("\n".join(lines))
    if stats.get("error"):
        print(f"travmap map: error: {stats['error']}", file=sys.stderr)
    if args.json:
        from service.cli.bench.common import print_json_last

        print_json_last(stats)
    return rc


def _run(args: argparse.Namespace) -> tuple[int, list[str], dict[str, Any]]:
    import numpy as np

    from service.bag_mapper import BagMapper, pick_world_frame
    from service.config import ConfigError, load_config
    from service.ros2.bag import Bag
    from service.ros2.errors import BagError

    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        raise _UsageError(str(exc)) from None
    wanted = args.world_frame or cfg.grid.frame
    mu = args.mu if args.mu is not None else cfg.trav.mu_default
    mu = GEOMETRY_ONLY_MU if mu is None else mu
    try:
        bag = Bag(args.bag).open()
    except BagError as exc:
        raise _UsageError(str(exc)) from None
    try:
        try:
            choice = bag.choose(
                lidar=args.lidar_topic, color=args.color_topic,
                depth=args.depth_topic, info=args.info_topic,
            )  # fmt: skip
            if choice.lidar is None:
                types = ", ".join(f"{t} ({mt})" for t, (mt, _) in bag.topics.items()) or "none"
                raise _UsageError(f"{bag.path}: no sensor_msgs/PointCloud2 topic (topics: {types})")
            world, note = pick_world_frame(
                bag, choice, wanted, explicit=args.world_frame is not None
            )
        except BagError as exc:
            raise _UsageError(str(exc)) from None
        progress = _Progress(
            args.progress == "on" or (args.progress == "auto" and sys.stderr.isatty())
        )
        mapper = BagMapper(cfg, world_frame=world, mu_assumed=mu, progress=progress)
        run = mapper.run(bag, choice)
        run.notes[:0] = bag.notes
        if note:
            run.notes.append(note)
        layers = mapper.layers()
        spec = mapper.map.spec
        wrote = False
        if spec is not None:
            try:
                _write_outputs(args.out, spec.to_dict(), layers, res=spec.resolution)
                wrote = True
            except OSError as exc:
                raise _UsageError(f"cannot write to {args.out}: {exc.strerror or exc}") from None
        skipped = bag.skipped(choice)
        read = dict(bag.counts.read)
        undecodable = dict(bag.counts.undecodable)
        fmt, duration = bag.format, bag.duration_s
    finally:
        bag.close()

    perception = "geometry-only"
    perception_why = (
        f"no VLM or segmenter runs in `travmap map`: friction unknown, traversability "
        f"assumes mu = {mu:g} on every cell with a slope"
    )
    s = run.stats
    speed = run.bag_s / run.wall_s if run.wall_s > 0 else math.inf
    known_slope = int(np.isfinite(layers["slope_deg"]).sum()) if spec is not None else 0
    known_trav = int((layers["traversability"] >= 0).sum()) if spec is not None else 0
    stats: dict[str, Any] = {
        "bag": str(args.bag),
        "format": fmt,
        "topics": {
            "lidar": choice.lidar,
            "color": choice.color,
            "depth": choice.depth,
            "info": choice.info,
            "tf": list(choice.tf),
            "tf_static": list(choice.tf_static),
        },
        "world_frame": world,
        "notes": run.notes,
        "perception": perception,
        "perception_reason": perception_why,
        "mu_assumed": mu,
        "messages_read": read,
        "messages_undecodable": undecodable,
        "skipped_topics": skipped,
        **s,
        "wall_s": run.wall_s,
        "bag_duration_s": duration,
        "bag_mapped_s": run.bag_s,
        "speed_x_real_time": speed,
        "grid": spec.to_dict() if spec is not None else None,
        "cells_known_slope": known_slope,
        "cells_known_traversability": known_trav,
        "out": str(args.out) if wrote else None,
        "error": run.error,
    }
    pct = 100.0 * s["points_no_return"] / s["points"] if s["points"] else 0.0
    lines = [
        f"{args.bag}: {fmt}, {duration:.1f} s, "
        f"{sum(n for _, n in bag.topics.values())} messages on {len(bag.topics)} topics",
        f"topics: {choice.describe()}",
        *(f"note: {n}" for n in run.notes),
        f"world frame: {world}",
        f"perception: {perception} ({perception_why})",
        f"{s['scans']} scans mapped, {s['no_pose']} without a pose, {s['bad_messages']} bad "
        f"messages; {pct:.1f} % of points were no-returns (dropped)",
        f"{s['frames_camera']} camera frames paired (not segmented: {perception})",
    ]
    if skipped:
        lines.append(
            "skipped topics: "
            + ", ".join(
                f"{t} ({v['type']}, {v['messages']}: {v['reason']})" for t, v in skipped.items()
            )
        )
    if spec is not None:
        lines.append(
            f"grid {spec.width} x {spec.height} cells of {spec.resolution} m at "
            f"({spec.origin_x:.2f}, {spec.origin_y:.2f}) in {spec.frame!r}: "
            f"{known_slope} with a slope, {known_trav} with a traversability"
        )
        lines.append(
            f"wrote {args.out}/{{slope_deg,friction_mu,traversability}}.{{npy,png}} and grid.json"
        )
    else:
        lines.append("nothing was mapped: no output written")
    lines.append(f"wall {run.wall_s:.2f} s for {run.bag_s:.2f} s of bag: {speed:.1f}x real time")
    return (EXIT_FAILURE if run.error else EXIT_OK), lines, stats


def _write_outputs(out: Path, grid: dict[str, Any], layers: dict[str, Any], *, res: float) -> None:
    import numpy as np

    out.mkdir(parents=True, exist_ok=True)
    for name, arr in layers.items():
        np.save(out / f"{name}.npy", arr)
    (out / "grid.json").write_text(json.dumps(grid, indent=2) + "\n")
    for name, title, vmin, vmax, unit, cmap in _PREVIEWS:
        values = layers[name].astype(np.float32)
        if name == "traversability":
            values[layers[name] < 0] = np.nan
        _write_preview(out / f"{name}.png", values, title, vmin, vmax, unit=unit, cmap=cmap)


def _write_preview(
    path: Path, values: Any, title: str, vmin: float, vmax: float, *, unit: str, cmap: str
) -> None:
    from service.render import colorize, label, legend, stack, write_png

    h, w = values.shape
    scale = max(1, min(8, 800 // max(h, w, 1)))
    img = label(colorize(values, vmin, vmax, cmap=cmap), f"{title} {unit}".strip(), scale=scale)
    write_png(path, stack([img, legend(vmin, vmax, unit, cmap=cmap)]))
