"""``travmap experiment``: the paper's Tables III, IV and V, and paper vs improved, in minutes.

The orchestrator of ``travmap serve`` runs on a virtual clock
(:mod:`service.experiment`): the sensor stream and the simulated VLM's and
segmenter's latencies are events on one simulated timeline, so a 99 s path
at the paper's slowed rate 0.17 (582 s of simulated time) costs only its
compute. Writes ``report.md``, ``results.json``, figures and one file per
finished run (``runs/``, for ``--resume``) to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["add_parser", "main"]

_CHOICES = ("continuity", "interpolation", "realtime", "modes", "decisions", "learning", "all")


def add_parser(sub: Any) -> argparse.ArgumentParser:
    from service.sim_node import seconds_range

    p: argparse.ArgumentParser = sub.add_parser(
        "experiment",
        help="the paper's Tables III-V and paper vs improved, on a virtual clock",
        description=(
            "Repeat the paper's experiments on the simulated arena with the real orchestrator "
            "on a virtual clock (VLM 3-6 s and segmenter 0.15 s of simulated time; compute "
            "takes none). continuity: Table III, continuity on vs off (default 7 trials). "
            "interpolation: Table IV, on vs off (9). realtime: Table V, rate 1.0 vs 0.17, "
            "coverage over the ramps (4). modes: paper vs improved mode on the same streams "
            "and seeds (4). decisions: paper, improved and perfect perception judged by the "
            "paths a planner takes on their maps, against the physical truth (3). learning: "
            "friction learnt from wheel slip vs none, under the biased VLM preset, on the "
            "slip-ramps scene (the robot slips on its path; 2). all: every "
            "one but learning, shared runs run once. Trial k uses perception "
            "seed k; the sensor stream is the same for every trial, as the paper's ROS bag."
        ),
    )
    p.add_argument("which", choices=_CHOICES, help="the experiment to run")
    p.add_argument(
        "--trials",
        type=int,
        default=None,
        metavar="N",
        help="trials per variant (default: each table's)",
    )
    p.add_argument("--scene", metavar="FILE", help="scene file (default: the shipped paper-arena)")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("out/experiment"),
        help="output folder (default out/experiment)",
    )
    p.add_argument("--json", action="store_true", help="print the results as the last stdout line")
    p.add_argument(
        "--resume", action="store_true", help="reuse the runs already finished in --out/runs"
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="worker processes (default: the CPU count, at most 2)",
    )
    p.add_argument(
        "--duration", type=float, default=None, metavar="S", help="play only S simulated seconds"
    )
    p.add_argument(
        "--sensor-seed", type=int, default=0, help="seed of the sensors' noise (default 0)"
    )
    p.add_argument(
        "--vlm-latency",
        type=seconds_range,
        default=(3.0, 6.0),
        metavar="LOW,HIGH",
        help="VLM answer time in simulated s (paper: 3,6)",
    )
    p.add_argument(
        "--generated",
        type=int,
        default=0,
        metavar="N",
        help="also run on N generated scenes (travmap sim generate, seeds 1..N), each in "
        "OUT/generated-K/, with a table over all scenes in OUT/scenes.md",
    )
    p.add_argument(
        "--vlm-bias",
        metavar="SPEC",
        default=None,
        help="the simulated VLM's bias: 'preset' (a real model's errors) or MATERIAL=DELTA,... "
        "(learning's default: preset; the others': none)",
    )
    p.add_argument(
        "--small-sensors",
        action="store_true",
        help="212x120 camera and 32x256 LiDAR, for quick checks (not the paper's sensors)",
    )
    p.set_defaults(func=main)
    return p


def _say(msg: str) -> None:
    sys.stderr.write(f"travmap experiment: {msg}\n")
    sys.stderr.flush()


def _compact(row: dict[str, Any]) -> dict[str, Any]:
    keys = (
        "label", "n", "rmse_mean", "rmse_std", "coverage_mean", "coverage_std",
        "slope_mae_deg", "vlm_requests", "frames_segmented_mean", "mu_mae_mean",
        "coverage_measured_mean", "coverage_without_assumed_mean", "rmse_with_assumed_mean",
        # Against the paper's truth without a suffix, the physical truth with one.
        "rmse_ramps_mean", "rmse_physical_mean", "rmse_ramps_physical_mean",
        "rmse_with_assumed_physical_mean", "ring_share_mean", "ring_share_physical_mean",
    )  # fmt: skip
    return {k: row[k] for k in keys}


def main(args: argparse.Namespace) -> int:
    if args.trials is not None and args.trials < 1:
        print("travmap experiment: --trials must be >= 1", file=sys.stderr)
        return 2
    if args.workers is not None and args.workers < 1:
        print("travmap experiment: --workers must be >= 1", file=sys.stderr)
        return 2
    if args.duration is not None and args.duration <= 0:
        print("travmap experiment: --duration must be > 0", file=sys.stderr)
        return 2
    if args.generated < 0:
        print("travmap experiment: --generated must be >= 0", file=sys.stderr)
        return 2
    from workers.sim.scene import load_scene

    try:
        load_scene(args.scene)
    except (OSError, ValueError) as exc:
        print(f"travmap experiment: {exc}", file=sys.stderr)
        return 2
    if args.vlm_bias is not None:
        from workers.sim.vlm_server import parse_vlm_bias

        try:
            parse_vlm_bias(args.vlm_bias)
        except ValueError as exc:
            print(f"travmap experiment: {exc}", file=sys.stderr)
            return 2
    if args.which == "learning":
        return _run_learning(args)
    from service.experiment.plan import EXPERIMENTS

    names = list(EXPERIMENTS) if args.which == "all" else [args.which]
    out: Path = args.out
    if not args.generated:
        rc, _aggs = _run_scene(args, names, args.scene, out)
        return rc
    # The arena (or --scene) and N generated scenes nobody tuned to, each in its folder.
    from workers.sim.generate import generate_scene_dict

    scenes: list[tuple[str, str | None]] = [(Path(args.scene).stem if args.scene else "arena",
                                             args.scene)]  # fmt: skip
    (out / "scenes").mkdir(parents=True, exist_ok=True)
    for seed in range(1, args.generated + 1):
        path = out / "scenes" / f"generated-{seed}.json"
        path.write_text(json.dumps(generate_scene_dict(seed), indent=1) + "\n")
        scenes.append((f"generated-{seed}", str(path)))
    per_scene: dict[str, dict[str, Any]] = {}
    for label, scene in scenes:
        _say(f"scene {label}")
        rc, aggs = _run_scene(args, names, scene, out / label)
        if rc != 0:
            return rc
        per_scene[label] = aggs
    summary = _scenes_md(names, per_scene)
    (out / "scenes.md").write_text(summary + "\n")
    print("\n" + summary)
    (out / "scenes.json").write_text(json.dumps(per_scene, indent=1) + "\n")
    if args.json:
        print(json.dumps({lbl: {n: {r["variant"]: _compact(r) for r in a[n]["rows"]}
                                for n in names} for lbl, a in per_scene.items()}))  # fmt: skip
    return 0


def _run_learning(args: argparse.Namespace) -> int:
    """``experiment learning``: no learning vs learning, under the biased VLM."""
    from service.experiment.learning import learning_scene_path, run_learning
    from service.experiment.runner import StreamSpec
    from service.sim_node import SMALL_CAMERA, SMALL_LIDAR

    camera = lidar = None
    if args.small_sensors:
        camera, lidar = SMALL_CAMERA, SMALL_LIDAR
    stream = StreamSpec(
        scene=args.scene or learning_scene_path(), sensor_seed=args.sensor_seed, camera=camera,
        lidar=lidar, duration_s=args.duration, vlm_latency_s=args.vlm_latency, decisions=True,
        vlm_bias=args.vlm_bias or "preset",
    )  # fmt: skip
    t0 = time.perf_counter()
    try:
        doc = run_learning(stream, args.trials or 2, args.out, log=_say)
    except ValueError as exc:
        print(f"travmap experiment: {exc}", file=sys.stderr)
        return 2
    from service.experiment.learning import report_md

    print(report_md(doc))
    print(f"\ntravmap experiment: report.md, results.json and mu_vs_time.png in {args.out}/ "
          f"({time.perf_counter() - t0:.0f} s)")  # fmt: skip
    if args.json:
        print(json.dumps(doc["rows"]))
    return 0


def _scenes_md(names: list[str], per_scene: dict[str, dict[str, Any]]) -> str:
    """One table per experiment: a row per scene and variant, then the generated scenes'
    mean (each scene's mean over its trials, averaged over the scenes)."""
    from service.experiment.plan import EXPERIMENTS
    from service.experiment.report import _COLUMN_TITLES, _fmt

    parts = []
    for n in names:
        cols = EXPERIMENTS[n].columns
        head = ["scene", "version", *(_COLUMN_TITLES[c] for c in cols)]
        lines = [f"### {EXPERIMENTS[n].title}", "", "| " + " | ".join(head) + " |",
                 "|" + "---|" * len(head)]  # fmt: skip
        generated = [a for lbl, a in per_scene.items() if lbl.startswith("generated-")]
        for lbl, aggs in per_scene.items():
            for row in aggs[n]["rows"]:
                cells = [lbl, row["label"], *(_fmt(row.get(f"{c}_mean")) for c in cols)]
                lines.append("| " + " | ".join(cells) + " |")
        if generated:
            for k, row in enumerate(generated[0][n]["rows"]):
                vals = []
                for c in cols:
                    xs = [a[n]["rows"][k].get(f"{c}_mean") for a in generated]
                    xs = [x for x in xs if x is not None]
                    vals.append(_fmt(sum(xs) / len(xs)) if xs else "-")
                label = f"mean of {len(generated)} generated"
                lines.append("| " + " | ".join([label, row["label"], *vals]) + " |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts)


def _run_scene(
    args: argparse.Namespace, names: list[str], scene: str | None, out: Path
) -> tuple[int, dict[str, Any]]:
    """The experiments ``names`` on one scene, written to ``out``; (exit status, aggregates)."""
    from service.experiment.plan import (
        EXPERIMENTS,
        aggregate,
        map_file,
        plan_runs,
        run_plan,
        trials_of,
    )
    from service.experiment.report import table_md, write_figures, write_report
    from service.experiment.runner import StreamSpec
    from service.sim_node import SMALL_CAMERA, SMALL_LIDAR
    from workers.sim.scene import load_scene

    camera = lidar = None
    if args.small_sensors:
        camera, lidar = SMALL_CAMERA, SMALL_LIDAR
    stream = StreamSpec(
        scene=scene, sensor_seed=args.sensor_seed, camera=camera, lidar=lidar,
        duration_s=args.duration, vlm_latency_s=args.vlm_latency,
        decisions="decisions" in names,
    )  # fmt: skip
    workers = args.workers or max(1, min(2, os.cpu_count() or 1))
    out.mkdir(parents=True, exist_ok=True)
    specs = plan_runs(names, args.trials)
    keep = {"paper@1", "paper-no-continuity@1", "paper-slowed@1", "improved@1"}
    keep &= {s.key for s in specs}
    if "decisions" in names:
        # The decisions' worst-case figures replan on every run's map (a few kB each).
        rows = {r.variant for r in EXPERIMENTS["decisions"].rows}
        keep |= {s.key for s in specs if s.variant.name in rows}
    t0 = time.perf_counter()
    from service.cli.progress import Progress
    from service.runtime.children import Terminated, raise_on_sigterm

    try:
        # SIGTERM unwinds as Ctrl-C does: the pool's workers are ended, not left running.
        # The bar (a terminal only) counts finished runs; log lines go above it.
        with (
            raise_on_sigterm(),
            Progress(total=len(specs), desc=f"experiment {out.name}", unit="run") as bar,
        ):
            results, timing = run_plan(
                stream, specs, out, workers=workers, resume=args.resume, keep_maps=keep,
                log=lambda m: bar.write(f"travmap experiment: {m}"), on_runs=bar.advance,
            )  # fmt: skip
    except Terminated:
        print("travmap experiment: stopped (SIGTERM); finished runs are kept (--resume)",
              file=sys.stderr)  # fmt: skip
        return 143, {}
    except Exception as exc:  # a failed run: say which and why, exit 1
        print(f"travmap experiment: a run failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1, {}
    aggs = {n: aggregate(n, trials_of(n, args.trials), results) for n in names}
    figures = write_figures(
        out, aggs, {k: map_file(out, k) for k in keep}, resolution=load_scene(scene).resolution
    )
    command = "travmap " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else ""
    columns: dict[str, Sequence[str]] = {n: EXPERIMENTS[n].columns for n in names}
    timing["total_wall_s"] = round(time.perf_counter() - t0, 1)
    report = write_report(
        out, aggs, columns, command=command, timing=timing, stream=stream.fingerprint(),
        figures=figures,
    )  # fmt: skip
    doc = {
        "command": command,
        "stream": stream.fingerprint(),
        "experiments": aggs,
        "timing": timing,
        "runs": [{k: v for k, v in results[s.key].items() if k != "stream"} for s in specs],
    }
    (out / "results.json").write_text(json.dumps(doc, indent=1) + "\n")
    for n in names:
        print(f"\n{aggs[n]['title']} ({aggs[n]['trials']} trials)")
        print(table_md(aggs[n], columns[n]))
    print(f"\ntravmap experiment: {report}, results.json and {len(figures)} figures in {out}/ "
          f"({timing['total_wall_s']:.0f} s)")  # fmt: skip
    if args.json and not args.generated:
        per = {n: {r["variant"]: _compact(r) for r in aggs[n]["rows"]} for n in names}
        print(json.dumps(per[names[0]] if len(names) == 1 else per))
    return 0, aggs
