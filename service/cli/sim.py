"""``travmap sim``: the simulated arena from the command line.

* ``travmap sim info [--scene FILE]``: validate a scene, print a summary.
* ``travmap sim ground-truth [--scene FILE] [--step-limit M] --out DIR``: the
  true layers on the scene's grid as ``.npy`` (``trav``: the paper's truth,
  ``trav_physical``: the physical truth, ``step_mask``, ``alpha``, ``mu``,
  ``material``, ``ramp_mask``), ``grid.json`` and a picture of each truth,
  ``ground_truth.png`` and ``ground_truth_physical.png`` (docs/DESIGN.md,
  "Two ground truths").
* ``travmap sim record [--scene FILE] [--duration S] --out run.mcap``: the
  sensor streams as a rosbag2 MCAP (see :mod:`workers.sim.record`).

Without ``--scene`` the packaged paper arena is used. A bad scene file is
reported with the offending field and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import textwrap
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from workers.sim.scene import Scene

__all__ = ["add_parser", "main"]

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2
PNG_CELL_PX = 8  # pixels per cell edge in ground_truth.png


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = sub.add_parser(
        "sim",
        help="the simulated arena: record sensor streams to MCAP, ground truth",
        description=(
            "The simulated arena: check a scene file, write its ground truth, or record the "
            "robot's sensor streams to a rosbag2 MCAP. Without --scene, the packaged "
            "paper-arena is used."
        ),
    )
    ssub = p.add_subparsers(dest="sim_command", metavar="SUBCOMMAND")
    scene_help = "scene JSON file (default: the packaged paper-arena)"

    info = ssub.add_parser("info", help="validate a scene and print a summary")
    info.add_argument("--scene", metavar="FILE", help=scene_help)

    gt = ssub.add_parser(
        "ground-truth",
        help="write both truths (the paper's, the physical), alpha/mu layers, grid.json, PNGs",
        description=(
            "Write the scene's ground truth: the paper's (trav.npy: slope and friction of the "
            "surface under each cell's centre) and the physical one (trav_physical.npy: the "
            "same, but 100 where a vertical face higher than the robot's step limit passes "
            "through a cell or along its edge; -1 outside the scene)."
        ),
    )
    gt.add_argument("--scene", metavar="FILE", help=scene_help)
    gt.add_argument("--out", metavar="DIR", required=True, help="output directory")
    gt.add_argument(
        "--step-limit",
        metavar="M",
        type=float,
        default=0.15,
        help="the highest step the robot drives up or down, m (default 0.15)",
    )

    gen = ssub.add_parser(
        "generate",
        help="write a random scene (6-15 ramps, 3-30 deg, any yaw, slippery materials)",
        description=(
            "Write a random scene nobody tuned to: 6-15 ramps of random size, rotation and "
            "slope (3-30 deg), materials from the simulator's table (snow, ice and wet tiles "
            "among them), and a path that passes beside them and sometimes between two. The "
            "same --seed always gives the same scene. Use it with --scene anywhere."
        ),
    )
    gen.add_argument("--seed", type=int, required=True, help="the scene's seed")
    gen.add_argument("--out", metavar="FILE", required=True, help="scene JSON to write")
    gen.add_argument(
        "--traction",
        action="store_true",
        help="drive under the traction limit (the robot slips, stalls, slides) and climb "
        "and descend up to three ramps, the slippery one among them",
    )

    rec = ssub.add_parser("record", help="record the sensor streams as a rosbag2 MCAP")
    rec.add_argument("--scene", metavar="FILE", help=scene_help)
    rec.add_argument(
        "--duration", metavar="S", type=float, help="simulated seconds (default: the whole path)"
    )
    rec.add_argument(
        "--out", metavar="PATH", required=True,
        help="run.mcap for one MCAP file, any other name for a rosbag2 directory",
    )  # fmt: skip
    rec.add_argument("--seed", type=int, default=0, help="sensor noise seed (default 0)")
    rec.add_argument(
        "--no-compress", action="store_true", help="no zstd chunk compression (larger, faster)"
    )
    p.set_defaults(func=main, sim_parser=p)
    return p


def _error(text: str) -> int:
    print(f"travmap sim: {text}", file=sys.stderr)
    return EXIT_USAGE


def _load(path: str | None) -> Scene:
    from workers.sim.scene import load_scene

    return load_scene(path)


def main(args: argparse.Namespace) -> int:
    from workers.sim.scene import SceneError

    command = getattr(args, "sim_command", None)
    if command is None:
        args.sim_parser.print_help(sys.stderr)
        return EXIT_USAGE
    if command == "generate":
        return _generate(args.seed, Path(args.out), traction=args.traction)
    try:
        scene = _load(args.scene)
    except SceneError as exc:
        where = args.scene if args.scene else "the packaged paper-arena"
        return _error(f"bad scene {where}: {exc}")
    if command == "info":
        sys.stdout.write(summary(scene))
        return EXIT_OK
    if command == "ground-truth":
        return _ground_truth(scene, Path(args.out), args.step_limit)
    return _record(scene, args)


def _generate(seed: int, out: Path, *, traction: bool = False) -> int:
    import json

    from workers.sim.generate import generate_scene_dict
    from workers.sim.scene import parse_scene

    doc = generate_scene_dict(seed, traction=traction)
    scene = parse_scene(doc)  # what is written is a valid scene, checked as any other
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    except OSError as exc:
        return _error(f"cannot write {out}: {exc}")
    mats = sorted({r.material for r in scene.ramps})
    print(
        f"wrote {out}: {len(scene.ramps)} ramps ({', '.join(mats)}), "
        f"{len(scene.trajectory.waypoints)} waypoints, {scene.grid_spec().width} x "
        f"{scene.grid_spec().height} cells"
    )
    return EXIT_OK


def summary(scene: Scene) -> str:
    """A human-readable description of a scene: grid, materials, ramps (with true O_trav), path."""
    from workers.sim.ground_truth import ground_truth, trav_occupancy
    from workers.sim.terrain import Terrain
    from workers.sim.trajectory import Trajectory

    spec = scene.grid_spec()
    (x0, y0), (x1, y1) = scene.bounds
    lines = [f"scene {scene.name}"]
    if scene.description:
        lines += textwrap.wrap(scene.description, 88, initial_indent="  ", subsequent_indent="  ")
    lines.append(
        f"grid: {spec.width} x {spec.height} cells of {spec.resolution:g} m, origin "
        f"({spec.origin_x:g}, {spec.origin_y:g}) m; bounds ({x0:g}, {y0:g}) .. ({x1:g}, {y1:g}) m"
    )
    lines.append(f"{len(scene.materials)} materials (ground: {scene.ground_material}):")
    lines.append("  id  name            mu      aliases")
    for i, m in enumerate(scene.materials):
        est = " (estimate)" if m.estimate else ""
        lines.append(f"  {i:>2}  {m.name:<14} {m.friction:5.2f}{est:<11} {', '.join(m.aliases)}")
    lines.append(f"{len(scene.ramps)} ramps:")
    lines.append("   #  material        slope  centre (m)        L x W (m)   yaw  height  O_trav")
    for k, r in enumerate(scene.ramps):
        mu = scene.frictions[scene.material_id(r.material)]
        o = float(trav_occupancy(mu, r.slope))
        centre = f"({r.center[0]:.2f}, {r.center[1]:.2f})"
        lines.append(
            f"  {k:>2}  {r.material:<14} {r.slope_deg:6.2f}  {centre:<16}  "
            f"{r.length:g} x {r.width:g}  {r.yaw_deg:>5g}  {r.height:6.3f}  {o:6.1f}"
        )
    gt = ground_truth(scene, spec)
    area = sum(r.area for r in scene.ramps)
    lines.append(
        f"ramp area: {area:g} m^2, {int(gt.ramp_mask.sum())} cells with their centre on a ramp"
    )
    traj = Trajectory(scene.trajectory, Terrain.from_scene(scene), frictions=scene.frictions)
    t = scene.trajectory
    lines.append(
        f"trajectory: {len(t.waypoints)} waypoints, {traj.length_m:.1f} m at {t.speed:g} m/s, "
        f"{traj.duration_s:.1f} s (turns at {t.turn_rate_deg_s:g} deg/s); "
        f"sensor height {t.sensor_height:g} m"
    )
    if traj.drive is not None:
        d = traj.drive
        lines.append(
            f"traction drive: {d.legs} legs, {d.stalls} given up (stalled), wheels saturated "
            f"{100 * float(d.slipping.mean()):.1f} % of the time"
        )
    return "\n".join(lines) + "\n"


def _ground_truth(scene: Scene, out: Path, step_limit_m: float) -> int:
    import cv2
    import numpy as np
    import numpy.typing as npt

    from workers.sim.ground_truth import ground_truth

    try:
        gt = ground_truth(scene, step_limit_m=step_limit_m)
    except ValueError as exc:
        return _error(f"--step-limit: {exc}")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return _error(f"cannot create output directory {str(out)!r}: {exc.strerror}")
    layers: dict[str, tuple[npt.NDArray[Any], str, str | None]] = {
        "trav": (gt.trav, "O_trav in [0, 100] (METHOD section 4, clamped)", "paper"),
        "trav_physical": (
            gt.physical,
            "O_trav in [0, 100], 100 where a face above the step limit passes or borders, "
            "-1 outside the scene (docs/DESIGN.md)",
            "physical",
        ),
        "step_mask": (gt.step, "cells a face above the step limit passes through or borders", None),
        "alpha": (gt.alpha, "slope angle, rad", None),
        "mu": (gt.mu, "friction coefficient", None),
        "material": (gt.material, "material id (index into materials)", None),
        "ramp_mask": (gt.ramp_mask, "cell centre on a ramp top: the coverage area", None),
    }
    for name, (arr, _, _) in layers.items():
        np.save(out / f"{name}.npy", arr)
    meta = {
        "scene": scene.name,
        "grid": gt.spec.to_dict(),
        "layout": "row i along world +y, column j along +x; values at cell centres",
        "step_limit_m": gt.step_limit_m,
        "materials": [
            {"id": i, "name": m.name, "friction": m.friction, "estimate": m.estimate}
            for i, m in enumerate(scene.materials)
        ],
        "layers": {
            name: {"file": f"{name}.npy", "dtype": str(arr.dtype), "meaning": text}
            | ({"truth": truth} if truth else {})
            for name, (arr, text, truth) in layers.items()
        },
    }
    (out / "grid.json").write_text(json.dumps(meta, indent=2) + "\n")
    # O_trav 0 (easy) .. 100 (lethal) as a colour map; row 0 at the bottom, like the world.
    for fname, trav in (("ground_truth.png", gt.trav), ("ground_truth_physical.png", gt.physical)):
        grey = np.clip(trav * 2.55, 0, 255).astype(np.uint8)
        img = cv2.applyColorMap(grey[::-1], cv2.COLORMAP_TURBO)
        img = cv2.resize(img, None, fx=PNG_CELL_PX, fy=PNG_CELL_PX, interpolation=cv2.INTER_NEAREST)
        if not cv2.imwrite(str(out / fname), img):
            print(f"travmap sim: could not write {out / fname}", file=sys.stderr)
            return EXIT_FAILURE
    print(
        f"ground truth of {scene.name} ({gt.spec.width} x {gt.spec.height} cells) in {out}: "
        f"the paper's (trav.npy) and the physical (trav_physical.npy, "
        f"{int(gt.step.sum())} step cells above {gt.step_limit_m:g} m)"
    )
    return EXIT_OK


def _record(scene: Scene, args: argparse.Namespace) -> int:
    from service.cli.progress import sim_progress
    from workers.sim.record import RecordError, record_mcap
    from workers.sim.simulator import Simulator

    duration = args.duration
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        return _error(f"--duration must be > 0 s, got {duration!r}")
    out = Path(args.out)
    if out.exists():
        return _error(f"--out {str(out)!r} exists already; not overwriting")
    sim = Simulator(scene, seed=args.seed)
    # A bar on a terminal only (service/cli/progress.py); nothing in logs and pipes.
    end = sim.duration_s if duration is None else min(duration, sim.duration_s)
    progress, bar = sim_progress("recording", end)
    t0 = time.monotonic()
    try:
        stats = record_mcap(
            sim, out, duration_s=duration, compress=not args.no_compress, progress=progress
        )
    except RecordError as exc:
        bar.close()
        print(f"travmap sim: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    bar.close()
    wall = time.monotonic() - t0
    total = sum(stats.counts.values())
    files = [stats.path] if stats.path.is_file() else list(stats.path.iterdir())
    size_mb = sum(f.stat().st_size for f in files) / 1e6
    print(
        f"wrote {stats.path} ({size_mb:.1f} MB): {stats.duration_s:.1f} s simulated in "
        f"{wall:.1f} s, {total} messages ("
        + ", ".join(f"{topic} {n}" for topic, n in stats.counts.items())
        + ")"
    )
    return EXIT_OK
