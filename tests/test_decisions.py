"""workers/decisions.py on hand-made maps whose answers are known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from workers.decisions import cell_confusion, decision_metrics, draw_pairs, evaluate_pairs
from workers.planning import PlanParams

RES = 0.1


def test_perfect_map_is_safe_found_and_optimal() -> None:
    rng = np.random.default_rng(1)
    truth = rng.integers(0, 80, (40, 50)).astype(np.int8)
    truth[rng.random(truth.shape) < 0.1] = 100
    p = PlanParams(radius_m=0.1)
    m = decision_metrics(truth, truth, RES, pairs=30, seed=2, params=p)
    d = m.to_dict()
    assert d["pairs"] == 30
    assert d["found_rate"] == 1.0
    assert d["safe_rate"] == 1.0
    assert d["clear_rate"] == 1.0
    assert d["excess_max"] == pytest.approx(0.0, abs=1e-12)
    assert d["cells"]["false_safe"] == 0
    assert d["cells"]["false_lethal"] == 0
    assert d["cells"]["truth_lethal"] == int((truth == 100).sum())


def _wall_map() -> np.ndarray:
    """21 x 41 free grid, a lethal wall on row 10 over columns 0-35: the way round is right."""
    occ = np.zeros((21, 41), np.int8)
    occ[10, :36] = 100
    return occ


def test_one_lethal_cell_on_the_only_short_path() -> None:
    truth = _wall_map()  # the gap at column 5 is lethal (ice) in truth
    shown = truth.copy()
    shown[10, 5] = 0  # the map shows it drivable
    pair = [((2, 5), (18, 5))]
    m = evaluate_pairs(shown, truth, RES, pair)
    (o,) = m.pairs
    assert o.map_found
    assert not o.safe
    assert o.lethal_cells == 1
    assert o.excess is None  # undefined for a path the robot slides off
    assert o.truth_cost is not None
    # the truth's path goes round the wall's end: longer than the straight 1.6 m
    assert o.truth_cost > 4.0
    assert m.safe_rate == 0.0
    assert m.found_rate == 1.0
    c = m.cells
    assert (c.false_safe, c.truth_lethal) == (1, 36)
    assert c.false_safe_rate == pytest.approx(1 / 36)
    assert c.false_lethal == 0


def test_false_lethal_blob_forces_a_known_detour() -> None:
    truth = np.zeros((21, 21), np.int8)
    shown = truth.copy()
    shown[5:16, 10] = 100  # a wall the map invents across the straight path
    (o,) = evaluate_pairs(shown, truth, RES, [((10, 0), (10, 20))]).pairs
    assert o.safe
    assert o.truth_cost == pytest.approx(2.0, rel=1e-12)
    # round the wall's end at row 4: twice 6 diagonal + 4 straight steps
    detour = 2 * (4 + 6 * math.sqrt(2)) * RES
    assert o.true_cost == pytest.approx(detour, rel=1e-12)
    assert o.excess == pytest.approx(detour / 2.0 - 1.0, rel=1e-9)
    c = cell_confusion(shown, truth)
    assert (c.false_lethal, c.truth_free) == (11, 21 * 21)


def test_all_unknown_map() -> None:
    truth = np.zeros((20, 20), np.int8)
    shown = np.full(truth.shape, -1, np.int8)
    # no cell of the map is known: nothing to draw a pair from
    drawn, candidates = draw_pairs(shown, truth, RES, pairs=10)
    assert (drawn, candidates) == ([], 0)
    d = decision_metrics(shown, truth, RES, pairs=10).to_dict()
    assert d["pairs"] == 0
    assert d["found_rate"] is None
    assert d["safe_rate"] is None
    # given pairs, an impassable unknown finds nothing, and claims no cell safe or lethal
    m = evaluate_pairs(shown, truth, RES, [((1, 1), (18, 18))])
    assert m.found_rate == 0.0
    assert m.pairs[0].reason is not None
    assert "impassable" in m.pairs[0].reason
    assert (m.cells.false_safe, m.cells.false_lethal) == (0, 0)
    # costed unknown (Nav2 allow_unknown): a path, safe on this truth, costing more on the map
    p = PlanParams(unknown_cost=50.0, cost_weight=2.0)
    m2 = evaluate_pairs(shown, truth, RES, [((1, 1), (18, 18))], p)
    (o,) = m2.pairs
    assert o.safe
    assert o.excess == pytest.approx(0.0, abs=1e-12)
    assert o.true_cost is not None
    assert o.map_cost == pytest.approx(2.0 * o.true_cost, rel=1e-12)


def test_corridor_narrower_than_the_footprint() -> None:
    # two lethal ramps, a 3-cell (0.3 m) corridor between them, the only way across
    truth = np.zeros((30, 31), np.int8)
    truth[12:18, :14] = 100
    truth[12:18, 17:] = 100
    shown = truth.copy()
    shown[12:18, 13] = 0  # the map shows both ramp edges a cell short: 0.5 m corridor
    shown[12:18, 17] = 0
    p = PlanParams(radius_m=0.2)
    (o,) = evaluate_pairs(shown, truth, RES, [((3, 15), (26, 15))], p).pairs
    assert o.truth_cost is None  # no path in truth with a 0.2 m footprint
    assert o.map_found
    assert o.safe  # the middle column is free in truth...
    assert not o.clear  # ...but inside the truth footprint: the robot would scrape the ramps
    d = evaluate_pairs(shown, truth, RES, [((3, 15), (26, 15))], p).to_dict()
    assert d["found_rate"] is None  # no pair reachable in truth
    assert d["cells"]["false_safe"] == 12


def test_draw_pairs_respects_ends_and_separation() -> None:
    truth = _wall_map()
    shown = truth.copy()
    shown[:, 30:] = -1  # the map has not seen the right side
    p = PlanParams(radius_m=0.1)
    drawn, candidates = draw_pairs(
        shown, truth, RES, pairs=50, seed=5, params=p, min_separation_m=1.0
    )
    assert len(drawn) == 50
    assert candidates == int(((truth == 0) & (shown != -1)).sum()) - 2 * 30  # rows 9, 11 inflated
    for s, g in drawn:
        for i, j in (s, g):
            assert truth[i, j] == 0
            assert shown[i, j] != -1
            assert abs(i - 10) > 1 or j > 36
        assert math.hypot(s[0] - g[0], s[1] - g[1]) * RES >= 1.0
    again, _ = draw_pairs(shown, truth, RES, pairs=50, seed=5, params=p, min_separation_m=1.0)
    assert again == drawn


def test_bad_inputs() -> None:
    with pytest.raises(ValueError, match="one shape"):
        decision_metrics(np.zeros((3, 3)), np.zeros((3, 4)), RES)
    with pytest.raises(ValueError, match="pairs must be"):
        draw_pairs(np.zeros((3, 3)), np.zeros((3, 3)), RES, pairs=-1)


def test_demo_decisions_on_the_arena_truth() -> None:
    from service.cli.demo import decisions
    from workers.sim.ground_truth import ground_truth
    from workers.sim.scene import load_scene

    scene = load_scene(None)
    gt = ground_truth(scene).trav
    perfect = decisions({"est": gt, "gt": gt}, scene.resolution, seed=0)
    assert perfect["pairs"] == 200
    assert (perfect["found_rate"], perfect["safe_rate"]) == (1.0, 1.0)
    assert perfect["truth"] == "paper"  # no gt_physical layer given
    assert perfect["worst_unsafe"] is None
    assert perfect["worst_excess"] is None
    # a map blind to the slides: every truth-lethal (snow ramp) cell shown at 30
    blind = np.where(gt >= 100, 30.0, gt)
    d = decisions({"est": blind, "gt": gt}, scene.resolution, seed=0)
    assert d["cells"]["false_safe_rate"] == 1.0
    assert d["safe_rate"] < 1.0
    assert d["worst_unsafe"]["lethal_cells"] > 0


def test_a_face_one_cell_off_is_false_safe_but_not_exposed() -> None:
    # The truth's wall is two cells thick (rows 10-11: a face on their shared edge);
    # the map marks row 11 only. Row 10 is false-safe cell by cell, but the 0.1 m
    # footprint (one cell) keeps the robot's centre off it: not exposed. A gap the
    # map shows in both rows (columns 5-8) is exposed, except the gap's row-11 ends,
    # one cell from the wall's lethal cells.
    truth = np.zeros((21, 41), np.int8)
    truth[10:12, :] = 100
    shown = truth.copy()
    shown[10, :] = 0
    shown[10:12, 5:9] = 0
    m = evaluate_pairs(shown, truth, RES, [], PlanParams(radius_m=0.1)).to_dict()
    assert m["cells"]["false_safe"] == 41 + 4
    assert m["false_safe_exposed"] == 4 + 2  # row 10, columns 5-8; row 11, columns 6-7
    assert m["false_safe_exposed_rate"] == pytest.approx(6 / 82)
