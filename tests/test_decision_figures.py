"""service/experiment/decision_figures.py: the decisions' worst cases, found and drawn.

A hand-made scene whose worst cases are known: a lethal wall the map shows
with a gap (paths through the gap are unsafe; their truth-lethal cells are
the gap's), and a wall only the map has (paths round it are detours; the
cells it blocks are the invented wall's and its footprint's).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from service.experiment.decision_figures import worst_cases, write_decision_figures

RES = 0.25


def _scene() -> tuple[np.ndarray, np.ndarray]:
    truth = np.zeros((30, 60))
    truth[15, :45] = 100.0  # a wall, the way round at its right end
    est = truth.copy()
    est[15, 10:15] = 30.0  # the map shows a gap in it
    est[20:30, 52] = 100.0  # and a wall that is not there
    return est, truth


def test_the_worst_cases_are_the_gap_and_the_invented_wall() -> None:
    est, truth = _scene()
    cases = worst_cases([("improved@1", est, truth)], RES)
    unsafe, detour = cases["unsafe"], cases["detour"]
    assert unsafe is not None
    assert detour is not None
    assert unsafe.lethal_cells >= 1
    # every marked cell is one of the gap's, and the planned path crosses the wall there
    assert {(int(i), int(j)) for i, j in unsafe.marked} <= {(15, j) for j in range(10, 15)}
    assert len(unsafe.marked) == unsafe.lethal_cells
    assert detour.excess is not None
    assert detour.excess > 0.0
    # the true optimum runs through the invented wall or its footprint (one cell)
    assert len(detour.marked) >= 1
    assert all(abs(int(j) - 52) <= 1 and int(i) >= 19 for i, j in detour.marked)
    assert not np.isfinite(detour.map_cost_of_optimum)


def test_a_perfect_map_has_no_worst_case(tmp_path: Path) -> None:
    _, truth = _scene()
    np.savez(tmp_path / "m.npz", est=truth, gt_physical=truth)
    files, summary = write_decision_figures(
        tmp_path, ["perfect"], 1, {"perfect@1": tmp_path / "m.npz"}, RES
    )
    assert files == ["decisions_worst_perfect.png"]
    assert summary == {"perfect": {"unsafe": None, "detour": None}}


def test_the_figure_and_its_summary_are_written(tmp_path: Path) -> None:
    est, truth = _scene()
    for k in (1, 2):
        np.savez(tmp_path / f"improved-{k}.npz", est=est, gt_physical=truth)
    maps = {f"improved@{k}": tmp_path / f"improved-{k}.npz" for k in (1, 2)}
    files, summary = write_decision_figures(tmp_path, ["improved", "paper"], 2, maps, RES)
    assert files == ["decisions_worst_improved.png"]  # paper: no maps saved, no figure
    img = cv2.imread(str(tmp_path / files[0]))
    assert img is not None
    # two cases, each the map and the truth side by side (60 columns at 10 px a cell)
    assert img.shape[1] >= 2 * 60 * 10
    on_disk = json.loads((tmp_path / "decisions_worst.json").read_text())
    assert on_disk == summary
    assert summary["improved"]["unsafe"]["run"] == "improved@1"  # ties go to the first run
    assert summary["improved"]["unsafe"]["lethal_cells"] >= 1
    assert summary["improved"]["detour"]["excess"] > 0
