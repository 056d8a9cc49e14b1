"""service.learning_score and experiment learning's table and figure (pure parts).

mu per material before (the VLM's answer) and after learning, matched to the
scene's materials through their canonical names; the runs themselves are in
``travmap experiment learning`` (minutes) and tests/integration/test_sim_slip.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from service.experiment.learning import _false_safe, mu_time_figure, report_md
from service.learning_score import canonical_name, mu_by_material, mu_from_gauges
from workers.sim.scene import paper_arena


def test_service_names_meet_scene_materials_through_their_canonical_names() -> None:
    assert canonical_name("packed snow") == "snow"
    scene = paper_arena()
    out = mu_by_material(
        scene,
        {"snow": (0.5, 0.21), "concrete": (0.7, 0.7), "wood": (0.6, 0.52), "lava": (0.9, 0.9)},
    )
    m = out["materials"]
    assert m["snow"] == {"true": 0.2, "before": 0.5, "after": 0.21, "err_before": 0.3,
                         "err_after": 0.01}  # fmt: skip
    assert m["osb"]["err_after"] == pytest.approx(0.02)  # "wood": OSB's alias "plywood" reduced
    assert out["unmatched"] == ["lava"]
    assert out["mu_mae_before"] == pytest.approx((0.3 + 0.05 + 0.1) / 3, abs=1e-4)
    assert out["mu_mae_after"] == pytest.approx((0.01 + 0.05 + 0.02) / 3, abs=1e-4)


def test_gauges_give_before_and_after_per_name() -> None:
    g = {"mu_vlm[snow]": 0.5, "mu_used[snow]": 0.2, "mu_vlm[ice]": 0.4, "materials": 2.0}
    assert mu_from_gauges(g) == {"snow": (0.5, 0.2)}


def test_false_safe_counts_lethal_cells_the_map_calls_drivable() -> None:
    gt = np.array([[100.0, 100.0, 30.0, 100.0]])
    est = np.array([[60.0, 100.0, 30.0, np.nan]])
    mask = np.array([[True, True, True, True]])
    assert _false_safe({"est": est, "gt_physical": gt}, mask) == 1


def test_the_report_and_the_figure() -> None:
    doc = {
        "scene": "slip-ramps", "vlm_bias": "preset", "trials": 1, "driven_materials": ["snow"],
        "rows": [{"variant": v, "rmse_physical": 10.0, "rmse_ramps_physical": 20.0,
                  "mu_mae": 0.1, "mae[snow]": 0.05, "false_safe_driven": 3.0,
                  "false_safe_driven_no_step": 0.0,
                  "dec_safe": 99.0, "dec_found": 98.0} for v in ("no-learning", "learning")],
    }  # fmt: skip
    md = report_md(doc)
    assert "| learning | 10.00 | 20.00 | 0.100 | 0.050 | 3.0 | 0.0 | 99.0 | 98.0 |" in md
    img = mu_time_figure({"snow": [(0.0, 0.5), (50.0, 0.2)]}, paper_arena(), {"snow": 0.2}, {})
    assert img.shape == (400, 720, 3)
    assert (img != 255).any()


def test_the_fleet_rows_split_the_wheels_and_share_nothing_else() -> None:
    from service.experiment.learning import trial_specs

    specs = {s.variant.name: s for s in trial_specs(3, 100.0)}
    a, b, alone = specs["fleet-robot-a"], specs["fleet-robot-b"], specs["robot-b-alone"]
    # A's wheels report the first half, B's the second: no window is counted twice.
    assert a.wheels_at(0.0)
    assert a.wheels_at(99.9)
    assert not a.wheels_at(100.0)
    assert not b.wheels_at(99.9)
    assert b.wheels_at(100.0)
    assert b.wheels_at(1e6)
    assert alone.odom_s == b.odom_s
    assert specs["learning"].wheels_at(1e6)
    # Fleet robots report under their own names; B alone does not report at all.
    assert (a.config().bus.robot, a.config().learning.fleet) == ("a", True)
    assert (b.config().bus.robot, b.config().learning.fleet) == ("b", True)
    assert (alone.config().bus.robot, alone.config().learning.fleet) == ("b", False)
    assert specs["no-learning"].config().learning.enabled is False
    assert {s.seed for s in specs.values()} == {3}
    assert a.key == "fleet-robot-a@3/a"
    assert specs["learning"].key == "learning@3"  # unchanged: --resume finds old runs
