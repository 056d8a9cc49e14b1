"""The headline numbers in ``make test``: the paper arena on the virtual clock, both modes.

The full run (``travmap experiment modes``: 99 s of path, the D455- and
OS1-128-like sensors) costs minutes, so it stays behind ``slow``
(tests/integration/test_paper_arena.py). This is its cheapest honest twin,
~12 CPU-seconds: the same nine ramps and path, driven 4x faster (2 m/s,
turns at 240 deg/s: 24.75 s), with the VLM's 3-6 s and the segmenter's
0.15 s divided by 4 too, so each answer arrives after the same stretch of
path as in the paper's setup; small sensors (212x120 camera, 32x256 LiDAR)
at their usual 10 Hz, which is 4x fewer scans and frames per metre.

The virtual clock makes a run deterministic (same seeds, same numbers on
any CPU load). Measured (seed 1): paper mode RMSE 21.13 against the paper's
truth (15.55 against the physical one), coverage 100 %, 22 frames
segmented. Improved mode, which makes a step the robot cannot drive over
lethal (``trav.step_lethal_m``, the least-slope rule of docs/DESIGN.md): RMSE
8.83 against the physical truth (our goal; 9.16 with the own-slope rule,
13.53 before any step rule), 18.45 against the paper's (which calls the
ramps' faces free ground), 22.43 with its assumed-mu cells; coverage 100 %
(95.68 % without assumed-mu cells and 239 frames before the least-slope rule;
not re-read since, the bounds held). Perfect perception (the true
mu, the same pipeline): 6.77 physical.

Decisions (200 seeded pairs, 0.3 m footprint, against the physical truth):
improved found 100 %, safe 95.5 % (91.5 % with the own-slope rule, 70.5 %
before any), false-safe cells 15.5 % (21.7 %, 65.7 %), false-lethal 0.18 %;
paper mode safe 93.0 %, found 93.0 %, false-lethal 2.35 %. The bounds sit just outside these, so a
regression fails.
"""

from __future__ import annotations

import json
import time
from typing import Any

import pytest

from service.experiment.plan import VARIANTS
from service.experiment.runner import RunSpec, StreamSpec, run_group
from workers.sim.scene import paper_arena
from workers.sim.sensors import CameraConfig, LidarConfig

# One xdist worker runs the whole module: its module fixtures (the three runs)
# are built once, not once per worker that gets one of its tests.
pytestmark = pytest.mark.xdist_group("test_experiment_headline")

SPEEDUP = 4.0
SMALL_CAMERA = CameraConfig(width=212, height=120, fx=107.0, fy=107.0, pitch_deg=25.0)
SMALL_LIDAR = LidarConfig(beams=32, columns=256)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, Any]]:
    scene = paper_arena().to_dict()
    scene["trajectory"]["speed"] *= SPEEDUP
    scene["trajectory"]["turn_rate_deg_s"] *= SPEEDUP
    path = tmp_path_factory.mktemp("arena") / "arena-4x.json"
    path.write_text(json.dumps(scene))
    stream = StreamSpec(
        scene=str(path), camera=SMALL_CAMERA, lidar=SMALL_LIDAR,
        vlm_latency_s=(3.0 / SPEEDUP, 6.0 / SPEEDUP), seg_latency_s=0.15 / SPEEDUP,
        decisions=True,
    )  # fmt: skip
    t0 = time.process_time()
    results = run_group(
        stream,
        [RunSpec(variant=VARIANTS[m], seed=1) for m in ("paper", "improved", "perfect")],
    )
    print(f"headline runs: {time.process_time() - t0:.1f} CPU-s")  # shown with -rP
    for r in results:
        print(
            r["variant"],
            {k: v for k, v in r.items() if k.startswith(("rmse", "dec_")) and k != "rmse_defs"},
        )
    return {r["variant"]: r for r in results}


def test_paper_mode_headline(runs: dict[str, dict[str, Any]]) -> None:
    p = runs["paper"]
    assert p["sim_s"] == pytest.approx(99.0 / SPEEDUP, abs=0.01)
    # Against the paper's truth, like the paper's tables (measured 21.13; the paper 21-27).
    assert 20.0 <= p["rmse"] <= 22.5, p
    assert p["rmse_with_assumed"] == p["rmse"]  # paper mode assumes no mu
    assert p["rmse_physical"] <= 16.5, p  # measured 15.55
    assert p["coverage_pct"] >= 99.5, p
    # One image per VLM answer: ~22 along the path.
    assert 15 <= p["frames_segmented"] <= 30, p


def test_improved_mode_headline(runs: dict[str, dict[str, Any]]) -> None:
    m, p = runs["improved"], runs["paper"]
    assert m["rmse_physical"] <= 9.5, m  # measured 8.83 (13.53 without the step rule)
    # Against the physical truth (our goal): measured 1.70x lower than paper mode.
    assert m["rmse_physical"] * 1.5 <= p["rmse_physical"], (m["rmse_physical"], p)
    assert m["rmse"] <= 19.0, m  # paper's truth: measured 18.45 (its faces are "free")
    assert m["rmse_with_assumed"] <= 23.0, m  # measured 22.43
    assert m["coverage_pct"] >= 99.5, m
    assert m["coverage_without_assumed_pct"] >= 94.0, m  # measured 95.68
    assert m["frames_segmented"] >= 200, m  # at the segmenter's rate, not the VLM's


def test_decisions_headline(runs: dict[str, dict[str, Any]]) -> None:
    m, p, best = runs["improved"], runs["paper"], runs["perfect"]
    assert m["dec_found"] >= 99.0, m  # measured 100
    # measured 95.5 (91.5 with the own-slope step rule, 70.5 without a step rule)
    assert m["dec_safe"] >= 94.0, m
    assert m["dec_false_safe"] <= 17.5, m  # measured 15.5 (21.7, 65.7)
    # Of them, outside every map-lethal cell's footprint (where a path may go): 4.6 %;
    # paper mode 13.7 %.
    assert m["dec_false_safe_exposed"] <= 5.5, m
    assert m["dec_false_safe_exposed"] < p["dec_false_safe_exposed"], (m, p)
    assert m["dec_false_lethal"] <= 0.5, m  # measured 0.18
    assert m["dec_excess_median"] <= 1.0, m  # measured 0
    assert p["dec_found"] < m["dec_found"], (p["dec_found"], m["dec_found"])  # 93 vs 100
    # Perfect perception: the same pipeline given the true mu.
    assert best["rmse_physical"] <= 7.5, best  # measured 6.77
    assert best["rmse_physical"] < m["rmse_physical"]
