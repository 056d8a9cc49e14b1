"""``travmap bench ros2`` runs, prints its table and a JSON last line with sane numbers."""

from __future__ import annotations

import json

import pytest

from service.cli import main


def test_bench_ros2_json(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["bench", "ros2", "--size", "100", "--windows", "10,40", "--repeat", "5",
               "--peer-repeat", "2"])  # fmt: skip
    assert rc == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert "OccupancyGrid 100x100 encode" in out[0]
    r = json.loads(out[-1])
    assert r["same_bytes_as_peers"] is True
    assert r["encode_ours_ms_median"] < r["encode_pure_python_ms_median"]
    small, big = r["windows"]
    # Bytes follow the window: 16x the cells, about 16x the bytes (headers aside).
    assert 10 < big["ros_update_bytes"] / small["ros_update_bytes"] < 17
    # 40x40 of 100x100 is 16 % of the cells: 16 % of the full grid's bytes.
    assert big["trav_window_pct_of_full"] == pytest.approx(16.0, rel=0.1)
    assert big["ros_update_pct_of_full"] == pytest.approx(16.0, rel=0.1)
    # The bytes are those of the message the service sends (its own layer definitions):
    # int8 occupancy and two masks, 3 bytes a cell (the README's 480 kB for 400x400).
    assert r["trav_layers"] == ["assumed", "interpolated", "occupancy"]
    assert 2.9 < r["trav_full_bytes"] / 100**2 < 3.2


def test_bench_ros2_refuses_bad_windows(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "ros2", "--size", "50", "--windows", "80"]) == 2
    assert "window side" in capsys.readouterr().err
