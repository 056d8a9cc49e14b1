"""``travmap demo --out`` writes the map as files to check against (issue 20 §5).

traversability.npy (int8, -1 unknown), grid.json (row i along +y, column j
along +x) and a Nav2 map.yaml + map.pgm that a model of nav2_map_server's
loader (tests/nav2_map_io.py) reads back as the same grid; the JSON names them.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from schemas.grid import GridSpec
from tests.integration.test_service import SHORT_SCENE
from tests.nav2_map_io import load_map_from_yaml


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_demo_out_writes_traversability_grid_and_a_nav2_map(tmp_path: Path) -> None:
    scene_file = tmp_path / "short.json"
    scene_file.write_text(json.dumps(SHORT_SCENE))
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "service", "demo", "--scene", str(scene_file), "--rate", "2.0",
         "--vlm-latency", "0.5,1.0", "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=140, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads(proc.stdout.strip().splitlines()[-1])
    files = metrics["files"]
    assert files["traversability"] == "traversability.npy"
    assert files["nav2_yaml"] == "map.yaml"
    trav = np.load(out / files["traversability"])
    assert trav.dtype == np.int8
    spec = GridSpec.from_dict(json.loads((out / files["grid"]).read_text()))
    assert trav.shape == spec.shape
    # The cells the demo scored as known are the known cells of the file.
    assert int((trav >= 0).sum()) == metrics["cells_known"] > 100
    loaded = load_map_from_yaml(out / files["nav2_yaml"])
    np.testing.assert_array_equal(loaded.data, trav)
    assert loaded.origin[:2] == (spec.origin_x, spec.origin_y)
    assert loaded.resolution == spec.resolution
