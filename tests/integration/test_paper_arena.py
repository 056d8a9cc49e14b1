"""The full paper arena at real-time rate, both modes: the issue's targets as a check.

Minutes of wall time each, so behind the ``slow`` marker: ``make test-slow``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

pytestmark = pytest.mark.slow


def _demo(tmp_path: Path, *args: str) -> dict[str, Any]:
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "service", "demo", "--json", "--out", str(out), *args],
        capture_output=True, text=True, timeout=400, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    # Both truths, written and scored (docs/DESIGN.md, "Two ground truths").
    import numpy as np

    phys, paper = np.load(out / "ground_truth.npy"), np.load(out / "ground_truth_paper.npy")
    assert phys.shape == paper.shape
    assert (phys >= paper).all()
    assert (phys == 100).sum() > (paper == 100).sum()
    assert metrics["rmse_defs"]["rmse_physical"]["truth"] == "physical"
    assert isinstance(metrics["rmse_physical"], float)
    return metrics


@pytest.mark.timeout(420)
def test_improved_mode_meets_the_targets(tmp_path: Path) -> None:
    m = _demo(tmp_path)
    assert m["coverage_pct"] >= 98.0
    assert m["rmse"] <= 12.0
    # Latency is a benchmark (printed by `travmap demo --json`), not asserted: this
    # 2-core machine is shared, absolute times are not repeatable.
    assert m["trav_latency_ms_p99"] is not None
    assert m["slope_mae_deg"] < 1.0


@pytest.mark.timeout(420)
def test_paper_mode_waits_for_the_vlm_and_scores_like_the_paper(tmp_path: Path) -> None:
    m = _demo(tmp_path, "--mode", "paper")
    # One image per VLM answer (3-6 s): about 20 in the 99 s path.
    assert 10 <= m["frames_segmented"] <= 40
    assert 15.0 <= m["rmse"] <= 35.0  # the paper: 21-27
