"""The paper's experiments (Tables III, IV, V) and paper-vs-improved, as run plans.

Every experiment compares variants over trials; trial ``k`` (1-based) uses
perception seed ``k`` in every experiment, so one run (``paper@1``) serves
each table that needs it and ``all`` runs it once.

Runs are grouped by rate (runs sharing a rate share one rendered stream and
one virtual timeline) and the groups are spread over worker processes.
Each finished run is written to ``DIR/runs/<key>.json`` at once, so
``--resume`` skips it.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import sys
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from service.experiment.runner import RunSpec, StreamSpec, Variant, run_group
from service.runtime.children import die_with_parent, terminate_pool

__all__ = [
    "EXPERIMENTS",
    "VARIANTS",
    "Experiment",
    "Row",
    "aggregate",
    "plan_runs",
    "run_plan",
]

VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant(name="paper", mode="paper", continuity="paper"),
        Variant(name="paper-no-continuity", mode="paper", continuity="off"),
        Variant(
            name="paper-no-interpolation", mode="paper", continuity="paper", interpolation=False
        ),
        Variant(name="paper-slowed", mode="paper", continuity="paper", rate=0.17),
        Variant(name="improved", mode="improved", continuity="canonical"),
        Variant(
            name="improved-no-assumed", mode="improved", continuity="canonical", assume_mu=False
        ),
        # Perfect perception: the VLM names the true friction, no noise; the same pipeline.
        Variant(name="perfect", mode="improved", continuity="canonical", mu_noise=0.0),
    )
}
"""The pipelines compared. ``paper*`` run the paper's method throughout (``--mode
paper``: VLM then segmentation per image, shared-word continuity)."""


@dataclass(frozen=True, slots=True)
class Row:
    """One row of a table: our variant beside the paper's published numbers.

    paper: ``{"rmse": (mean, sigma), "coverage": (mean, sigma)}`` (what the
    paper reports; empty for rows the paper has not).
    """

    label: str
    variant: str
    paper: dict[str, tuple[float, float]]


@dataclass(frozen=True, slots=True)
class Experiment:
    name: str
    title: str
    default_trials: int
    rows: tuple[Row, ...]
    columns: tuple[str, ...]
    """Metrics shown: ``rmse``, ``coverage``, ``slope_mae_deg``, ``frames_segmented``,
    ``vlm_requests``."""
    note: str


EXPERIMENTS: dict[str, Experiment] = {
    e.name: e
    for e in (
        Experiment(
            "continuity",
            "Table III: friction continuity on vs off (paper mode)",
            7,
            (
                Row("With friction continuity", "paper", {"rmse": (25.91, 2.33)}),
                Row("Without friction continuity", "paper-no-continuity", {"rmse": (24.87, 2.44)}),
            ),
            ("rmse", "coverage"),
            "The paper: 7 runs. Continuity reuses the first mu of a material named with a "
            "shared word (III-F).",
        ),
        Experiment(
            "interpolation",
            "Table IV: interpolation of unknown cells on vs off (paper mode)",
            9,
            (
                Row(
                    "Interpolated cells",
                    "paper",
                    {"rmse": (21.96, 3.34), "coverage": (76.69, 3.29)},
                ),
                Row(
                    "Non-interpolated cells",
                    "paper-no-interpolation",
                    {"rmse": (21.27, 3.4), "coverage": (63.18, 19.34)},
                ),
            ),
            ("rmse", "coverage"),
            "The paper: 9 runs on one ROS bag. Coverage over the ramp cells.",
        ),
        Experiment(
            "realtime",
            "Table V: real time vs slowed 6x (rate 0.17), coverage over the ramps",
            4,
            (
                Row(
                    "Real-time execution",
                    "paper",
                    {"rmse": (26.58, 2.15), "coverage": (79.88, 24.4)},
                ),
                Row(
                    "Slowed execution (rate 0.17)",
                    "paper-slowed",
                    {"rmse": (27.26, 2.65), "coverage": (97.38, 2.74)},
                ),
                Row("Improved mode, real time (beyond the paper)", "improved", {}),
                Row("Improved, no assumed mu (interpolation fills)", "improved-no-assumed", {}),
            ),
            ("rmse", "coverage", "coverage_without_assumed", "frames_segmented"),
            "The paper: 4 runs each, interpolation and continuity on. Rate 0.17 makes the "
            "VLM's 3-6 s six times shorter relative to the sensor stream.",
        ),
        Experiment(
            "modes",
            "Paper mode vs improved mode on the same streams and seeds (rate 1.0)",
            4,
            (Row("paper", "paper", {}), Row("improved", "improved", {})),
            (
                "rmse",
                "rmse_with_assumed",
                "coverage",
                "coverage_without_assumed",
                "slope_mae_deg",
                "frames_segmented",
                "vlm_requests",
            ),
            "Same sensor stream, same perception seeds; only the pipeline differs.",
        ),
        Experiment(
            "decisions",
            "Decisions: plan on the map, judge the paths on the physical truth",
            3,
            (
                Row("paper", "paper", {}),
                Row("improved", "improved", {}),
                Row("perfect perception (true mu, same pipeline)", "perfect", {}),
            ),
            (
                "rmse_physical",
                "dec_found",
                "dec_safe",
                "dec_excess_median",
                "dec_false_safe",
                "dec_false_safe_exposed",
                "dec_false_lethal",
            ),
            "200 seeded start/goal pairs per run, both ends free in the physical truth, "
            "0.3 m footprint (workers/decisions.py): found = the map has a path where the "
            "truth has one, safe = the planned path enters no truth-lethal cell, excess = its "
            "true cost over the optimal's - 1 (median), false-safe = truth-lethal cells below "
            "lethal on the map over the truth-lethal cells (exposed: those not under the "
            "footprint of a map-lethal cell, where a planned path may go), false-lethal = "
            "truth-free cells lethal on the map over the truth-free cells; all in %.",
        ),
    )
}


def plan_runs(names: list[str], trials: int | None) -> list[RunSpec]:
    """The distinct runs the experiments need (shared runs once), in a stable order."""
    seen: dict[str, RunSpec] = {}
    for name in names:
        exp = EXPERIMENTS[name]
        n = exp.default_trials if trials is None else trials
        for row in exp.rows:
            for k in range(1, n + 1):
                spec = RunSpec(variant=VARIANTS[row.variant], seed=k)
                seen.setdefault(spec.key, spec)
    return list(seen.values())


def trials_of(name: str, trials: int | None) -> int:
    return EXPERIMENTS[name].default_trials if trials is None else trials


# --- running ------------------------------------------------------------------------


def _job(
    stream: StreamSpec, specs: list[RunSpec], label: str, keep: list[str]
) -> list[dict[str, Any]]:
    """One worker process's share: one rendered stream, several runs."""
    t0 = time.perf_counter()

    def progress(t: float, end: float) -> None:
        sys.stderr.write(
            f"travmap experiment: [{label}] {t:5.1f}/{end:.1f} s simulated, "
            f"{time.perf_counter() - t0:5.1f} s wall\n"
        )
        sys.stderr.flush()

    results = run_group(stream, specs, progress=progress, keep_layers=True)
    for r in results:
        layers = r.pop("layers")
        if r["key"] not in keep:
            continue
        r["_layers"] = {k: v.astype(np.float32) for k, v in layers.items()}
    return results


RENDER_COST = 2.0
"""Rendering the stream once, in runs' worth of CPU (measured: ~45 s against ~20 s a run
on the paper arena)."""


def _makespan(jobs: list[list[RunSpec]], workers: int) -> float:
    """Longest worker's load when jobs go, largest first, to the least loaded worker."""
    loads = [0.0] * max(1, workers)
    for job in sorted(jobs, key=len, reverse=True):
        k = loads.index(min(loads))
        loads[k] += RENDER_COST + len(job)
    return max(loads)


def _jobs(specs: list[RunSpec], workers: int) -> list[list[RunSpec]]:
    """Groups by rate (one rendered stream each), then halve the largest group while
    that shortens the estimated wall time on ``workers`` processes."""
    by_rate: dict[float, list[RunSpec]] = {}
    for s in specs:
        by_rate.setdefault(s.variant.rate, []).append(s)
    jobs = sorted(by_rate.values(), key=len, reverse=True)
    while len(jobs[0]) > 1:
        half = math.ceil(len(jobs[0]) / 2)
        split = sorted([jobs[0][:half], jobs[0][half:], *jobs[1:]], key=len, reverse=True)
        if _makespan(split, workers) >= _makespan(jobs, workers):
            break
        jobs = split
    return jobs


def run_file(out: Path, key: str) -> Path:
    return out / "runs" / f"{key.replace('@', '-seed')}.json"


def map_file(out: Path, key: str) -> Path:
    return out / "maps" / f"{key.replace('@', '-seed')}.npz"


def load_finished(out: Path, stream: StreamSpec, specs: list[RunSpec]) -> dict[str, dict[str, Any]]:
    """Runs already in ``out/runs`` made from the same stream (for ``--resume``)."""
    done: dict[str, dict[str, Any]] = {}
    fp = stream.fingerprint()
    for s in specs:
        p = run_file(out, s.key)
        try:
            r = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if r.get("stream") == fp and r.get("key") == s.key:
            done[s.key] = r
    return done


def _save(out: Path, stream: StreamSpec, r: dict[str, Any]) -> None:
    layers = r.pop("_layers", None)
    if layers is not None:
        p = map_file(out, r["key"])
        p.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(p, **layers)
    r["stream"] = stream.fingerprint()
    p = run_file(out, r["key"])
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(".tmp")
    tmp.write_text(json.dumps(r, indent=1) + "\n")
    tmp.replace(p)


def run_plan(
    stream: StreamSpec,
    specs: list[RunSpec],
    out: Path,
    *,
    workers: int = 2,
    resume: bool = False,
    keep_maps: set[str] | None = None,
    log: Callable[[str], None] | None = None,
    on_runs: Callable[[int], None] | None = None,
) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """Run what is not finished; returns ``({key: result}, timing)``.

    keep_maps: run keys whose final layers are saved to ``out/maps`` (figures).
    on_runs(n): n more of the ``len(specs)`` runs are finished (reused ones at the
    start, then each job's as it ends): ``travmap experiment``'s progress bar.
    """
    say = log or (lambda m: None)
    done = load_finished(out, stream, specs) if resume else {}
    todo = [s for s in specs if s.key not in done]
    if done:
        say(f"resuming: {len(done)} of {len(specs)} runs already finished in {out}/runs")
        if on_runs is not None:
            on_runs(len(done))
    keep = sorted(keep_maps or set())
    t0 = time.perf_counter()
    jobs = _jobs(todo, workers) if todo else []
    timing: dict[str, Any] = {"runs_total": len(specs), "runs_reused": len(done), "jobs": []}
    if jobs:
        say(
            f"{len(todo)} runs in {len(jobs)} jobs on {min(workers, len(jobs))} worker processes "
            "(each job renders the sensor stream once)"
        )
        ctx = multiprocessing.get_context("spawn")
        # Each worker ends with this process (prctl); a failed run, Ctrl-C or SIGTERM
        # ends the other runs now instead of waiting minutes for them (service.runtime.children).
        with ProcessPoolExecutor(
            max_workers=min(workers, len(jobs)), mp_context=ctx, initializer=die_with_parent
        ) as pool:
            try:
                pending: dict[Future[list[dict[str, Any]]], tuple[str, float]] = {}
                for k, job in enumerate(jobs):
                    label = f"job {k + 1}/{len(jobs)} rate {job[0].variant.rate:g}, {len(job)} runs"
                    pending[pool.submit(_job, stream, job, label, keep)] = (
                        label,
                        time.perf_counter(),
                    )
                while pending:
                    finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        label, _started = pending.pop(fut)
                        results = fut.result()
                        for r in results:
                            _save(out, stream, r)
                            done[r["key"]] = r
                        wall = results[0]["group_wall_s"] if results else 0.0
                        timing["jobs"].append({"job": label, "runs": len(results), "wall_s": wall})
                        say(f"{label}: done ({wall:.0f} s)")
                        if on_runs is not None:
                            on_runs(len(results))
            except BaseException:
                terminate_pool(pool)
                raise
    timing["wall_s"] = round(time.perf_counter() - t0, 1)
    timing["workers"] = workers
    return done, timing


# --- aggregation --------------------------------------------------------------------

_METRIC_FIELD = {
    "rmse": "rmse",
    "coverage": "coverage_pct",
    "slope_mae_deg": "slope_mae_deg",
    "frames_segmented": "frames_segmented",
    "vlm_requests": "vlm_requests",
    "mu_mae": "mu_mae",
    "coverage_measured": "coverage_measured_pct",
    "coverage_without_assumed": "coverage_without_assumed_pct",
    "rmse_with_assumed": "rmse_with_assumed",
    "rmse_ramps": "rmse_ramps",
    "rmse_physical": "rmse_physical",
    "rmse_ramps_physical": "rmse_ramps_physical",
    "rmse_with_assumed_physical": "rmse_with_assumed_physical",
    "ring_share": "ring_sq_error_share",
    "ring_share_physical": "ring_sq_error_share_physical",
    "dec_found": "dec_found",
    "dec_safe": "dec_safe",
    "dec_excess_median": "dec_excess_median",
    "dec_false_safe": "dec_false_safe",
    "dec_false_lethal": "dec_false_lethal",
    "dec_false_safe_exposed": "dec_false_safe_exposed",
}


def _stats(values: list[Any]) -> tuple[float | None, float | None]:
    v = np.array([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return None, None
    std = float(v.std(ddof=1)) if v.size > 1 else 0.0
    return round(float(v.mean()), 3), round(std, 3)


def aggregate(name: str, trials: int, results: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Mean and sample sigma of each metric per row of experiment ``name``."""
    exp = EXPERIMENTS[name]
    rows: list[dict[str, Any]] = []
    for row in exp.rows:
        runs = [results[f"{row.variant}@{k}"] for k in range(1, trials + 1)]
        entry: dict[str, Any] = {"label": row.label, "variant": row.variant, "n": len(runs)}
        for metric, fieldname in _METRIC_FIELD.items():
            mean, std = _stats([r.get(fieldname) for r in runs])
            entry[f"{metric}_mean"], entry[f"{metric}_std"] = mean, std
        # The names for modes: slope MAE and VLM requests as means.
        entry["slope_mae_deg"] = entry["slope_mae_deg_mean"]
        entry["vlm_requests"] = entry["vlm_requests_mean"]
        entry["paper"] = {k: {"mean": m, "std": s} for k, (m, s) in row.paper.items()}
        entry["seeds"] = [r["seed"] for r in runs]
        rows.append(entry)
    return {"name": name, "title": exp.title, "trials": trials, "rows": rows, "note": exp.note}
