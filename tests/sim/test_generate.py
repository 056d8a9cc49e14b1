"""`travmap sim generate`: random scenes nobody tuned to, valid and as described."""

from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np

from workers.sim.generate import MATERIALS, SLIPPERY, _grown, generate_scene, generate_scene_dict
from workers.sim.ground_truth import physical_truth
from workers.sim.scene import Ramp, _overlap, load_scene

SEEDS = range(20)


def _dist_to_ramp(p: np.ndarray, r: Ramp) -> float:
    """Distance (m) from point p to the ramp's footprint (0 inside)."""
    c, s = math.cos(r.yaw), math.sin(r.yaw)
    d = p - np.asarray(r.center)
    local = np.array([d[0] * c + d[1] * s, -d[0] * s + d[1] * c])
    ex = max(abs(local[0]) - r.length / 2, 0.0)
    ey = max(abs(local[1]) - r.width / 2, 0.0)
    return math.hypot(ex, ey)


def _path_points(wps: tuple[tuple[float, float], ...], step: float = 0.1) -> np.ndarray:
    pts = []
    for a, b in itertools.pairwise(wps):
        n = max(2, int(math.dist(a, b) / step))
        pts.append(np.linspace(a, b, n))
    return np.concatenate(pts)


def test_the_same_seed_gives_the_same_scene_and_others_differ() -> None:
    assert generate_scene_dict(7) == generate_scene_dict(7)
    assert generate_scene_dict(7)["ramps"] != generate_scene_dict(8)["ramps"]


def test_generated_scenes_are_as_described() -> None:
    slopes, yaws, near_counts, between, total = [], [], [], 0, 0
    for seed in SEEDS:
        sc = generate_scene(seed)  # parse_scene validated it (overlaps, bounds, path)
        assert 6 <= len(sc.ramps) <= 15
        assert {r.material for r in sc.ramps} <= set(MATERIALS)
        assert any(r.material in SLIPPERY for r in sc.ramps), seed
        for a in sc.ramps:
            slopes.append(a.slope_deg)
            yaws.append(a.yaw_deg)
            for b in sc.ramps:
                if a is not b:
                    assert not _overlap(_grown(a, 0.49), _grown(b, 0.49)), seed  # >= ~1 m apart
        path = _path_points(sc.trajectory.waypoints)
        dists = [min(_dist_to_ramp(p, r) for p in path) for r in sc.ramps]
        near_counts.append(sum(d < 1.5 for d in dists))  # beside, or over it
        # Between two: a waypoint at the midpoint of two ramps' centres.
        mids = {
            (round((a.center[0] + b.center[0]) / 2, 2), round((a.center[1] + b.center[1]) / 2, 2))
            for a in sc.ramps for b in sc.ramps if a is not b
        }  # fmt: skip
        inner = sc.trajectory.waypoints[1:-1]
        between += sum(tuple(w) in mids for w in inner)
        total += len(inner)
    assert min(slopes) >= 3.0
    assert max(slopes) <= 30.0
    assert max(slopes) - min(slopes) > 20.0  # the range is used, not one value
    assert np.std(yaws) > 60.0  # rotations all round
    assert min(near_counts) >= 3  # every path passes close beside ramps
    assert 0.1 < between / total < 0.9  # waypoints sometimes between two ramps, else beside one


def test_a_generated_scene_has_faces_the_physical_truth_marks() -> None:
    sc = generate_scene(3)
    truth = physical_truth(sc)
    assert (truth == 100).sum() > 50  # ramp faces and slippery slopes are lethal
    assert ((truth >= 0) & (truth < 100)).sum() > 0.8 * truth.size  # mostly drivable ground


def test_sim_generate_writes_a_scene_the_other_commands_read(tmp_path: Path) -> None:
    out = tmp_path / "scene.json"
    proc = subprocess.run(
        [sys.executable, "-m", "service", "sim", "generate", "--seed", "5", "--out", str(out)],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "ramps" in proc.stdout
    assert json.loads(out.read_text())["name"] == "generated-5"
    assert len(load_scene(out).ramps) == len(generate_scene(5).ramps)
