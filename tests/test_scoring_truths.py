"""Scoring against both truths (service/scoring.py) and the picture of both (service/render.py).

Maps made from the truths themselves, so each RMSE has a known answer: a
map equal to one truth scores 0 against it and the faces' error against
the other; assumed-mu cells are in ``rmse_with_assumed`` only.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from schemas.messages import GridMap
from service import render
from service.scoring import RMSE_DEFS, ring_mask, score_maps, write_truths
from workers.sim.ground_truth import ground_truth
from workers.sim.scene import paper_arena

ARENA = paper_arena()
GT = ground_truth(ARENA)


def _grid(occ: np.ndarray, assumed: np.ndarray | None = None) -> GridMap:
    none = np.zeros(GT.spec.shape, dtype=np.bool_)
    layers: dict[str, np.ndarray] = {
        "occupancy": np.rint(occ).astype(np.int8),
        "interpolated": none,
        "assumed": none if assumed is None else assumed,
    }
    kinds = {"occupancy": "occupancy", "interpolated": "mask", "assumed": "mask"}
    return GridMap(stamp_ns=0, spec=GT.spec, layers=layers, kinds=kinds)


def test_a_map_equal_to_the_physical_truth() -> None:
    m, layers = score_maps(ARENA, _grid(GT.physical), None, None)
    # 0 up to the occupancy's int8 rounding.
    assert m["rmse_physical"] < 0.5
    assert m["rmse_with_assumed_physical"] == m["rmse_physical"]
    assert m["rmse_ramps_physical"] < 0.5
    # Against the paper's truth its whole error is the faces: (100 - 25) on ground
    # step cells, (100 - O_trav of the ramp) on ramp step cells.
    d = np.rint(GT.physical) - GT.trav
    assert m["rmse"] == pytest.approx(float(np.sqrt(np.mean(d**2))), abs=1e-9)
    assert m["rmse"] > 10.0
    # The ground side of each face is in the ring, and errs most (100 against 25).
    ring = ring_mask(GT.ramp_mask)
    assert m["ring_sq_error_share"] == pytest.approx(float((d[ring] ** 2).sum() / (d**2).sum()))
    assert 0.5 < m["ring_sq_error_share"] < 1.0
    assert m["ring_sq_error_share_physical"] == 0.0  # only rounding, all on the ramps
    np.testing.assert_array_equal(layers["gt_physical"], GT.physical)
    np.testing.assert_array_equal(layers["gt"], GT.trav)


def test_a_map_equal_to_the_paper_truth_and_the_assumed_cells() -> None:
    assumed = np.zeros(GT.spec.shape, dtype=np.bool_)
    assumed[GT.step] = True  # say the faces were costed from an assumed mu
    est = GT.trav.copy()
    est[GT.step] = 0.0  # and got them badly wrong
    m, _ = score_maps(ARENA, _grid(est, assumed), None, None)
    # Without the assumed cells the map is the paper's truth (to the int8 rounding).
    assert m["rmse"] < 0.5
    # With them, both truths see the error on the faces.
    assert m["rmse_with_assumed"] > 5.0
    assert m["rmse_with_assumed_physical"] > m["rmse_with_assumed"]
    assert m["cells_assumed"] == int(GT.step.sum())
    # The ramp-only RMSE covers the ramp cells alone: 0 there against the paper's truth.
    assert m["rmse_ramps"] < 0.5
    assert m["rmse_physical"] == pytest.approx(m["rmse"], abs=0.5)  # faces left out
    assert m["step_limit_m"] == 0.15
    # Every RMSE says its truth and its cells.
    rmse_keys = {k for k in m if k.startswith("rmse") and k != "rmse_defs"}
    assert rmse_keys == set(RMSE_DEFS)
    assert m["rmse_defs"]["rmse_physical"]["truth"] == "physical"
    assert m["rmse_defs"]["rmse"]["truth"] == "paper"
    assert "assumed" in m["rmse_defs"]["rmse"]["cells"]


def test_the_step_limit_reaches_the_scores() -> None:
    m, _ = score_maps(ARENA, _grid(GT.trav), None, None, step_limit_m=5.0)
    assert m["rmse_physical"] == m["rmse"] < 0.5


def test_ring_mask() -> None:
    mask = np.zeros((9, 9), dtype=np.bool_)
    mask[4, 4] = True
    ring = ring_mask(mask)
    assert int(ring.sum()) == 5 * 5 - 1
    assert not ring[4, 4]
    assert ring[2, 2]
    assert not ring[1, 4]
    edge = np.zeros((5, 5), dtype=np.bool_)
    edge[0, 0] = True
    assert int(ring_mask(edge).sum()) == 3 * 3 - 1


def test_write_truths_and_the_comparison_picture(tmp_path: Path) -> None:
    m, layers = score_maps(ARENA, _grid(GT.trav), None, None)
    assert write_truths(tmp_path, layers) == ["ground_truth.npy", "ground_truth_paper.npy"]
    np.testing.assert_array_equal(np.load(tmp_path / "ground_truth.npy"), GT.physical)
    np.testing.assert_array_equal(np.load(tmp_path / "ground_truth_paper.npy"), GT.trav)
    truths = [("physical", layers["gt_physical"], m["rmse_physical"]),
              ("paper's", layers["gt"], m["rmse"])]  # fmt: skip
    img = render.truth_comparison(layers["est"], truths)
    render.write_png(tmp_path / "comparison.png", img)
    png = cv2.cvtColor(cv2.imread(str(tmp_path / "comparison.png")), cv2.COLOR_BGR2RGB)
    h, w = GT.spec.shape
    # Two rows of three 4x tiles (with title bars), one legend.
    assert png.shape[0] > 2 * 4 * h
    assert png.shape[1] >= 3 * 4 * w
    # The error against the physical truth shows the faces; against the paper's it is 0.
    row0 = png[28 : 28 + 4 * h]
    row1 = png[28 + 4 * h + 28 : 28 + 4 * h + 28 + 4 * h]
    x0 = 2 * (4 * w + 8)
    err_phys, err_paper = row0[:, x0 : x0 + 4 * w], row1[:, x0 : x0 + 4 * w]
    assert len(np.unique(err_phys.reshape(-1, 3), axis=0)) > 1
    assert len(np.unique(err_paper.reshape(-1, 3), axis=0)) <= 2


def test_demo_writes_both_truths(tmp_path: Path) -> None:
    """``travmap demo --out``'s picture step (service/cli/demo.py write_pictures)."""
    from service.cli.demo import write_pictures

    m, layers = score_maps(ARENA, _grid(GT.trav), None, None)
    write_pictures(tmp_path, layers, m, resolution=ARENA.resolution)
    np.testing.assert_array_equal(np.load(tmp_path / "ground_truth.npy"), GT.physical)
    np.testing.assert_array_equal(np.load(tmp_path / "ground_truth_paper.npy"), GT.trav)
    for name in ("ground_truth.png", "ground_truth_paper.png", "comparison.png"):
        assert (tmp_path / name).stat().st_size > 1000, name
