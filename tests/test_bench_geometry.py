"""``travmap bench geometry`` and the bench plumbing (service/bench/__init__, common)."""

from __future__ import annotations

import importlib.util
import json
import math

import numpy as np
import pytest

from service.cli import bench
from service.cli import main as cli
from service.cli.bench.common import jsonable, median_ms, print_json_last, table
from service.cli.bench.geometry import synthetic_scan

KEYS = {
    "points",
    "cells",
    "ours_ms_median",
    "open3d_ms_median",
    "reference_ms_median",
    "speedup_vs_open3d",
    "speedup_vs_reference",
    "ours_cpu_per_wall",
    "open3d_cpu_per_wall",
    "open3d_one_thread_ms_median",
    "speedup_vs_open3d_one_thread",
}
HAS_OPEN3D = importlib.util.find_spec("open3d") is not None
SMALL = [
    "--synthetic",
    "20000",
    "--repeat",
    "2",
    "--warmup",
    "1",
    "--peer-repeat",
    "1",
    "--extent",
    "40",
]


def last_json(out: str) -> dict[str, object]:
    lines = out.rstrip("\n").split("\n")
    result: dict[str, object] = json.loads(lines[-1])
    return result


def test_bench_geometry_prints_a_table_then_json_last(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli(["bench", "geometry", *SMALL]) == 0
    out = capsys.readouterr().out
    r = last_json(out)
    assert r.keys() >= KEYS
    rings, columns = 128, round(20000 / 128)
    assert r["points"] == rings * columns
    cells, ours, speedup = r["cells"], r["ours_ms_median"], r["speedup_vs_reference"]
    assert isinstance(cells, int)
    assert cells > 1000
    assert isinstance(ours, float)
    assert ours > 0
    ours_cpu = r["ours_cpu_per_wall"]
    assert isinstance(ours_cpu, float)
    assert ours_cpu < 1.3  # one thread
    assert isinstance(speedup, float)
    assert speedup > 1
    assert r["agrees_with_reference"] is True
    if HAS_OPEN3D:
        peer = r["open3d_ms_median"]
        assert isinstance(peer, float)
        assert peer > 0
        assert isinstance(r["speedup_vs_open3d"], float)
        # Open3D as users get it (all cores: it ignores OMP_NUM_THREADS),
        # and beside it on one thread, as ours runs.
        every, one = r["open3d_cpu_per_wall"], r["open3d_one_thread_cpu_per_wall"]
        assert isinstance(one, float)
        assert isinstance(every, float)
        assert one < 1.3
        assert isinstance(r["open3d_one_thread_ms_median"], float)
        assert isinstance(r["speedup_vs_open3d_one_thread"], float)
        assert "1 thread" in out
        assert f"all {r['cores']} cores" in out
        assert f"peer: Open3D {importlib.import_module('open3d').__version__}" in out
    else:
        assert r["open3d_ms_median"] is None
        assert r["speedup_vs_open3d"] is None
        # An empty peer column says why, and how to fill it.
        assert "peer: Open3D not installed (make bench, or pip install -e '.[bench]')" in out
    assert "ours: accumulate + fit" in out
    assert "synthetic" in out


def test_bench_geometry_json_only_without_the_peer(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli(["bench", "geometry", "--json", "--no-peer", *SMALL]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    r = last_json(out)
    assert r["open3d_ms_median"] is None
    assert r["speedup_vs_open3d"] is None
    assert r["peer"] == "skipped (--no-peer)"


def test_bench_bad_options_and_missing_modules(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    assert cli(["bench", "geometry", "--repeat", "0", "--synthetic", "200"]) == 2
    assert "--repeat must be >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        cli(["bench", "geometry", "--no-such-option"])
    assert exc.value.code == 2
    capsys.readouterr()
    monkeypatch.setitem(bench.BENCHES, "nosuch", "a benchmark nobody wrote")
    assert cli(["bench", "nosuch"]) == 2
    assert "not available" in capsys.readouterr().err
    assert cli(["bench"]) == 2
    assert "choose a benchmark" in capsys.readouterr().err


def test_synthetic_scan_sees_ground_ramp_and_wall() -> None:
    pts = synthetic_scan(128 * 512)
    assert pts.shape == (128 * 512, 3)
    assert pts.dtype == np.float32
    r = np.hypot(pts[:, 0], pts[:, 1])
    ground = pts[(r < 7.5) & (pts[:, 2] < -1.0)]
    assert np.median(ground[:, 2]) == pytest.approx(-1.7, abs=0.02)
    assert r.max() == pytest.approx(30.0, abs=0.1)  # the wall
    az = np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))
    on_ramp = (az > 1) & (az < 29) & (r > 9) & (r < 13)
    assert (pts[on_ramp, 2] > -1.7 + 0.2).all()
    with pytest.raises(ValueError, match="at least 128"):
        synthetic_scan(10)


def test_median_ms_excludes_warmup_and_runs_setup_each_time() -> None:
    calls: list[str] = []
    ms = median_ms(
        lambda: calls.append("run"), repeat=3, warmup=2, setup=lambda: calls.append("setup")
    )
    assert calls == ["setup", "run"] * 5
    assert 0 <= ms < 50
    with pytest.raises(ValueError, match="repeat must be >= 1"):
        median_ms(lambda: None, repeat=0)


def test_json_last_line_has_no_nan(capsys: pytest.CaptureFixture[str]) -> None:
    print_json_last({"a": math.nan, "b": [1.5, math.inf], "c": (1, 2), "d": None})
    assert capsys.readouterr().out == '{"a": null, "b": [1.5, null], "c": [1, 2], "d": null}\n'
    assert jsonable({"x": {"y": math.nan}}) == {"x": {"y": None}}


def test_table_aligns_columns() -> None:
    text = table([("ours", "1.000"), ("reference", "900.0")], header=("", "ms"))
    assert text.split("\n") == [
        "              ms",
        "---------  -----",
        "ours       1.000",
        "reference  900.0",
    ]
