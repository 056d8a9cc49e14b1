"""`travmap experiment decisions --generated N`: the arena and generated scenes, one table.

Short (6 s of path; still ~30 s, so behind `slow`): what is checked is the
command's plumbing (a folder per scene, scenes.md naming every scene and the
three pipelines, decision metrics in each run), not the numbers, which
tests/test_experiment_headline.py holds on a full path.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.cli import main


@pytest.mark.slow  # ~30 s alone (6 runs on two scenes); the numbers are in make test (headline)
@pytest.mark.timeout(300)
def test_decisions_on_the_arena_and_a_generated_scene(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "dec"
    rc = main([
        "experiment", "decisions", "--trials", "1", "--small-sensors", "--duration", "6",
        "--generated", "1", "--workers", "1", "--out", str(out), "--json",
    ])  # fmt: skip
    assert rc == 0
    assert (out / "arena" / "results.json").exists()
    assert (out / "generated-1" / "results.json").exists()
    assert json.loads((out / "scenes" / "generated-1.json").read_text())["name"] == "generated-1"
    table = (out / "scenes.md").read_text()
    for name in ("arena", "generated-1", "mean of 1 generated", "perfect perception", "safe %"):
        assert name in table, name
    runs = json.loads((out / "generated-1" / "results.json").read_text())["runs"]
    assert {r["variant"] for r in runs} == {"paper", "improved", "perfect"}
    for r in runs:
        assert r["decisions"]["truth_reachable"] > 0, r["variant"]
        assert r["dec_found"] is None or 0.0 <= r["dec_found"] <= 100.0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(last) == {"arena", "generated-1"}
    assert set(last["arena"]["decisions"]) == {"paper", "improved", "perfect"}
