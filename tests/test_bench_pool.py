"""`travmap bench pool`, run small, through the real command (last line JSON)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


@pytest.mark.timeout(120)
def test_bench_pool_prints_the_side_by_side_numbers_and_json_last() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "service", "bench", "pool", "--repeat", "5", "--frames", "2"],
        capture_output=True, text=True, timeout=110, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.strip().splitlines()
    out = json.loads(lines[-1])
    table = "\n".join(lines[:-1])
    for row in ("direct call", "through the pool, raw frame", "null server", "JPEG q90"):
        assert row in table
    assert out["frame"] == "848x480"
    assert out["raw_request_bytes"] > 1_221_120  # the rgb8 frame and its envelope
    assert out["jpeg_ratio"] >= 10
    # A segmenter that reads the pixels (nearest material colour): JPEG q90 moves some
    # boundary pixels (IoU 0.994 measured on arena frames, 0.955 on the real TUM frame),
    # so the masks are close, and not identical: this can fail both ways.
    assert 0.985 <= out["seg_iou_jpeg_vs_raw"] < 1.0
    assert 0.94 <= out["tum_iou_jpeg_vs_raw"] < 1.0
    assert out["jpeg_frames_matched"] == out["frames"] == 2
    for k in ("overhead_raw_ms", "overhead_jpeg_ms", "vlm_null_server_ms", "vlm_server_ms"):
        assert out[k] > 0, k
    assert out["pool_raw_ms"] > out["direct_ms"]


def test_bench_pool_rejects_bad_options() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "service", "bench", "pool", "--quality", "0"],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert proc.returncode == 2
    assert "quality" in proc.stderr
