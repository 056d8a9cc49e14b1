"""Ground truth on the scene grid (workers/sim/ground_truth.py) and ``travmap sim ground-truth``."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.grid import GridSpec
from service.cli import sim as sim_cmd
from workers.sim.ground_truth import ground_truth, trav_occupancy
from workers.sim.scene import paper_arena, parse_scene
from workers.sim.terrain import NO_RAMP, Terrain


@pytest.mark.parametrize(
    ("mu", "alpha_deg", "expected"),
    [(0.2, 20.74, 100.0), (0.5, 16.15, 79.8), (0.8, 8.86, 36.4), (0.75, 0.0, 25.0)],
)
def test_trav_occupancy_worked_values(mu: float, alpha_deg: float, expected: float) -> None:
    """METHOD section 4's oracles."""
    assert float(trav_occupancy(mu, math.radians(alpha_deg))) == pytest.approx(expected, abs=0.05)


@settings(deadline=None)  # the first example compiles the numba kernel (seconds, cold cache)
@given(mu=st.floats(0.0, 1.5), alpha=st.floats(0.0, 1.5))
def test_trav_occupancy_matches_the_map_kernel(mu: float, alpha: float) -> None:
    from workers.traversability import trav_occupancy as kernel

    assert float(trav_occupancy(mu, alpha)) == pytest.approx(float(kernel(mu, alpha)), abs=1e-9)
    assert 0.0 <= float(trav_occupancy(mu, alpha)) <= 100.0


def test_ramp_interiors_are_analytic() -> None:
    scene = paper_arena()
    gt = ground_truth(scene)
    terrain = Terrain.from_scene(scene)
    assert gt.spec == scene.grid_spec()
    for k, r in enumerate(scene.ramps):
        cells = gt.ramp == k
        mid = scene.material_id(r.material)
        mu = scene.frictions[mid]
        a = math.radians(r.slope_deg)
        assert cells.sum() == round(r.area / scene.resolution**2)
        # Exactly the analytic values, not approximations of them.
        assert (gt.alpha[cells] == a).all()
        assert (gt.mu[cells] == mu).all()
        assert (gt.material[cells] == mid).all()
        expected = np.clip(100 * (1 - (mu * math.cos(a) - math.sin(a))), 0, 100)
        np.testing.assert_allclose(gt.trav[cells], expected, rtol=0, atol=1e-12)
        x, y = gt.spec.cell_centers()
        np.testing.assert_allclose(
            gt.height[cells], terrain.ramp_top_height(k, x[cells], y[cells]), atol=1e-12
        )
        assert gt.height[cells].max() < r.height
    ground = gt.ramp == NO_RAMP
    assert (gt.alpha[ground] == 0).all()
    assert (gt.mu[ground] == 0.75).all()
    assert gt.trav[ground] == pytest.approx(25.0)


def test_ramp_mask_area() -> None:
    scene = paper_arena()
    gt = ground_truth(scene)
    area = sum(r.length * r.width for r in scene.ramps)
    assert gt.ramp_mask.dtype == np.bool_
    assert int(gt.ramp_mask.sum()) == round(area / scene.resolution**2) == 648


def test_other_grid_and_rotated_ramp() -> None:
    data = paper_arena().to_dict()
    data["ramps"] = [dict(data["ramps"][0], yaw_deg=45.0, center=[5.0, 5.0])]
    scene = parse_scene(data)
    spec = GridSpec(origin_x=0.0, origin_y=0.0, resolution=0.1, width=100, height=100)
    gt = ground_truth(scene, spec)
    assert gt.trav.shape == (100, 100)
    # A 45 deg ramp covers cells whose centre falls in it: about its area, and exact inside.
    assert int(gt.ramp_mask.sum()) == pytest.approx(4.5 / 0.01, rel=0.03)
    assert (gt.alpha[gt.ramp_mask] == math.radians(20.74)).all()


def test_cli_ground_truth(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    sim_cmd.add_parser(parser.add_subparsers())
    out = tmp_path / "gt"
    args = parser.parse_args(["sim", "ground-truth", "--out", str(out)])
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "paper-arena" in printed
    gt = ground_truth(paper_arena())
    np.testing.assert_array_equal(np.load(out / "trav.npy"), gt.trav)
    # Both truths: the paper's (trav.npy) and the physical one, with its step cells.
    np.testing.assert_array_equal(np.load(out / "trav_physical.npy"), gt.physical)
    np.testing.assert_array_equal(np.load(out / "step_mask.npy"), gt.step)
    assert int(gt.step.sum()) > 0
    assert f"{int(gt.step.sum())} step cells" in printed
    np.testing.assert_array_equal(np.load(out / "alpha.npy"), gt.alpha)
    np.testing.assert_array_equal(np.load(out / "mu.npy"), gt.mu)
    np.testing.assert_array_equal(np.load(out / "ramp_mask.npy"), gt.ramp_mask)
    meta = json.loads((out / "grid.json").read_text())
    assert GridSpec.from_dict(meta["grid"]) == gt.spec
    assert meta["step_limit_m"] == 0.15
    assert meta["layers"]["trav"]["truth"] == "paper"
    assert meta["layers"]["trav_physical"]["truth"] == "physical"
    assert [m["name"] for m in meta["materials"]] == ["concrete", "snow", "osb", "rubber"]
    png = cv2.imread(str(out / "ground_truth.png"))
    assert png.shape == (gt.spec.height * 8, gt.spec.width * 8, 3)
    # Lethal (snow, 20.74 deg) and easy (concrete) cells have different colours.
    i, j = np.argwhere(gt.trav == 100.0)[0]
    row = gt.spec.height - 1 - i  # the picture has +y up
    assert not np.array_equal(png[row * 8 + 4, j * 8 + 4], png[4, 4])
    # The physical truth's picture shows a face cell the paper's calls free ground.
    phys_png = cv2.imread(str(out / "ground_truth_physical.png"))
    i, j = np.argwhere(gt.step & (gt.trav < 50))[0]
    row = gt.spec.height - 1 - i
    assert not np.array_equal(phys_png[row * 8 + 4, j * 8 + 4], png[row * 8 + 4, j * 8 + 4])


def test_cli_ground_truth_step_limit(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    sim_cmd.add_parser(parser.add_subparsers())
    out = tmp_path / "gt"
    args = parser.parse_args(["sim", "ground-truth", "--out", str(out), "--step-limit", "2"])
    assert args.func(args) == 0
    # No ramp of the arena is 2 m high: no face, the physical truth is the paper's.
    np.testing.assert_array_equal(np.load(out / "trav_physical.npy"), np.load(out / "trav.npy"))
    bad = parser.parse_args(["sim", "ground-truth", "--out", str(out), "--step-limit", "-1"])
    assert bad.func(bad) == 2
