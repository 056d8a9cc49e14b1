"""`travmap bench sam3`, run small: the table, the JSON last line, the agreement."""

from __future__ import annotations

import json

import pytest

from service.cli import main as cli

SMALL = ["--repeat", "2", "--reference-repeat", "1", "--warmup", "1", "--queries", "12"]


def last_json(out: str) -> dict[str, object]:
    return json.loads(out.rstrip("\n").split("\n")[-1])  # type: ignore[no-any-return]


def test_bench_sam3_table_then_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli(["bench", "sam3", *SMALL, "--kept", "2"]) == 0
    out = capsys.readouterr().out
    assert "reference ms" in out
    assert "pre + post" in out
    r = last_json(out)
    assert r["frame"] == "848x480"
    assert r["prompts"] == 3
    assert r["queries"] == 12
    assert r["kept_per_prompt"] == 2
    for key in ("pre_ms", "post_ms", "total_ms", "reference_total_ms", "backend_total_ms"):
        value = r[key]
        assert isinstance(value, float)
        assert value > 0
    assert r["masks_agree_with_reference"] is True
    assert r["confidence_agrees"] is True
    assert r["preprocess_max_abs_diff"] in (0, 1)
    speedup = r["speedup_vs_reference"]
    assert isinstance(speedup, float)
    assert speedup > 1
    assert r["target_ms"] == 15.0


def test_bench_sam3_json_only_and_bad_options(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli(["bench", "sam3", "--json", *SMALL, "--kept", "0"]) == 0
    lines = capsys.readouterr().out.strip().split("\n")
    assert len(lines) == 1
    r = json.loads(lines[0])
    assert r["kept_per_prompt"] == 0
    assert r["mask_pixels_differing"] == 0
    assert cli(["bench", "sam3", "--kept", "13", "--queries", "12"]) == 2
    assert "--kept" in capsys.readouterr().err
