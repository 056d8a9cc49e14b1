"""``travmap experiment learning``: friction learnt from wheel slip, with and without.

Each trial plays one sensor stream — a scene whose trajectory has
``traction`` on (default: the shipped ``slip-ramps``, three ramps each
climbed and descended twice, the robot driven under the traction limit) —
into two orchestrators on the virtual clock (:mod:`service.experiment.runner`),
the simulated VLM under the biased preset (``--vlm-bias``, default
``preset``) in both:

* **no learning**: ``learning.enabled = false``, the VLM's mu as it is;
* **learning**: the robot's wheel odometry, command and pose
  (``sensors/odom``, ``sensors/cmd_vel``, ``tf``) teach the friction cache.

Per run it reports the RMSE against the physical truth (all cells, ramps),
the mu MAE per material before (the VLM's answer) and after learning (the
mu the map uses; :mod:`service.learning_score`), false-safe cells on the
driven ramp materials (physically lethal cells the map calls drivable) and
the decision metrics (workers/decisions.py).

**The fleet.** Two robots, A and B, share one drive's wheel evidence: A's
wheels report odometry for the first half of the drive, B's for the second
(:attr:`RunSpec.odom_s`), so no window is counted twice, and each sees the
whole stream's cameras and LiDAR. With ``learning.fleet`` their reports cross
between their buses as a router would carry them (:meth:`MemoryBus.bridge`).
``robot B alone`` is B without the fleet: what B learns from its own wheels.
On ``slip-ramps`` A drives snow twice and OSB once, B OSB once and rubber
twice, so B alone never learns snow and the fleet's B does, from A.

The figure ``mu_vs_time.png`` draws, for trial 1 of the learning run, the
mu the map uses for each material against simulated time, with the truth
and the VLM's answer as dashed lines.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from service.experiment.runner import RunSpec, StreamSpec, Variant, run_group
from service.learning_score import mu_by_material
from service.pipelines.orchestrator import Orchestrator
from workers.sim.ground_truth import ground_truth
from workers.sim.scene import Scene, load_scene
from workers.sim.simulator import Simulator

__all__ = ["LEARNING_SCENE", "VARIANTS", "learning_scene_path", "run_learning"]

LEARNING_SCENE = "slip-ramps.json"
"""The packaged scene (``workers/sim/scenes/``) the experiment runs by default."""

VARIANTS = (
    Variant(name="no-learning", mode="improved", continuity="canonical", learning=False),
    Variant(name="learning", mode="improved", continuity="canonical", learning=True),
    Variant(name="robot-b-alone", mode="improved", continuity="canonical", learning=True),
    Variant(name="fleet-robot-a", mode="improved", continuity="canonical", learning=True),
    Variant(name="fleet-robot-b", mode="improved", continuity="canonical", learning=True),
)
LETHAL = 100.0


def trial_specs(seed: int, split_s: float) -> list[RunSpec]:
    """One trial's runs: no learning, learning, and the fleet of A and B split at ``split_s``."""
    first, second = (0.0, split_s), (split_s, math.inf)
    v = {x.name: x for x in VARIANTS}
    return [
        RunSpec(variant=v["no-learning"], seed=seed),
        RunSpec(variant=v["learning"], seed=seed),
        RunSpec(variant=v["robot-b-alone"], seed=seed, robot="b", odom_s=second),
        RunSpec(variant=v["fleet-robot-a"], seed=seed, robot="a", fleet="ab", odom_s=first),
        RunSpec(variant=v["fleet-robot-b"], seed=seed, robot="b", fleet="ab", odom_s=second),
    ]


def learning_scene_path() -> str:
    import importlib.resources

    return str(importlib.resources.files("workers.sim.scenes").joinpath(LEARNING_SCENE))


def _cache_mu(orch: Orchestrator) -> dict[str, tuple[float, float]]:
    """``{fleet name: (VLM's mu, used mu)}`` of one orchestrator's friction cache."""
    cache = orch.cache
    return {cache.fleet_name(m): (cache.prior_of(m)[0], cache.mu_of(m)) for m in cache.materials}


def _driven(scene: Scene, sim: Simulator) -> set[int]:
    """Ramp material ids the robot's wheels touched (its traction drive, else all ramps')."""
    d = sim.trajectory.drive
    ramp_ids = set(scene.ramp_material_ids)
    if d is None:
        return ramp_ids
    return {int(m) for m in np.unique(d.material)} & ramp_ids


def _false_safe(layers: dict[str, npt.NDArray[np.float64]], mask: npt.NDArray[np.bool_]) -> int:
    """Cells in ``mask`` lethal in the physical truth that the map calls drivable."""
    est, gt = layers["est"], layers["gt_physical"]
    known = np.isfinite(est) & (est >= 0)
    return int(np.count_nonzero(mask & known & (gt >= LETHAL) & (est < LETHAL)))


def run_learning(
    stream: StreamSpec,
    trials: int,
    out: Path,
    *,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run the experiment; writes ``results.json``, ``report.md``, ``mu_vs_time.png`` to ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    scene = load_scene(stream.scene)
    if not scene.trajectory.traction:
        msg = f"scene {scene.name!r}: its trajectory has no 'traction': true, so nothing slips"
        raise ValueError(msg)
    gt = ground_truth(scene)
    sim = Simulator(scene, camera_rate_hz=None, lidar_rate_hz=None)  # the drive, no sensors
    driven = _driven(scene, sim)
    # The fleet's split: half the drive each (slip-ramps: 108 of 215 s).
    split_s = 0.5 * sim.duration_s
    if stream.duration_s is not None:
        split_s = min(split_s, 0.5 * stream.duration_s)
    mask = np.isin(gt.material, list(driven)) & (gt.ramp >= 0)
    # The same cells less those the truth makes lethal by a step (a wedge's side
    # wall, its crest): what friction decides, where learning can make a difference.
    mask_friction = mask & ~gt.step
    names = scene.material_names
    rows: list[dict[str, Any]] = []
    timeline: dict[str, list[tuple[float, float]]] = {}
    for k in range(1, trials + 1):
        specs = trial_specs(k, split_s)
        finals: dict[str, dict[str, tuple[float, float]]] = {}

        def observe(
            spec: RunSpec, orch: Orchestrator, *_: Any, finals: dict[str, Any] = finals
        ) -> None:
            finals[spec.key] = _cache_mu(orch)

        def sample(t: float, spec: RunSpec, orch: Orchestrator, k: int = k) -> None:
            if k == 1 and spec.variant.name == "learning":
                for name, (_, used) in _cache_mu(orch).items():
                    timeline.setdefault(name, []).append((t, used))

        if log is not None:
            log(f"trial {k}/{trials}: {', '.join(s.key for s in specs)}")
        results = run_group(stream, specs, keep_layers=True, observe=observe, sample=sample)
        for spec, res in zip(specs, results, strict=True):
            layers = res.pop("layers")
            mu = mu_by_material(scene, finals[spec.key])
            res.pop("decisions", None)
            row = {
                "variant": spec.variant.name,
                "seed": k,
                "rmse_physical": res.get("rmse_physical"),
                "rmse_ramps_physical": res.get("rmse_ramps_physical"),
                # Without learning the map uses the VLM's answer: "after" is "before".
                "mu_mae": mu["mu_mae_after"],
                "mu_mae_vlm": mu["mu_mae_before"],
                "mu_by_material": mu["materials"],
                "false_safe_driven": _false_safe(layers, mask),
                "false_safe_driven_no_step": _false_safe(layers, mask_friction),
                "driven_cells": int(mask.sum()),
                "dec_safe": res.get("dec_safe"),
                "dec_found": res.get("dec_found"),
                "dec_false_safe": res.get("dec_false_safe"),
            }
            rows.append(row)
    agg = _aggregate(rows, [names[m] for m in sorted(driven)])
    doc = {
        "scene": scene.name,
        "vlm_bias": stream.vlm_bias,
        "trials": trials,
        "driven_materials": [names[m] for m in sorted(driven)],
        "fleet_split_s": round(split_s, 2),
        "rows": agg,
        "runs": rows,
        "timeline": {n: [[round(t, 2), round(v, 4)] for t, v in s] for n, s in timeline.items()},
    }
    (out / "results.json").write_text(json.dumps(doc, indent=1) + "\n")
    truth = dict(zip(names, scene.frictions, strict=True))
    vlm = {m: v["before"] for m, v in rows[0]["mu_by_material"].items()} if rows else {}
    fig = mu_time_figure(timeline, scene, truth, vlm)
    from service import render

    render.write_png(out / "mu_vs_time.png", fig)
    (out / "report.md").write_text(report_md(doc) + "\n")
    return doc


def _mean(xs: list[Any]) -> float | None:
    v = [float(x) for x in xs if x is not None and math.isfinite(float(x))]
    return round(sum(v) / len(v), 4) if v else None


def _aggregate(rows: list[dict[str, Any]], driven: list[str]) -> list[dict[str, Any]]:
    out = []
    for v in VARIANTS:
        rs = [r for r in rows if r["variant"] == v.name]
        a: dict[str, Any] = {"variant": v.name, "n": len(rs)}
        for key in ("rmse_physical", "rmse_ramps_physical", "mu_mae", "mu_mae_vlm",
                    "false_safe_driven", "false_safe_driven_no_step", "dec_safe", "dec_found",
                    "dec_false_safe"):  # fmt: skip
            a[key] = _mean([r[key] for r in rs])
        for m in driven:
            a[f"mae[{m}]"] = _mean([r["mu_by_material"].get(m, {}).get("err_after") for r in rs])
        out.append(a)
    return out


def report_md(doc: dict[str, Any]) -> str:
    """The learning table (mean over the trials) as Markdown."""
    driven = doc["driven_materials"]

    def f(x: Any, nd: int = 3) -> str:
        return "-" if x is None else f"{x:.{nd}f}"

    head = ["version", "RMSE phys", "RMSE ramps phys", "mu MAE", *(f"MAE {m}" for m in driven),
            "false-safe driven cells", "of them not steps", "safe %", "found %"]  # fmt: skip
    lines = [
        f"## Friction from wheel slip: {doc['scene']}, VLM bias {doc['vlm_bias']!r}, "
        f"{doc['trials']} trial(s)",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for r in doc["rows"]:
        cells = [
            r["variant"], f(r["rmse_physical"], 2), f(r["rmse_ramps_physical"], 2),
            f(r["mu_mae"]), *(f(r[f"mae[{m}]"]) for m in driven),
            f(r["false_safe_driven"], 1), f(r.get("false_safe_driven_no_step"), 1),
            f(r["dec_safe"], 1), f(r["dec_found"], 1),
        ]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "mu MAE: over the materials the service named, the mu the map uses against the "
        "scene's truth (without learning: the VLM's answer). False-safe driven cells: cells "
        "of the ramp materials the robot drove on, lethal in the physical truth, that the "
        "map calls drivable; of them not steps: less the cells the truth makes lethal by a "
        "step (a ramp's side wall or crest, which friction does not decide). "
        f"The fleet: robots A and B split the drive's wheel odometry at "
        f"t = {doc.get('fleet_split_s', 0):.0f} s (A the first half, B the second) and "
        "share their evidence; robot B alone learns from its own half only. Each robot "
        "maps the whole stream.",
    ]
    return "\n".join(lines)


_COLOURS = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14),
            (140, 86, 75), (23, 190, 207)]  # fmt: skip


def mu_time_figure(
    timeline: dict[str, list[tuple[float, float]]],
    scene: Scene,
    truth: dict[str, float],
    vlm: dict[str, float],
    *,
    width: int = 720,
    height: int = 400,
) -> npt.NDArray[np.uint8]:
    """mu used against simulated time per material (solid), truth (dashed); RGB image."""
    import cv2

    from service.learning_score import canonical_name

    img = np.full((height, width, 3), 255, dtype=np.uint8)
    left, right, top, bottom = 56, 175, 34, 46
    ink = (30, 30, 30)
    t_max = max((t for s in timeline.values() for t, _ in s), default=1.0) or 1.0
    mu_max = 1.0

    def px(t: float, mu: float) -> tuple[int, int]:
        x = left + (width - left - right) * t / t_max
        y = top + (height - top - bottom) * (1.0 - min(max(mu, 0.0), mu_max) / mu_max)
        return int(round(x)), int(round(y))

    def text(s: str, xy: tuple[int, int], scale: float = 0.42, c: Any = ink) -> None:
        cv2.putText(img, s, xy, cv2.FONT_HERSHEY_SIMPLEX, scale, c, 1, cv2.LINE_AA)

    text(f"mu used against time, {scene.name} (learning, trial 1)", (left, 20), 0.5)
    cv2.line(img, px(0, 0), px(0, mu_max), ink, 1)
    cv2.line(img, px(0, 0), px(t_max, 0), ink, 1)
    for k in range(6):
        mu = k * 0.2
        cv2.line(img, (left - 4, px(0, mu)[1]), (left, px(0, mu)[1]), ink, 1)
        text(f"{mu:.1f}", (left - 34, px(0, mu)[1] + 4), 0.38)
    step = 50.0 if t_max > 150 else 20.0
    for k in range(int(t_max // step) + 1):
        x, y = px(k * step, 0)
        cv2.line(img, (x, y), (x, y + 4), ink, 1)
        text(f"{k * step:g}", (x - 8, y + 18), 0.38)
    text("simulated time, s", (width // 2 - 60, height - 8), 0.42)
    # Each scene material the service named: its line, the truth dashed.
    legend_y = top + 10
    for n, (name, series) in enumerate(sorted(timeline.items())):
        c = _COLOURS[n % len(_COLOURS)]
        words = {m.name: {canonical_name(w) for w in (m.name, *m.aliases)} for m in scene.materials}
        mat = next((m for m, ws in words.items() if name in ws), None)
        pts = np.array([px(t, v) for t, v in series], dtype=np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [pts], False, c, 2, cv2.LINE_AA)
        if mat is not None:
            y = px(0, truth[mat])[1]
            for x in range(left, width - right, 12):
                cv2.line(img, (x, y), (min(x + 6, width - right), y), c, 1)
        label = name if mat is None else f"{name} (true {truth[mat]:.2f})"
        cv2.line(img, (width - right + 8, legend_y - 4), (width - right + 24, legend_y - 4), c, 2)
        text(label[:22], (width - right + 28, legend_y), 0.36)
        legend_y += 16
    text("dashed: truth", (width - right + 8, legend_y + 6), 0.36)
    del vlm  # the VLM's answer is the line's start (learning moves it from there)
    return img
