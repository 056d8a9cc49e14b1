"""``travmap bench projection``: masks -> grid cells for one RealSense-sized frame.

An 848x480 depth frame of flat ground seen from a camera 0.8 m up, pitched
down, with three overlapping material masks, projected by
:func:`workers.friction.project_masks` and by the slow, obvious
:func:`workers.friction.project_masks_reference`. Reports median wall time
of each and the speedup. The scene is analytic, so no data files are needed.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec
from service.cli.bench.common import median_ms
from workers.friction import (
    CameraIntrinsics,
    FrictionObservation,
    FrictionParams,
    project_masks,
    project_masks_reference,
)

__all__ = ["GroundFrame", "add_arguments", "ground_frame", "run"]

# RealSense D455 depth at 848x480 (INTEROP.md: the usual depth mode); focal
# length of its ~87 deg horizontal field of view.
D455_848 = CameraIntrinsics(fx=426.0, fy=426.0, cx=423.5, cy=239.5, width=848, height=480)


def camera_pose(height_m: float, pitch_rad: float) -> npt.NDArray[np.float64]:
    """``T_w_c`` of a camera at (0, 0, height) looking along world +x, pitched down.

    World: x forward, y left, z up. Optical frame: x right, y down, z forward.
    """
    # Columns: the optical axes in world coordinates before pitching.
    level = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    c, s = math.cos(pitch_rad), math.sin(pitch_rad)
    pitch = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # nose down about world y
    T = np.eye(4)
    T[:3, :3] = pitch @ level
    T[:3, 3] = (0.0, 0.0, height_m)
    return T


@dataclass(frozen=True, kw_only=True, slots=True)
class GroundFrame:
    """A synthetic frame: depth (metres) of the plane z = 0, three masks, their confidences."""

    intrinsics: CameraIntrinsics
    T_w_c: npt.NDArray[np.float64]
    depth: npt.NDArray[np.float32]
    masks: npt.NDArray[np.bool_]
    confidences: npt.NDArray[np.float32]


def ground_frame(
    intrinsics: CameraIntrinsics = D455_848,
    *,
    height_m: float = 0.8,
    pitch_rad: float = math.radians(30.0),
) -> GroundFrame:
    """Ray-cast the ground plane z = 0 (depth along the optical axis, 0 = sky)."""
    T = camera_pose(height_m, pitch_rad)
    u = np.arange(intrinsics.width, dtype=np.float64)
    v = np.arange(intrinsics.height, dtype=np.float64)
    rx = ((u - intrinsics.cx) / intrinsics.fx)[None, :]
    ry = ((v - intrinsics.cy) / intrinsics.fy)[:, None]
    R = T[:3, :3]
    # World z of the ray (rx, ry, 1) per unit optical depth; the plane is hit
    # at optical depth z = -height / dz where dz < 0 (looking down).
    dz = R[2, 0] * rx + R[2, 1] * ry + R[2, 2]
    with np.errstate(divide="ignore"):
        z = np.where(dz < 0, -height_m / dz, 0.0)
    h, w = intrinsics.height, intrinsics.width
    masks = np.zeros((3, h, w), dtype=bool)
    masks[0, :, : w // 2] = True  # left half
    masks[1, :, w // 3 :] = True  # right two thirds, overlapping 0
    masks[2, h // 2 :, :] = True  # bottom half, overlapping both
    conf = np.array([0.9, 0.6, 0.75], dtype=np.float32)
    return GroundFrame(
        intrinsics=intrinsics, T_w_c=T, depth=z.astype(np.float32), masks=masks, confidences=conf
    )


def _same(a: FrictionObservation, b: FrictionObservation) -> bool:
    return all(
        np.array_equal(x, y)
        for x, y in (
            (a.cell_i, b.cell_i),
            (a.cell_j, b.cell_j),
            (a.material, b.material),
            (a.pixels, b.pixels),
        )
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--repeat", type=int, default=30, help="timed runs of ours (default 30)")
    parser.add_argument(
        "--reference-repeat", type=int, default=3, help="timed runs of the reference (default 3)"
    )
    parser.add_argument("--warmup", type=int, default=2, help="untimed runs first (default 2)")
    parser.add_argument(
        "--pixel-stride", type=int, default=1, help="project every n-th pixel (default 1: all)"
    )


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Time both projections of one synthetic 848x480 frame; the dict is the JSON result."""
    frame = ground_frame()
    spec = GridSpec(origin_x=-50.0, origin_y=-50.0, resolution=0.25, width=400, height=400)
    params = FrictionParams(pixel_stride=args.pixel_stride)

    def ours() -> FrictionObservation:
        return project_masks(
            frame.masks, frame.confidences, frame.depth, frame.intrinsics, frame.T_w_c, spec, params
        )

    def reference() -> FrictionObservation:
        return project_masks_reference(
            frame.masks, frame.confidences, frame.depth, frame.intrinsics, frame.T_w_c, spec, params
        )

    ours_ms = median_ms(ours, repeat=args.repeat, warmup=args.warmup)
    ref_ms = median_ms(reference, repeat=args.reference_repeat, warmup=0)
    obs = ours()
    return {
        "pixels": int(frame.depth[:: args.pixel_stride, :: args.pixel_stride].size),
        "masks": int(frame.masks.shape[0]),
        "ours_ms_median": round(ours_ms, 3),
        "reference_ms_median": round(ref_ms, 3),
        "speedup_vs_reference": round(ref_ms / ours_ms, 1),
        "cells": obs.size,
        "agrees_with_reference": _same(obs, reference()),
    }
