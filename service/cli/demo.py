"""``travmap demo``: the whole system on the simulated paper arena, scored.

With no arguments this starts, on loopback only:

1. a Zenoh router (in this process) that the others connect to;
2. the simulated robot (``python -m service.sim_node``): LiDAR and RGB-D in
   real time, the VLM simulator over HTTP (3-6 s answers) and the simulated
   segmenter as a ``perception/segment`` worker;
3. the service (``travmap serve``) in its own process;
4. a monitor (here) that subscribes to the maps like any live dashboard,
   measures latency, shows progress, and scores the final map against the
   ground truth.

Separate processes keep the renderer's CPU work from stalling the
service's event loop. Results go to ``out/``: traversability.png,
slope.png, friction.png, ground_truth.png, comparison.png, metrics.json,
and both truths as ground_truth.npy (physical) and ground_truth_paper.npy.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from service.runtime.children import Children, cancel_on_sigterm

__all__ = ["EXIT_TERMINATED", "DemoOptions", "add_parser", "main", "run_demo"]

#: Exit status after a SIGTERM (128 + 15, as a shell reports a process it ended).
EXIT_TERMINATED = 143


@dataclass(frozen=True, kw_only=True)
class DemoOptions:
    scene: str | None = None
    mode: str = "improved"
    rate: float = 1.0
    duration_s: float | None = None
    seed: int = 0
    out: Path = Path("out")
    vlm_latency_s: tuple[float, float] = (3.0, 6.0)
    seg_latency_s: float = 0.15
    interpolation: bool = True
    assumed: bool = True
    continuity: str = "canonical"
    progress: bool = True
    robot: str = "robot"
    listen: tuple[str, ...] = ()
    # The demo's router also dials these routers (e.g. rmw_zenoh's at tcp/localhost:7447).
    connect: tuple[str, ...] = ()
    # Passed on to `travmap serve` (--ros2 ..., --record ...).
    serve_args: tuple[str, ...] = ()
    extra_env: dict[str, str] = field(default_factory=dict)
    # Perception pool (travmap worker): an OpenAI-compatible endpoint in place of the VLM
    # simulator, and N segmentation worker processes in place of the in-process one.
    vlm_url: str | None = None
    vlm_model: str | None = None
    workers: int = 0
    # A biased simulated VLM (sim_node --vlm-bias): 'preset' or MATERIAL=DELTA,...
    vlm_bias: str | None = None


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@dataclass
class _Monitor:
    """What a live dashboard would keep: the newest grids and some timings."""

    scan_recv: dict[int, int] = field(default_factory=dict)
    grid_pub: list[tuple[int, int]] = field(default_factory=list)
    trav: Any = None
    slope: Any = None
    friction: Any = None
    confidence: Any = None
    health: dict[str, int] = field(default_factory=dict)
    gauges: dict[str, float] = field(default_factory=dict)
    sim_t: float = 0.0
    sim_duration: float = math.nan
    sim_done: bool = False
    grids: int = 0
    bad: int = 0
    # One assembler per map stream: full grids (1 Hz) and the windows between them.
    assemblers: dict[str, Any] = field(default_factory=dict)

    def assemble(self, name: str, payload: bytes) -> None:
        """Apply one full grid or window of stream ``name`` (decoded now: windows are small)."""
        from schemas.codec import decode
        from schemas.errors import SchemaError
        from schemas.messages import GridMap, GridWindow
        from schemas.windows import GridAssembler

        try:
            msg = decode(payload)
        except SchemaError:
            self.bad += 1
            return
        if not isinstance(msg, GridMap | GridWindow):
            self.bad += 1
            return
        self.assemblers.setdefault(name, GridAssembler()).push(msg)

    def latencies_ms(self) -> list[float]:
        """Scan published -> first grid published whose stamp is that scan's.

        A grid's stamp is the newest scan in it, so that scan surely is in it;
        a scan the service dropped (its queue keeps the newest) is in no grid
        and is not counted here (the service counts drops). Matched after the
        run, so the order in which this process read the two topics does not
        matter.
        """
        first: dict[int, int] = {}
        for stamp, t_grid in self.grid_pub:
            if stamp not in first or t_grid < first[stamp]:
                first[stamp] = t_grid
        return [
            (first[stamp] - t_scan) / 1e6
            for stamp, t_scan in self.scan_recv.items()
            if stamp in first
        ]

    def decode_raw(self) -> None:
        """The newest grid of every stream, as assembled."""
        for name, assembler in self.assemblers.items():
            setattr(self, name, assembler.grid)


class _DemoProgress:
    """The demo's bar (service.cli.progress: tqdm, on a terminal only): simulated
    seconds against the path's length, with the service's counters beside them.
    Drawn once the simulator has said how long its path is."""

    def __init__(self) -> None:
        self._draw: Any = None
        self._bar: Any = None

    def __call__(self, mon: _Monitor) -> None:
        if not math.isfinite(mon.sim_duration):
            return
        if self._draw is None:
            from service.cli.progress import sim_progress

            self._draw, self._bar = sim_progress("demo", mon.sim_duration)
        h = mon.health
        self._draw(
            mon.sim_t, mon.sim_duration, scans=h.get("scans", 0),
            segmented=h.get("frames_segmented", 0), vlm=h.get("vlm_requests", 0),
            grids=mon.grids,
        )  # fmt: skip

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


async def _watch(bus: Any, keys: Any, mon: _Monitor, stop: asyncio.Event) -> None:
    from schemas.codec import decode, peek_header, read_publish_time
    from schemas.errors import SchemaError
    from schemas.messages import Health
    from service.runtime.keys import Keys
    from service.sim_node import sim_status_key

    subs = {
        "lidar": bus.subscribe(keys.lidar, maxsize=64),
        # Every window counts (a dropped one leaves its cells stale until the next full grid).
        "trav": bus.subscribe(Keys.stream(keys.map_traversability), maxsize=256),
        "slope": bus.subscribe(Keys.stream(keys.map_slope), maxsize=64),
        "friction": bus.subscribe(Keys.stream(keys.map_friction), maxsize=64),
        "confidence": bus.subscribe(Keys.stream(keys.map_confidence), maxsize=64),
        "health": bus.subscribe(keys.health("travmap"), maxsize=4),
        "status": bus.subscribe(sim_status_key(keys), maxsize=8),
    }

    async def lidar() -> None:
        async for s in subs["lidar"]:
            # Only the stamp is needed: read the envelope, not the 1.5 MB of points.
            with contextlib.suppress(SchemaError):
                _, _, stamp = peek_header(s.payload)
                if stamp is not None:
                    sent = read_publish_time(s.attachment)
                    mon.scan_recv[stamp] = sent if sent is not None else s.recv_ns

    async def trav() -> None:
        # Stamps and publish times only; the newest grid is decoded once, at the end.
        async for s in subs["trav"]:
            try:
                _, _, stamp = peek_header(s.payload)
            except SchemaError:
                mon.bad += 1
                continue
            if stamp is None:
                continue
            sent = read_publish_time(s.attachment)
            mon.grid_pub.append((stamp, sent if sent is not None else s.recv_ns))
            mon.assemble("trav", s.payload)
            mon.grids += 1

    async def keep(name: str) -> None:
        async for s in subs[name]:
            mon.assemble(name, s.payload)

    async def health() -> None:
        async for s in subs["health"]:
            with contextlib.suppress(SchemaError):
                h = decode(s.payload, Health)
                mon.health = dict(h.counters)
                mon.gauges = dict(h.gauges)

    async def status() -> None:
        async for s in subs["status"]:
            with contextlib.suppress(SchemaError):
                h = decode(s.payload, Health)
                mon.sim_t = float(h.gauges.get("t", 0.0))
                mon.sim_duration = float(h.gauges.get("duration", math.nan))
                if h.gauges.get("done", 0.0) > 0:
                    mon.sim_done = True

    tasks = [
        asyncio.create_task(c)
        for c in (
            lidar(),
            trav(),
            keep("slope"),
            keep("friction"),
            keep("confidence"),
            health(),
            status(),
        )
    ]
    await stop.wait()
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


def score(mon: _Monitor, scene: Any) -> tuple[dict[str, Any], dict[str, npt.NDArray[np.float64]]]:
    """The demo's metrics of the monitor's newest grids (:func:`service.scoring.score_maps`)."""
    from service.scoring import score_maps

    return score_maps(scene, mon.trav, mon.slope, mon.friction)


def write_pictures(
    out: Path,
    layers: dict[str, npt.NDArray[np.float64]],
    metrics: dict[str, Any],
    *,
    resolution: float,
) -> None:
    """The run's pictures, through the shared layer styles of service.render (m per cell)."""
    from service import render

    est, gt = layers["est"], layers["gt"]
    pictures = {
        "traversability.png": ("traversability", est, "O_trav (estimate)"),
        "ground_truth.png": ("traversability", layers["gt_physical"], "O_trav (physical truth)"),
        "ground_truth_paper.png": ("traversability", gt, "O_trav (paper's truth)"),
        "slope.png": ("slope", np.degrees(layers["alpha"]), None),
        "friction.png": ("friction", layers["mu"], None),
    }
    for name, (layer, values, title) in pictures.items():
        render.write_png(
            out / name,
            render.layer_picture(layer, values, resolution=resolution, title=title, max_scale=4),
        )
    from service.scoring import write_truths

    write_truths(out, layers)  # ground_truth.npy (physical), ground_truth_paper.npy
    truths = [("physical", layers["gt_physical"], metrics.get("rmse_physical")),
              ("paper's", gt, metrics.get("rmse"))]  # fmt: skip
    render.write_png(out / "comparison.png", render.truth_comparison(est, truths))


async def run_demo(opts: DemoOptions) -> dict[str, Any]:
    from service.runtime.bus import Bus, BusConfig
    from service.runtime.keys import Keys
    from workers.sim.scene import load_scene

    scene = load_scene(opts.scene)
    out = opts.out
    out.mkdir(parents=True, exist_ok=True)
    zport, vport = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    env = dict(os.environ)
    env.update(
        {
            "PYTHONUNBUFFERED": "1",
            "TRAVMAP_SERVICE__MODE": opts.mode,
            "TRAVMAP_TRAV__INTERPOLATION": "true" if opts.interpolation else "false",
            **({} if opts.assumed else {"TRAVMAP_TRAV__MU_ASSUMED": "null"}),
            "TRAVMAP_CACHE__CONTINUITY": opts.continuity,
        }
    )
    env.update(opts.extra_env)
    py = sys.executable
    common = ["--zenoh-mode", "client", "--zenoh-connect", endpoint, "--robot", opts.robot]
    lo, hi = opts.vlm_latency_s
    sim_cmd = [
        py, "-m", "service.sim_node", *common, "--vlm-port", str(vport),
        "--rate", str(opts.rate), "--seed", str(opts.seed), "--vlm-latency", f"{lo},{hi}",
        "--seg-latency", str(opts.seg_latency_s), "--start-delay", "1.0",
    ]  # fmt: skip
    if opts.scene:
        sim_cmd += ["--scene", opts.scene]
    if opts.duration_s is not None:
        sim_cmd += ["--duration", str(opts.duration_s)]
    if opts.vlm_bias is not None:
        sim_cmd += ["--vlm-bias", opts.vlm_bias]
    worker_cmds = [
        [py, "-m", "service", "worker", "segment", "--backend", "sim", "--name", f"sim-w{i}",
         "--sim-latency", str(opts.seg_latency_s), "--seed", str(opts.seed + i), *common,
         *(["--scene", opts.scene] if opts.scene else [])]
        for i in range(opts.workers)
    ]  # fmt: skip
    if opts.workers:
        sim_cmd.append("--no-segmenter")  # the worker processes segment, asking sim/labels
    svc_cmd = [
        py,
        "-m",
        "service",
        "serve",
        *common,
        "--vlm-url",
        opts.vlm_url or f"http://127.0.0.1:{vport}/v1",
        "--mode",
        opts.mode,
        *(["--vlm-model", opts.vlm_model] if opts.vlm_model else []),
        *opts.serve_args,
    ]
    keys = Keys(robot=opts.robot)
    mon = _Monitor()
    t_start = time.monotonic()
    # Extra listen endpoints let a live `travmap monitor --zenoh-connect ...` watch the run.
    router = BusConfig(mode="router", listen=(endpoint, *opts.listen), connect=opts.connect)
    async with Bus.open(router) as bus:
        stop = asyncio.Event()
        watcher = asyncio.create_task(_watch(bus, keys, mon, stop))
        try:
            # Stopped in reverse order (the robot, the workers, then the service) however
            # this block ends: done, failed, cancelled by SIGTERM or Ctrl-C. Each child
            # also ends by itself if this process dies (service.runtime.children).
            with cancel_on_sigterm(), Children() as kids:
                kids.start("service", svc_cmd, env=env, log_path=out / "service.log")
                for i, cmd in enumerate(worker_cmds):
                    kids.start(f"worker {i}", cmd, env=env, log_path=out / f"worker-{i}.log")
                # The service reports health once its kernels are warm (on a fresh
                # checkout numba compiles them first): only then does the robot start.
                if opts.progress:
                    sys.stderr.write("travmap demo: starting the service (a first run compiles)\n")
                deadline = time.monotonic() + 120.0
                while not mon.health:
                    kids.check()
                    if time.monotonic() > deadline:
                        msg = f"the service did not come up in 120 s; see {out / 'service.log'}"
                        raise RuntimeError(msg)
                    await asyncio.sleep(0.1)
                kids.start("simulator", sim_cmd, env=env, log_path=out / "sim.log")
                last_draw = 0.0
                progress = _DemoProgress()
                while True:
                    await asyncio.sleep(0.1)
                    now = time.monotonic() - t_start
                    if opts.progress and now - last_draw >= 0.5:
                        progress(mon)
                        last_draw = now
                    if mon.sim_done:
                        break
                    kids.check()  # any child that ends before the robot is done fails the run
                await asyncio.sleep(1.0)  # the last scans' grids
                kids.check(allowed=("simulator",))
                if opts.progress:
                    progress(mon)
                    progress.close()
        finally:
            stop.set()
            await watcher
    wall = time.monotonic() - t_start
    mon.decode_raw()
    metrics, layers = score(mon, scene)
    metrics["decisions"] = decisions(layers, scene.resolution, seed=opts.seed)
    lat_list = mon.latencies_ms()
    (out / "latency_ms.json").write_text(json.dumps([round(x, 2) for x in lat_list]))
    lat = np.array(lat_list) if lat_list else np.array([math.nan])
    h = mon.health
    metrics.update(
        {
            "slope_mae_deg": metrics["slope_mae_deg"],
            "scans_lidar": h.get("scans", 0),
            "frames_camera": h.get("frames_camera", 0),
            "frames_segmented": h.get("frames_segmented", 0),
            "vlm_requests": h.get("vlm_requests", 0),
            "trav_updates": h.get("trav_updates", 0),
            "trav_latency_ms_p50": float(np.percentile(lat, 50)),
            "trav_latency_ms_p99": float(np.percentile(lat, 99)),
            "service_latency_ms_p50": mon.gauges.get("scan_to_grid_ms_p50"),
            "service_latency_ms_p99": mon.gauges.get("scan_to_grid_ms_p99"),
            # Where the service's latency goes, per stage and per map-lock holder (ms):
            # service/pipelines/latency.py.
            "service_stages_ms": _stage_table(mon.gauges),
            "wall_s": round(wall, 2),
            "mode": opts.mode,
            "scene": scene.name,
            "rate": opts.rate,
            "seed": opts.seed,
            "bad_messages": h.get("bad_messages", 0),
            "no_pose": h.get("no_pose", 0),
            # How this process assembled each map stream (schemas/windows.py): full
            # grids, windows, stale ones, and windows pasted again over a full grid
            # that arrived after them.
            "streams": {name: asm.counters() for name, asm in mon.assemblers.items()},
            # From the service's health: answers per segmentation worker, retries elsewhere.
            "requests_per_worker": {
                k.removeprefix("seg_requests[").removesuffix("]"): v
                for k, v in h.items()
                if k.startswith("seg_requests[")
            },
            "seg_retries": h.get("seg_retries", 0),
            "vlm": opts.vlm_url or "simulator",
            "vlm_bias": opts.vlm_bias,
            # Friction learnt from wheel slip (sensors/odom): evidence windows and slides.
            "slip_evidence": h.get("slip_evidence", 0),
            "slides": h.get("slides", 0),
        }
    )
    from service.learning_score import mu_by_material, mu_from_gauges

    # mu per material, before (the VLM's answer) and after learning (what the map uses),
    # from the service's last health: its mu_vlm[...] and mu_used[...] gauges.
    learnt = mu_by_material(scene, mu_from_gauges(mon.gauges))
    metrics["mu_by_material"] = learnt["materials"]
    metrics["mu_mae_before"] = learnt["mu_mae_before"]
    metrics["mu_mae_after"] = learnt["mu_mae_after"]
    for k, v in list(metrics.items()):
        if isinstance(v, float):
            metrics[k] = round(v, 3) if math.isfinite(v) else None
    write_pictures(out, layers, metrics, resolution=scene.resolution)
    from service.store.map_export import write_grid_files

    # traversability.npy, grid.json and the Nav2 map.yaml + map.pgm, on the scene's grid.
    metrics["files"] = write_grid_files(out, layers["est"], scene.grid_spec())
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return metrics


def _stage_table(gauges: dict[str, float]) -> dict[str, dict[str, float]]:
    """``stage_<name>_ms_p50``/``_p99`` gauges as {name: {"p50": ms, "p99": ms}}."""
    out: dict[str, dict[str, float]] = {}
    for k, v in gauges.items():
        if k.startswith("stage_") and k.endswith(("_ms_p50", "_ms_p99")):
            name, q = k[len("stage_") : -len("_ms_p50")], k[-3:]
            out.setdefault(name, {})[q] = round(float(v), 3)
    return out


def add_parser(sub: Any) -> argparse.ArgumentParser:
    from service.sim_node import seconds_range

    p: argparse.ArgumentParser = sub.add_parser(
        "demo",
        help="run the whole system on the simulated arena and score it",
        description=(
            "Run everything on loopback: the simulated paper arena (LiDAR + RGB-D in real time), "
            "the VLM simulator over HTTP, the simulated segmenter, and the service, then score the "
            "map against the ground truth. Writes traversability.png, slope.png, friction.png, "
            "ground_truth.png, comparison.png and metrics.json to --out."
        ),
    )
    p.add_argument("--scene", metavar="FILE", help="scene file (default: the shipped paper-arena)")
    p.add_argument(
        "--mode",
        choices=("improved", "paper"),
        default="improved",
        help="pipeline (default improved)",
    )
    p.add_argument(
        "--rate", type=float, default=1.0, help="playback speed; 0.17 is the paper's slowed run"
    )
    p.add_argument(
        "--duration", type=float, default=None, metavar="S", help="stop after S simulated seconds"
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    p.add_argument("--out", type=Path, default=Path("out"), help="output folder (default out/)")
    p.add_argument(
        "--vlm-latency",
        type=seconds_range,
        default=(3.0, 6.0),
        metavar="LOW,HIGH",
        help="VLM answer time, s",
    )
    p.add_argument(
        "--vlm-bias",
        metavar="SPEC",
        help="bias the simulated VLM: MATERIAL=DELTA,... (snow=0.3) or 'preset' (a real "
        "model's errors); the map then learns mu from wheel slip where the robot drives",
    )
    p.add_argument("--no-interpolation", action="store_true", help="turn eqs. 16-18 off")
    p.add_argument(
        "--no-assumed",
        action="store_true",
        help="leave slope-only cells unknown (no trav.mu_assumed), as the paper does",
    )
    p.add_argument("--continuity", choices=("canonical", "paper", "off"), default="canonical")
    p.add_argument(
        "--json", action="store_true", help="print the metrics JSON as the last stdout line"
    )
    p.add_argument(
        "--zenoh-listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="also listen here (e.g. tcp/127.0.0.1:7447) so `travmap monitor` can watch live",
    )
    pool = p.add_argument_group("perception pool")
    pool.add_argument(
        "--vlm-url",
        metavar="URL",
        help="an OpenAI-compatible endpoint (OpenAI, vLLM, Ollama /v1, llama.cpp server) in "
        "place of the VLM simulator; the key comes from $OPENAI_API_KEY (deploy/README.md)",
    )
    pool.add_argument("--vlm-model", metavar="NAME", help="model name for --vlm-url")
    pool.add_argument(
        "--workers",
        type=int,
        default=0,
        metavar="N",
        help="N segmentation worker processes (`travmap worker segment --backend sim`) in "
        "place of the simulator's in-process segmenter; the JSON gains requests_per_worker",
    )
    p.add_argument(
        "--zenoh-connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="join an existing router (e.g. rmw_zenoh's, tcp/localhost:7447): the demo's "
        "router dials it, so ROS 2 nodes there see the map (with --ros2)",
    )
    from service.ros2.cli import add_record_argument, add_ros2_arguments

    # The simulator is the robot here: the bridge only publishes (no ROS 2 sensors in).
    add_ros2_arguments(p, ingest=False)
    add_record_argument(p)
    p.set_defaults(func=main)
    return p


def _table(m: dict[str, Any]) -> str:
    rows = [
        ("mode", m["mode"]), ("scene", m["scene"]), ("RMSE, paper's truth", m["rmse"]),
        ("  with assumed cells", m["rmse_with_assumed"]),
        ("  on ramps", m["rmse_ramps"]), ("RMSE, physical truth", m["rmse_physical"]),
        ("  with assumed cells", m["rmse_with_assumed_physical"]),
        ("  on ramps", m["rmse_ramps_physical"]), ("ramp coverage %", m["coverage_pct"]),
        ("  without assumed %", m["coverage_without_assumed_pct"]),
        ("  measured only %", m["coverage_measured_pct"]),
        ("arena known %", m["known_pct"]),
        ("  without assumed %", m["known_without_assumed_pct"]),
        ("slope MAE deg", m["slope_mae_deg"]),
        ("mu MAE", m["mu_mae"]),
        ("mu MAE/material, VLM", m.get("mu_mae_before")),
        ("  after learning", m.get("mu_mae_after")),
        ("slip evidence", m.get("slip_evidence")), ("LiDAR scans", m["scans_lidar"]),
        ("camera frames", m["frames_camera"]),
        ("frames segmented", m["frames_segmented"]), ("VLM requests", m["vlm_requests"]),
        ("trav updates", m["trav_updates"]), ("trav latency p50 ms", m["trav_latency_ms_p50"]),
        ("trav latency p99 ms", m["trav_latency_ms_p99"]), ("wall s", m["wall_s"]),
    ]  # fmt: skip
    return "\n".join(f"  {k:<22} {'-' if v is None else v}" for k, v in rows)


def main(args: argparse.Namespace) -> int:
    if args.rate <= 0:
        print("travmap demo: --rate must be > 0", file=sys.stderr)
        return 2
    if args.workers < 0:
        print("travmap demo: --workers must be >= 0", file=sys.stderr)
        return 2
    if args.vlm_url and not args.vlm_url.startswith(("http://", "https://")):
        print(
            f"travmap demo: --vlm-url must be http(s)://..., got {args.vlm_url!r}", file=sys.stderr
        )
        return 2
    if args.scene:
        from workers.sim.scene import load_scene

        try:
            load_scene(args.scene)
        except (OSError, ValueError) as exc:
            print(f"travmap demo: {exc}", file=sys.stderr)
            return 2
    from service.ros2.cli import ros2_argv

    serve_args = ros2_argv(args, ingest=False)
    if args.record is not None:
        if args.record.suffix != ".mcap" or args.record.exists():
            why = "must end in .mcap" if args.record.suffix != ".mcap" else "exists already"
            print(f"travmap demo: --record {args.record} {why}", file=sys.stderr)
            return 2
        serve_args += ["--record", str(args.record.resolve())]
    if args.vlm_bias is not None:
        from workers.sim.vlm_server import parse_vlm_bias

        try:
            parse_vlm_bias(args.vlm_bias)
        except ValueError as exc:
            print(f"travmap demo: {exc}", file=sys.stderr)
            return 2
    opts = DemoOptions(
        scene=args.scene, mode=args.mode, rate=args.rate, duration_s=args.duration, seed=args.seed,
        out=args.out, vlm_latency_s=args.vlm_latency, interpolation=not args.no_interpolation,
        assumed=not args.no_assumed,
        continuity=args.continuity, listen=tuple(args.zenoh_listen),
        vlm_url=args.vlm_url, vlm_model=args.vlm_model, workers=args.workers,
        vlm_bias=args.vlm_bias,
        connect=tuple(args.zenoh_connect), serve_args=tuple(serve_args),
    )  # fmt: skip
    try:
        metrics = asyncio.run(run_demo(opts))
    except RuntimeError as exc:
        print(f"travmap demo: {exc}", file=sys.stderr)
        return 1
    except asyncio.CancelledError:  # SIGTERM: the children are stopped already
        print("travmap demo: stopped (SIGTERM)", file=sys.stderr)
        return EXIT_TERMINATED
    print(f"travmap demo: results in {opts.out}/")
    print(_table(metrics))
    if args.json:
        print(json.dumps(metrics))
    return 0


def decisions(
    layers: dict[str, npt.NDArray[np.float64]], resolution: float, *, seed: int
) -> dict[str, Any]:
    """Decision metrics of the map (workers/decisions.py): 200 seeded pairs, 0.3 m footprint.

    Against the physical truth where the scoring provides one (``gt_physical``),
    else the paper's (``gt``); ``truth`` says which."""
    from workers.decisions import ROBOT_RADIUS_M, decision_metrics
    from workers.planning import PlanParams

    truth = "physical" if "gt_physical" in layers else "paper"
    gt = layers["gt_physical"] if truth == "physical" else layers["gt"]
    params = PlanParams(radius_m=ROBOT_RADIUS_M)
    m = decision_metrics(layers["est"], gt, resolution, pairs=200, seed=seed, params=params)
    return {
        **m.to_dict(),
        "truth": truth,
        "radius_m": ROBOT_RADIUS_M,
        "cost_weight": params.cost_weight,
    }
