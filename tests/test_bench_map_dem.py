"""``travmap bench map`` and ``travmap bench dem`` run and print a table, then JSON last."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from service.cli import main as cli


def last_json(out: str) -> dict[str, object]:
    result: dict[str, object] = json.loads(out.strip().splitlines()[-1])
    return result


def test_bench_map_short_drive_bounded_beside_lifted(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["bench", "map", "--distance-m", "300", "--every-m", "150", "--beams", "16"]
    argv += ["--columns", "64", "--speed", "20", "--resolution", "1", "--resident-mb", "3"]
    assert cli(argv) == 0
    out = capsys.readouterr().out
    assert "lifted RSS MB" in out
    r = last_json(out)
    bounded, lifted = r["bounded"], r["lifted"]
    assert isinstance(bounded, dict)
    assert isinstance(lifted, dict)
    rows = bounded["rows"]
    assert [row["distance_m"] for row in rows] == [150.0, 300.0]
    assert all(row["resident_mb"] <= 3.0 for row in rows)
    assert rows[-1]["stored_tiles"] > 0  # 3 MB hold a 2 x 2 window of 64 m tiles
    assert bounded["far_end_known_pct"] > 50
    assert lifted["rows"][-1]["stored_tiles"] == 0
    assert lifted["rows"][-1]["whole_map_kb"] > rows[-1]["whole_map_kb"]


def test_bench_map_rejects_bad_options(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli(["bench", "map", "--distance-m", "0"]) == 2
    assert "--distance-m must be" in capsys.readouterr().err


def _data() -> Path:
    env = os.environ.get("TRAVMAP_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.mark.data
def test_bench_dem_on_the_airborne_tile(capsys: pytest.CaptureFixture[str]) -> None:
    tile = _data() / "airborne_topography" / "topography.npz"
    if not tile.is_file():
        pytest.skip(f"real data not found at {tile} (set TRAVMAP_DATA)")
    assert cli(["bench", "dem", "--tile", str(tile)]) == 0
    out = capsys.readouterr().out
    r = last_json(out)
    methods = r["methods"]
    assert isinstance(methods, dict)
    ours = methods["ours"]
    assert ours["cells_fitted"] >= 0.99 * int(r["cells_with_points"])  # type: ignore[call-overload]
    assert ours["vs_horn"]["median_deg"] <= 1.0
    if methods["gdaldem"] is None:
        assert "not installed" in str(r["gdaldem"])
    else:  # our numpy Horn is gdaldem's
        assert methods["horn"]["vs_gdaldem"]["median_deg"] <= 0.01
