"""`travmap bench projection` and `travmap bench fusion`, run small."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from service.cli.bench import fusion, projection


def parse(module: object, argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)  # type: ignore[attr-defined]
    return parser.parse_args(argv)


def test_projection_bench_keys_and_agreement() -> None:
    args = parse(
        projection,
        ["--repeat", "2", "--reference-repeat", "1", "--warmup", "1", "--pixel-stride", "4"],
    )
    out = projection.run(args)
    assert {
        "pixels",
        "masks",
        "ours_ms_median",
        "reference_ms_median",
        "speedup_vs_reference",
    } <= out.keys()
    assert out["pixels"] == 212 * 120  # 848x480 at stride 4
    assert out["masks"] == 3
    assert out["ours_ms_median"] > 0
    assert out["speedup_vs_reference"] > 1
    assert out["cells"] > 0
    assert out["agrees_with_reference"] is True
    json.dumps(out)


def test_fusion_bench_keys_and_agreement() -> None:
    args = parse(
        fusion, ["--size", "60", "--window", "10", "--repeat", "2", "--reference-repeat", "1"]
    )
    out = fusion.run(args)
    assert {
        "cells",
        "ours_ms_median",
        "reference_ms_median",
        "window_ms_median",
        "window_cells",
        "speedup_vs_reference",
    } <= out.keys()
    assert out["cells"] == 3600
    assert out["window_cells"] == 100
    assert out["window_cells_recomputed"] == 14 * 14
    assert out["agrees_with_reference"] is True
    assert 0 < out["interpolated_pct"] < 100
    json.dumps(out)
    with pytest.raises(ValueError, match="--window"):
        fusion.run(parse(fusion, ["--size", "10", "--window", "20"]))


def test_ground_frame_is_the_plane_z0() -> None:
    frame = projection.ground_frame()
    T = frame.T_w_c
    intr = frame.intrinsics
    v, u = 300, 500  # a pixel below the horizon
    z = float(frame.depth[v, u])
    p_c = np.array([(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z])
    p_w = T[:3, :3] @ p_c + T[:3, 3]
    assert abs(p_w[2]) < 1e-5
    assert p_w[0] > 0  # in front of the camera
    # The camera sits 0.8 m up and looks down 30 deg: the optical axis meets
    # the ground 0.8 / tan(30 deg) = 1.386 m ahead.
    axis = T[:3, :3] @ np.array([0.0, 0.0, 1.0])
    assert axis[2] == pytest.approx(-math.sin(math.radians(30)))
    t = -T[2, 3] / axis[2]
    assert t * axis[0] == pytest.approx(0.8 / math.tan(math.radians(30)))
