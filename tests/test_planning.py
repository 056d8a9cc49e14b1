"""workers/planning.py: the A* kernel against the heapq reference and scikit-image's MCP_Geometric.

The footprint follows Nav2's inflation layer
(navigation2 nav2_costmap_2d/include/nav2_costmap_2d/inflation_layer.hpp,
``InflationLayer::computeCost``: ``distance * resolution <= inscribed_radius``
-> ``INSCRIBED_INFLATED_OBSTACLE``, distance between cell centres, from
``InflationLayer::updateCosts``' Euclidean distance transform of the lethal
cells; ``inflate_around_unknown`` seeds it with unknown cells too).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from workers.planning import (
    PlanParams,
    cost_grid,
    footprint_offsets,
    inflate,
    inflate_reference,
    path_cost,
    plan,
    plan_on_costs,
    plan_reference,
)

RES = 0.1


def _random_grid(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    occ = rng.integers(0, 100, (h, w)).astype(np.int8)
    occ[rng.random((h, w)) < 0.12] = 100
    occ[rng.random((h, w)) < 0.06] = -1
    return occ


def _check_path(path: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> None:
    assert tuple(path[0]) == start
    assert tuple(path[-1]) == goal
    step = np.abs(np.diff(path, axis=0))
    assert step.max() <= 1
    assert (step.sum(axis=1) >= 1).all()


@pytest.mark.parametrize("seed", range(12))
def test_astar_equals_reference_and_mcp_geometric_on_random_grids(seed: int) -> None:
    skg = pytest.importorskip("skimage.graph")
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(8, 40)), int(rng.integers(8, 40))
    occ = _random_grid(rng, h, w)
    params = PlanParams(
        cost_weight=float(rng.choice([0.0, 1.0, 5.0])),
        radius_m=float(rng.choice([0.0, 0.1, 0.15])),
        unknown_cost=None if seed % 2 else 40.0,
    )
    cost = cost_grid(occ, RES, params)
    free = np.argwhere(np.isfinite(cost))
    if len(free) < 2:
        pytest.skip("no free cells")
    found = 0
    for _ in range(5):
        s, g = (tuple(int(v) for v in free[k]) for k in rng.choice(len(free), 2, replace=False))
        a = plan(occ, RES, s, g, params)
        b = plan_reference(occ, RES, s, g, params)
        mcp = skg.MCP_Geometric(cost, fully_connected=True, sampling=(RES, RES))
        cum, _ = mcp.find_costs([s], [g])
        assert a.found == b.found == math.isfinite(cum[g])
        if not a.found:
            assert a.reason is not None
            assert "not reachable" in a.reason
            assert a.path.shape == (0, 2)
            continue
        found += 1
        assert a.cost == pytest.approx(b.cost, rel=1e-9)
        assert a.cost == pytest.approx(float(cum[g]), rel=1e-9)
        _check_path(a.path, s, g)
        # the path is worth what the search says, and enters no impassable cell
        assert path_cost(cost, a.path, RES) == pytest.approx(a.cost, rel=1e-12)
        assert np.isfinite(cost[a.path[:, 0], a.path[:, 1]]).all()
        assert (occ[a.path[:, 0], a.path[:, 1]] < 100).all()
        if params.unknown_cost is None:
            assert (occ[a.path[:, 0], a.path[:, 1]] != -1).all()
        assert a.expanded <= b.expanded  # the heuristic only prunes
    assert found or seed % 2  # most draws connect


def test_free_grid_costs_the_octile_length() -> None:
    occ = np.zeros((10, 12), np.int8)
    r = plan(occ, RES, (0, 0), (9, 5), PlanParams(cost_weight=3.0))
    assert r.found
    assert r.length_m == pytest.approx(RES * (4 + 5 * math.sqrt(2)), rel=1e-12)
    assert r.cost == pytest.approx(r.length_m, rel=1e-12)  # O = 0 costs 1 per metre


def test_step_is_the_mean_of_the_two_cells_times_its_length() -> None:
    occ = np.array([[0, 50], [100, 80]], np.int8)
    p = PlanParams(cost_weight=2.0)
    r = plan(occ, 0.5, (0, 0), (1, 1), p)
    # straight diagonal: sqrt(2) * 0.5 * (1 + 2.6) / 2 = 1.2728; via (0, 1) would cost more
    assert r.path.tolist() == [[0, 0], [1, 1]]
    assert r.cost == pytest.approx(math.sqrt(2) * 0.5 * (1.0 + 2.6) / 2, rel=1e-12)
    r2 = plan(occ, 0.5, (0, 0), (0, 1), p)
    assert r2.cost == pytest.approx(0.5 * (1.0 + 2.0) / 2, rel=1e-12)


def test_footprint_offsets_follow_nav2_distance_rule() -> None:
    # distance * resolution <= inscribed_radius: one cell of radius takes the 4-neighbours,
    # not the diagonals (sqrt(2) cells away)
    off = {tuple(o) for o in footprint_offsets(0.1, 0.1).tolist()}
    assert off == {(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)}
    assert len(footprint_offsets(0.1 * math.sqrt(2), 0.1)) == 9
    assert len(footprint_offsets(0.0, 0.1)) == 1


@pytest.mark.parametrize("seed", range(6))
def test_inflate_equals_reference(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    mask = rng.random((50, 60)) < rng.choice([0.01, 0.1, 0.4])
    mask[10:25, 20:40] = True  # a solid blob: interior cells stamp nothing
    for radius in (0.05, 0.1, 0.25, 0.42):
        assert np.array_equal(inflate(mask, radius, 0.1), inflate_reference(mask, radius, 0.1))


def _wall_with_gap(gap: int) -> np.ndarray:
    """A 40 x 41 free grid, a lethal wall across rows 19-21 with a ``gap``-cell gap mid-way."""
    occ = np.zeros((40, 41), np.int8)
    occ[19:22, :] = 100
    c = 20
    occ[19:22, c - gap // 2 : c - gap // 2 + gap] = 0
    return occ


def test_corridor_narrower_than_the_footprint_has_no_path() -> None:
    occ = _wall_with_gap(5)  # 0.5 m between two lethal walls at 0.1 m cells
    s, g = (5, 20), (35, 20)
    # radius 0.2 m: the middle cell is 0.3 m from both sides: passes
    ok = plan(occ, RES, s, g, PlanParams(radius_m=0.2))
    assert ok.found
    assert (np.abs(ok.path[:, 1] - 20) == 0).any()
    # radius 0.3 m: every gap cell is within 0.3 m of a wall cell: the corridor closes
    none = plan(occ, RES, s, g, PlanParams(radius_m=0.3))
    assert not none.found
    assert none.reason is not None
    assert "not reachable" in none.reason
    assert not plan_reference(occ, RES, s, g, PlanParams(radius_m=0.3)).found
    # the kept path keeps 0.2 m from every lethal cell
    lethal = np.argwhere(occ == 100)
    d = np.hypot(*(ok.path[:, None, :] - lethal[None, :, :]).transpose(2, 0, 1)) * RES
    assert d.min() > 0.2 - 1e-9


def test_unknown_policy() -> None:
    occ = np.zeros((20, 20), np.int8)
    occ[10, :] = -1  # a band of unknown across the map
    s, g = (2, 5), (17, 5)
    blocked = plan(occ, RES, s, g, PlanParams())
    assert not blocked.found
    crossed = plan(occ, RES, s, g, PlanParams(unknown_cost=50.0, cost_weight=2.0))
    assert crossed.found
    # straight down the column: 14 free steps and two half-steps at cost 2 per metre
    assert crossed.cost == pytest.approx(RES * (13 + 2 * (1 + 2) / 2), rel=1e-12)
    # inflate_unknown keeps the footprint off unknown cells: with a radius, the band widens
    occ2 = occ.copy()
    occ2[10, 10:] = 0  # the band now has a 10-cell opening on the right
    p = PlanParams(radius_m=0.2, inflate_unknown=True)
    r = plan(occ2, RES, s, g, p)
    assert r.found
    assert (r.path[:, 1] >= 12).any()  # through the opening, 0.2 m clear of its edge
    at_row = r.path[r.path[:, 0] == 10]
    assert (at_row[:, 1] >= 12).all()


def test_endpoints_in_lethal_or_outside() -> None:
    occ = np.zeros((10, 10), np.int8)
    occ[5, 5] = 100
    r = plan(occ, RES, (5, 5), (0, 0))
    assert not r.found
    assert r.reason is not None
    assert "start cell (5, 5) is impassable" in r.reason
    r = plan(occ, RES, (0, 0), (5, 6), PlanParams(radius_m=0.1))
    assert not r.found
    assert r.reason is not None
    assert "goal cell (5, 6)" in r.reason
    with pytest.raises(ValueError, match=r"goal cell \(i=10, j=0\) is outside the 10 x 10 grid"):
        plan(occ, RES, (0, 0), (10, 0))


def test_bad_input_is_named() -> None:
    occ = np.zeros((3, 3), np.int16)
    occ[1, 2] = 101
    with pytest.raises(ValueError, match=r"cell \(1, 2\) holds 101"):
        plan(occ, RES, (0, 0), (2, 2))
    with pytest.raises(ValueError, match="cost_weight"):
        PlanParams(cost_weight=-1.0)
    with pytest.raises(ValueError, match="unknown_cost"):
        PlanParams(unknown_cost=100.0)
    with pytest.raises(ValueError, match="resolution"):
        plan(np.zeros((3, 3)), 0.0, (0, 0), (2, 2))
    with pytest.raises(ValueError, match="not neighbours"):
        path_cost(np.ones((3, 3)), [(0, 0), (2, 2)], RES)


def test_nan_is_unknown_and_one_cell_path_costs_nothing() -> None:
    occ = np.zeros((4, 4))
    occ[1, :] = np.nan
    assert not plan(occ, RES, (0, 0), (3, 0)).found
    r = plan_on_costs(cost_grid(occ, RES, PlanParams()), RES, (0, 0), (0, 0))
    assert r.found
    assert r.cost == 0.0
    assert r.path.tolist() == [[0, 0]]


def test_bench_grid_agrees_with_mcp_geometric() -> None:
    pytest.importorskip("skimage")
    from service.cli.bench.plan import mcp_geometric, synthetic_map

    occ = synthetic_map(120, seed=3)
    cost = cost_grid(occ, RES, PlanParams(radius_m=0.3))
    free = np.argwhere(np.isfinite(cost))
    s, g = tuple(int(v) for v in free[0]), tuple(int(v) for v in free[-1])
    ours = plan_on_costs(cost, RES, s, g)
    path, total = mcp_geometric(cost, RES, s, g)
    assert ours.found
    assert ours.cost == pytest.approx(total, rel=1e-9)
    assert path_cost(cost, path, RES) == pytest.approx(total, rel=1e-9)


def test_bench_plan_command_small(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("skimage")
    import json

    from service.cli import main as cli

    argv = ["bench", "plan", "--size", "60", "--repeat", "2", "--warmup", "1", "--json"]
    assert cli(argv) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["cells"] == 3600
    for g in out["grids"].values():
        assert g["agree"] is True
        assert g["ours_ms_median"] > 0
        assert g["mcp_geometric_ms_median"] > 0
        assert g["reference_ms_median"] > 0
