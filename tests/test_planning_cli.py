"""``travmap plan --map DIR`` on a saved map (the files ``travmap map --out`` writes)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from schemas.grid import GridSpec
from service.cli import main as cli
from workers.planning import PlanParams, plan_world

SPEC = GridSpec(origin_x=-2.0, origin_y=1.0, resolution=0.1, width=40, height=30, frame="map")


def _save(folder: Path, occ: np.ndarray, spec: GridSpec = SPEC) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    np.save(folder / "traversability.npy", occ)
    (folder / "grid.json").write_text(json.dumps(spec.to_dict()))
    return folder


def _wall() -> np.ndarray:
    """Free, with a lethal wall on rows 14-15 over columns 0-29: go round on the right."""
    occ = np.zeros((30, 40), np.int8)
    occ[14:16, :30] = 100
    occ[:, 38:] = -1
    return occ


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, dict | None, str]:
    code = cli(["plan", *argv])
    cap = capsys.readouterr()
    lines = cap.out.strip().splitlines()
    return code, (json.loads(lines[-1]) if lines else None), cap.err


def test_plan_on_a_saved_map(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = _save(tmp_path / "map", _wall())
    # start at cell (5, 5): x = -2 + 0.55, y = 1 + 0.55; goal at cell (25, 5)
    code, out, err = _run(
        capsys, "--map", str(d), "--radius", "0.1", "--", "-1.45,1.55", "-1.45,3.55"
    )
    assert code == 0, err
    assert out is not None
    assert out["found"] is True
    assert out["code"] == "ok"
    assert out["start_cell"] == [5, 5]
    assert out["goal_cell"] == [25, 5]
    wp = np.array(out["waypoints"])
    assert wp[0] == pytest.approx([-1.45, 1.55])
    assert wp[-1] == pytest.approx([-1.45, 3.55])
    # round the wall's end: it passes x >= -2 + 31 * 0.1 (one cell of radius past column 29)
    assert wp[:, 0].max() >= -2.0 + 3.1 - 1e-9
    steps = np.hypot(*np.diff(wp, axis=0).T)
    assert out["length_m"] == pytest.approx(float(steps.sum()), rel=1e-6)
    assert out["cost"] == pytest.approx(out["length_m"], rel=1e-6)  # all free: 1 per metre
    assert out["worst_cell"]["occupancy"] == 0
    assert out["params"]["radius_m"] == 0.1
    assert "path of" in err


def test_no_path_and_bad_endpoints(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    occ = _wall()
    occ[14:16, :] = 100  # the wall now closes the map
    d = _save(tmp_path / "map", occ)
    code, out, err = _run(capsys, "--map", str(d), "--", "-1.45,1.55", "-1.45,3.55")
    assert code == 1
    assert out is not None
    assert (out["found"], out["code"]) == (False, "no_path")
    assert "not reachable" in out["reason"]
    assert out["waypoints"] == []
    # outside the map: named, with the map's extent
    code, out, err = _run(capsys, "--map", str(d), "--", "-1.45,1.55", "5,2")
    assert code == 2
    assert out is not None
    assert out["code"] == "goal_outside"
    assert "goal (5, 2) is outside the map: x in [-2, 2)" in err
    # in a lethal cell, and within the radius of one
    code, out, err = _run(capsys, "--map", str(d), "--", "-1.45,2.45", "-1.45,1.55")
    assert code == 2
    assert out is not None
    assert out["code"] == "start_blocked"
    assert "lethal" in err
    code, out, err = _run(
        capsys, "--map", str(d), "--radius", "0.3", "--", "-1.45,1.55", "-1.45,2.25"
    )
    assert out is not None
    assert (code, out["code"]) == (2, "goal_blocked")
    assert "within the robot's radius" in err
    # unknown cells: impassable, or costed with --unknown-cost
    code, out, _ = _run(capsys, "--map", str(d), "--", "-1.45,1.55", "1.85,1.55")
    assert out is not None
    assert (code, out["code"]) == (2, "goal_blocked")
    code, out, _ = _run(
        capsys, "--map", str(d), "--unknown-cost", "50", "--", "-1.45,1.55", "1.85,1.55"
    )
    assert out is not None
    assert (code, out["found"]) == (0, True)
    assert out["worst_cell"]["occupancy"] == -1


def test_unreadable_maps_are_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path / "demo"
    d.mkdir()
    (d / "metrics.json").write_text("{}")
    code, out, err = _run(capsys, "--map", str(d), "0,1.5", "1,1.5")
    assert (code, out) == (2, None)
    assert "no traversability.npy or grid.json" in err
    assert "metrics.json" in err
    bad = _save(tmp_path / "bad", np.zeros((3, 3), np.int8))
    code, _, err = _run(capsys, "--map", str(bad), "0,1.5", "1,1.5")
    assert code == 2
    assert "(3, 3)" in err
    assert "(30, 40)" in err
    over = _save(tmp_path / "over", np.full((30, 40), 120, np.int16))
    code, _, err = _run(capsys, "--map", str(over), "0,1.5", "1,1.5")
    assert code == 2
    assert "holds 120" in err
    with pytest.raises(SystemExit) as exc:
        cli(["plan", "1;2", "3,4", "--map", str(d)])
    assert exc.value.code == 2
    assert "X,Y in metres" in capsys.readouterr().err
    code, _, err = _run(capsys, "--map", str(d), "--radius", "-1", "0,1.5", "1,1.5")
    assert code == 2
    assert "radius_m" in err


def test_plan_world_waypoints_are_cell_centres() -> None:
    occ = np.zeros((30, 40), np.int8)
    r = plan_world(occ, SPEC, [-1.96, 1.04], [-1.51, 1.04], PlanParams())
    assert r["found"]
    assert r["waypoints"][0] == pytest.approx([-1.95, 1.05])
    assert len(r["waypoints"]) == 5
    assert r["length_m"] == pytest.approx(0.4)
    assert math.isclose(r["cost"], 0.4, rel_tol=1e-9)
    with pytest.raises(ValueError, match=r"start must be \[x, y\]"):
        plan_world(occ, SPEC, [1.0], [0.0, 0.0])
