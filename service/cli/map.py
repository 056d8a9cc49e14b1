"""``travmap map BAG --out DIR``: the whole pipeline over a bag, as fast as the machine allows.

Reads rosbag2 (sqlite3 ``.db3`` or ``.mcap``; a bag folder or one file) and
ROS 1 ``.bag``; picks the LiDAR, colour, depth and camera-info topics by type
(each overridable) and reads every TF topic; maps in the world frame
(``--world-frame``, default ``map``, else ``odom`` when the bag has no
``map``); and writes the conventions of ``travmap grid``:

* ``slope_deg.npy``, ``step_m.npy``, ``roughness_m.npy``, ``friction_mu.npy``
  float32, NaN unknown; ``traversability.npy`` int8, -1 unknown, 0..100
  (Nav2's OccupancyGrid scale); ``assumed.npy`` bool, the traversability
  cells costed with the assumed friction (``trav.mu_assumed``); row i,
  column j is the cell centred at ``x = origin_x + (j + 0.5) * resolution``,
  ``y = origin_y + (i + 0.5) * resolution``;
* ``grid.json``: ``{origin_x, origin_y, resolution, width, height, frame}``
  of the whole extent, ``output`` (``mosaic`` or ``tiles``) and ``files``;
* ``map.yaml`` + ``map.pgm``: the traversability as a Nav2 ``map_server``
  map (``--nav2-mode raw``, exact; ``scale`` writes ``map.png``, ``trinary``
  three classes; see ``service/store/nav2_map.py``);
* ``slope_deg.png``, ``step_m.png``, ``roughness_m.png``, ``friction_mu.png``,
  ``traversability.png``: north-up previews with a legend, unknown in grey
  (the ranges of ``travmap grid``, fixed so two runs compare by eye).

Every output covers the whole drive: the resident window and every tile
that left it for the tile store (``service/store/map_export.py``). With a
memory bound (``grid.max_resident_mb``) the far tiles go to a temporary
folder under ``--out`` (removed at the end), and a drive whose mosaic would
not fit the bound is written as ``tiles/<ti>_<tj>.npz`` with
``tiles/index.json`` instead (``--layout`` forces either). Anything left
out (an unreadable tile, scans wider than the window) is said on stderr and
in the JSON (``left_out``).

Perception follows the configuration with ``--perception``: camera frames
go through the service's own pipelines, the VLM at ``[vlm] base_url``
(``--vlm-url``) and a segmentation worker on ``perception/segment`` over
Zenoh (the ``--zenoh-*`` options, ``--robot``), one frame at a time (no
frame is skipped for being slow; the run is as fast as they answer).
Without it the map is geometry-only: friction stays unknown and
traversability uses the assumed friction ``trav.mu_assumed`` (``--mu``; 0.4
by default; none in paper mode) on every cell with a slope, as ``serve``
does before its first segmentation. The output and the JSON say which.

Exit status: 0 done; 1 the bag broke mid-way (the outputs hold what was
mapped before, the error names the file and what was wrong); 2 bad options,
config or a bag that cannot be opened.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = ["add_parser", "main"]

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "map",
        help="map a rosbag2 / ROS 1 bag offline (slope, friction, traversability)",
        description=(
            "Run the mapping pipeline over a bag as fast as the machine allows and write "
            "slope_deg/friction_mu/traversability .npy + .png, grid.json and a Nav2 map.yaml "
            "over the whole drive (the tile store's tiles too). Topics are "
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
            "friction assumed where it is unknown (geometry-only: every cell with a slope); "
            "overrides trav.mu_assumed (default 0.4)"
        ),
    )
    p.add_argument(
        "--perception",
        action="store_true",
        help=(
            "segment camera frames: the VLM ([vlm] base_url, --vlm-url) and a segmentation "
            "worker on perception/segment over Zenoh (--zenoh-connect); default geometry-only"
        ),
    )
    p.add_argument(
        "--segmenter",
        choices=("zenoh", "sam3-onnx", "sam3-torch"),
        default="zenoh",
        help=(
            "with --perception: a worker on perception/segment over Zenoh (default), or SAM3 "
            "in this process (--model-dir)"
        ),
    )
    p.add_argument("--model-dir", metavar="DIR", help="SAM3 export (sam3-onnx) or sam3.pt folder")
    p.add_argument("--device", default="cpu", help="SAM3 device: cpu, cuda, cuda:N (default cpu)")
    p.add_argument("--vlm-url", metavar="URL", help="with --perception: OpenAI-compatible base URL")
    p.add_argument("--vlm-model", metavar="NAME", help="with --perception: the VLM's model name")
    p.add_argument(
        "--layout",
        choices=("auto", "mosaic", "tiles"),
        default="auto",
        help=(
            "the whole drive as one grid per layer (mosaic) or as tiles with an index; auto: "
            "tiles when the mosaic would not fit grid.max_resident_mb beside the map (or 1 GiB)"
        ),
    )
    p.add_argument(
        "--nav2-mode",
        choices=("raw", "scale", "trinary"),
        default="raw",
        help=(
            "the Nav2 map_server map: raw (map.pgm, every value and unknown exact; default), "
            "scale (map.png, grey + transparent unknown), trinary (map.pgm, free/lethal/unknown)"
        ),
    )
    p.add_argument(
        "--progress",
        choices=("auto", "on", "off"),
        default="auto",
        help="progress bar on stderr (auto: when stderr is a terminal)",
    )
    from service.cli.serve import add_common_bus_arguments
    from service.ros2.cli import add_record_argument

    add_record_argument(p)
    add_common_bus_arguments(p)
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


class _UsageError(Exception):
    pass


def main(args: argparse.Namespace) -> int:
    try:
        rc, lines, stats = _run(args)
    except _UsageError as exc:
        print(f"travmap map: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print("\n".join(lines))
    for item in stats.get("left_out", []):
        print(f"travmap map: warning: left out: {item}", file=sys.stderr)
    if stats.get("error"):
        print(f"travmap map: error: {stats['error']}", file=sys.stderr)
    if args.json:
        from service.cli.bench.common import print_json_last

        print_json_last(stats)
    return rc


def _run(args: argparse.Namespace) -> tuple[int, list[str], dict[str, Any]]:
    from service.bag_mapper import pick_world_frame
    from service.cli.serve import apply_cli_overrides
    from service.ros2.bag import Bag
    from service.ros2.errors import BagError
    from service.runtime.config import ConfigError, load_config

    try:
        cfg = apply_cli_overrides(load_config(args.config), args)
    except ConfigError as exc:
        raise _UsageError(str(exc)) from None
    if args.mu is not None:
        try:
            cfg = cfg.replace(trav={"mu_assumed": args.mu})
        except ConfigError as exc:
            raise _UsageError(f"--mu: {exc}") from None
    wanted = args.world_frame or cfg.grid.frame
    mu = None if cfg.service.mode == "paper" else cfg.trav.mu_assumed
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
        from service.cli.progress import bag_progress

        # tqdm, shown when stderr is a terminal (auto) or forced (on/off).
        progress = bag_progress({"on": True, "off": False}.get(args.progress))
        bound = cfg.grid.max_resident_mb
        bound_bytes = None if bound is None else int(bound * 2**20)
        with _tile_store(cfg, args.out) as store:
            mapper, run = _map_bag(
                cfg, args, bag, choice, world=world, progress=progress, store=store
            )
            run.notes[:0] = bag.notes
            if note:
                run.notes.append(note)
            if cfg.grid.tile_store:
                run.notes.append(
                    f"grid.tile_store ({cfg.grid.tile_store}) is serve's: map keeps far tiles "
                    "in a folder of its own"
                )
            if run.stats["no_pose"] and run.stats["no_pose"] >= run.stats["scans"]:
                run.notes.append(_no_pose_hint(mapper, world))
            report = _export(args, mapper, bound_bytes)
        spec = report.spec
        wrote = spec is not None
        skipped = bag.skipped(choice)
        read = dict(bag.counts.read)
        undecodable = dict(bag.counts.undecodable)
        fmt, duration = bag.format, bag.duration_s
    finally:
        bag.close()

    if args.perception:
        perception = "vlm+segmenter"
        where = (
            "the segmentation workers on perception/segment"
            if args.segmenter == "zenoh"
            else f"{args.segmenter} in-process ({args.model_dir})"
        )
        perception_why = (
            f"VLM {cfg.vlm.model} at {cfg.vlm.base_url}, segmenter {where}; "
            f"{s_get(run, 'vlm_requests')} VLM requests ({s_get(run, 'vlm_failures')} failed), "
            f"{s_get(run, 'frames_segmented')} frames segmented "
            f"({s_get(run, 'seg_failures')} failed)"
        )
    else:
        perception = "geometry-only"
        perception_why = "no VLM or segmenter (pass --perception): friction unknown, " + (
            f"traversability assumes mu = {mu:g} on every cell with a slope"
            if mu is not None
            else "traversability unknown (no assumed mu: paper mode or trav.mu_assumed unset)"
        )
    s = run.stats
    speed = run.bag_s / run.wall_s if run.wall_s > 0 else math.inf
    known_slope = report.cells_known_slope
    known_trav = report.cells_known_traversability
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
        "cpu_s": run.cpu_s,
        "cpu_main_s": run.cpu_main_s,
        "cpu_reader_s": run.cpu_reader_s,
        "bag_duration_s": duration,
        "bag_mapped_s": run.bag_s,
        "speed_x_real_time": speed,
        "grid": spec.to_dict() if spec is not None else None,
        "cells_known_slope": known_slope,
        "cells_known_traversability": known_trav,
        "export": report.to_json(),
        "left_out": list(report.left_out),
        "out": str(args.out) if wrote else None,
        "error": run.error,
        "record": str(args.record) if args.record is not None else None,
        "recorded": dict(mapper.recorder.counts) if mapper.recorder is not None else {},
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
        f"messages; {pct:.1f} % of points were no-returns (dropped), "
        f"{s['points_out_of_range']} returns beyond the range gate",
        f"{s['frames_camera']} camera frames paired, {s['frames_segmented']} segmented",
    ]
    if skipped:
        lines.append(
            "skipped topics: "
            + ", ".join(
                f"{t} ({v['type']}, {v['messages']}: {v['reason']})" for t, v in skipped.items()
            )
        )
    if spec is not None:
        x1 = spec.origin_x + spec.width * spec.resolution
        y1 = spec.origin_y + spec.height * spec.resolution
        lines.append(
            f"grid {spec.width} x {spec.height} cells of {spec.resolution} m, x "
            f"{spec.origin_x:.2f} .. {x1:.2f} m, y {spec.origin_y:.2f} .. {y1:.2f} m in "
            f"{spec.frame!r} (the whole drive: {report.tiles_resident} resident tiles, "
            f"{report.tiles_stored} from the tile store): "
            f"{known_slope} with a slope, {known_trav} with a traversability"
        )
        lines.extend(f"note: {n}" for n in report.notes)
        nav2 = report.files.get("nav2_yaml")
        nav2_text = f", {nav2} + {report.files['nav2_image']} (Nav2)" if nav2 else ""
        if report.layout == "mosaic":
            lines.append(
                f"wrote {args.out}/{{slope_deg,step_m,roughness_m,friction_mu,traversability}}"
                f".{{npy,png}}, assumed.npy, grid.json{nav2_text}"
            )
        else:
            lines.append(
                f"wrote {args.out}/tiles/ ({report.tiles_written} tiles, index.json), the "
                f"previews, grid.json{nav2_text}"
            )
    else:
        lines.append("nothing was mapped: no output written")
    if mapper.recorder is not None:
        from service.ros2.record import foxglove_path

        n = mapper.recorder.counts.get("traversability", 0)
        lines.append(
            f"recorded {n} grids per layer to {args.record} (rosbag2) and "
            f"{foxglove_path(args.record)} (foxglove.Grid)"
        )
    lines.append(
        f"wall {run.wall_s:.2f} s (CPU {run.cpu_s:.2f} s) for {run.bag_s:.2f} s of bag: "
        f"{speed:.1f}x real time"
    )
    return (EXIT_FAILURE if run.error else EXIT_OK), lines, stats


def s_get(run: Any, name: str) -> int:
    return int(run.stats.get(name, 0))


def _map_bag(
    cfg: Any,
    args: argparse.Namespace,
    bag: Any,
    choice: Any,
    *,
    world: str,
    progress: Any,
    store: Any = None,
) -> tuple[Any, Any]:
    """Geometry only, or (``--perception``) with the VLM and a segmenter; with
    ``--record``, the grids go to the ros2 recorder as they change (1 Hz of bag time)."""
    from service.bag_mapper import BagMapper
    from service.ros2.errors import Ros2Error

    recorder = None
    if args.record is not None:
        from service.ros2.record import GridRecorder

        try:
            recorder = GridRecorder(args.record).open()
        except Ros2Error as exc:
            raise _UsageError(str(exc)) from None
    try:
        if args.perception:
            return _run_with_perception(
                cfg, args, bag, choice, world=world, progress=progress, recorder=recorder,
                store=store,
            )  # fmt: skip
        mapper = BagMapper(
            cfg, world_frame=world, progress=progress, recorder=recorder, store=store
        )
        return mapper, mapper.run(bag, choice)
    finally:
        if recorder is not None:
            recorder.close()


def _run_with_perception(
    cfg: Any,
    args: argparse.Namespace,
    bag: Any,
    choice: Any,
    *,
    world: str,
    progress: Any,
    recorder: Any = None,
    store: Any = None,
) -> tuple[Any, Any]:
    """The map with the configured VLM and a segmenter, as ``serve`` builds them: the VLM
    client (or, ``vlm.via = "bus"``, the recognize workers) and the segmentation
    workers' pool over Zenoh; or (``--segmenter sam3-*``) SAM3 in this process."""
    import asyncio

    from service.bag_mapper import BagMapper
    from service.cli.serve import bus_config, vlm_client
    from service.perception.client import PoolRecognizer, PoolSegmenter
    from service.runtime.bus import Bus, BusError
    from service.runtime.keys import Keys
    from workers.perception.backends import make_segmenter
    from workers.perception.errors import PerceptionError

    async def mapped(seg: Any, bus: Any, keys: Keys | None) -> tuple[Any, Any]:
        if cfg.vlm.via == "bus" and bus is not None and keys is not None:
            vlm: Any = PoolRecognizer(
                bus, keys, timeout_s=cfg.vlm.timeout_s * (cfg.vlm.max_retries + 1),
                mu_max=cfg.friction.mu_max,
            )  # fmt: skip
            vlm.start()
        else:
            vlm = vlm_client(cfg)
        try:
            mapper = BagMapper(
                cfg, world_frame=world, progress=progress, recognizer=vlm, segmenter=seg,
                bus=bus, recorder=recorder, store=store,
            )  # fmt: skip
            return mapper, await mapper.run_async(bag, choice)
        finally:
            await vlm.aclose()

    async def go() -> tuple[Any, Any]:
        if args.segmenter != "zenoh":
            local = make_segmenter(args.segmenter, model_dir=args.model_dir, device=args.device)
            return await mapped(local, None, None)
        async with Bus.open(bus_config(cfg)) as bus:
            keys = Keys(robot=cfg.bus.robot)
            seg = PoolSegmenter(
                bus, keys, timeout_s=cfg.segmenter.timeout_s, transport=cfg.segmenter.transport,
                jpeg_quality=cfg.segmenter.jpeg_quality,
            )  # fmt: skip
            seg.start()
            try:
                return await mapped(seg, bus, keys)
            finally:
                await seg.aclose()

    try:
        return asyncio.run(go())
    except (BusError, ValueError, PerceptionError) as exc:
        raise _UsageError(f"--perception: {exc}") from None


def _no_pose_hint(mapper: Any, world: str) -> str:
    """Why most scans found no pose, and what to try."""
    frames = sorted(mapper.frames)
    seen = f" (TF frames: {', '.join(frames)})" if frames else ""
    return (
        f"most scans had no transform to {world!r} at their stamp{seen}: check the TF "
        "chain, pass --world-frame, or allow older poses with "
        "TRAVMAP_SERVICE__POSE_TOLERANCE_S (a slow map -> odom, e.g. 1 Hz, needs ~1 s)"
    )


@contextlib.contextmanager
def _tile_store(cfg: Any, out: Path) -> Iterator[Any]:
    """Where far tiles go during the run: with a memory bound (``grid.max_resident_mb``),
    a disk store in a temporary folder under ``out`` (removed after the export), so the
    bound holds for the whole process; without one, memory (None), as ``serve``."""
    if cfg.grid.max_resident_mb is None:
        yield None
        return
    import shutil
    import tempfile

    from service.store.tiles import DiskTileStore

    try:
        out.mkdir(parents=True, exist_ok=True)
        folder = Path(tempfile.mkdtemp(prefix=".tiles-", dir=out))
    except OSError as exc:
        raise _UsageError(f"cannot write to {out}: {exc.strerror or exc}") from None
    try:
        g = cfg.grid
        yield DiskTileStore(folder, resolution=g.resolution, tile_cells=g.tile_cells)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _export(args: argparse.Namespace, mapper: Any, bound_bytes: int | None) -> Any:
    """Every cell of the drive to ``--out`` (service.store.map_export)."""
    from service.store.map_export import export_map

    try:
        return export_map(
            mapper.map, args.out, layout=args.layout, bound_bytes=bound_bytes,
            nav2_mode=args.nav2_mode,
            # A bound means a disk store (_tile_store): the writer gets the whole bound.
            release=bound_bytes is not None,
        )  # fmt: skip
    except OSError as exc:
        raise _UsageError(f"cannot write to {args.out}: {exc.strerror or exc}") from None
