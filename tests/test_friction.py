"""Friction projection (eqs. 4-6), occupancy (eq. 7) and fusion (eqs. 8-10)."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.grid import GridSpec
from workers.friction import (
    CameraIntrinsics,
    FrictionObservation,
    FrictionParams,
    backproject,
    depth_edges,
    depth_to_metres,
    friction_mu,
    friction_occupancy,
    fuse_confidence,
    fuse_friction,
    fuse_value,
    project_masks,
    project_masks_reference,
)
from workers.grid import Window

Project = Callable[..., FrictionObservation]
IMPLS: list[Project] = [project_masks, project_masks_reference]
IMPL_IDS = ["fast", "reference"]


def data_dir() -> Path:
    env = os.environ.get("TRAVMAP_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


# ---------------------------------------------------------------- a camera looking straight down
#
# 100 x 100 pixels, fx = fy = 100, principal point at (49.5, 49.5), 2 m above
# the ground: a pixel spans 2 / 100 = 0.02 m and pixel centres sit at
# x = (u - 49.5) * 0.02 = -0.99, -0.97, ..., 0.99 m. With 0.2 m cells from
# -1 m, pixel u lands in cell u // 10 (centres are 0.01 m inside the cell
# edges, far from any rounding), so every cell of the 10 x 10 block below the
# camera gets exactly 10 x 10 = 100 pixels.

DOWN = CameraIntrinsics(fx=100.0, fy=100.0, cx=49.5, cy=49.5, width=100, height=100)
HEIGHT = 2.0
SPEC = GridSpec(origin_x=-1.0, origin_y=-1.0, resolution=0.2, width=10, height=10)


def down_pose(x: float = 0.0, y: float = 0.0) -> npt.NDArray[np.float64]:
    """Optical x = world x, optical y = world -y, optical z = world -z (looking down)."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (x, y, HEIGHT)
    return T


def flat_depth() -> npt.NDArray[np.float32]:
    return np.full((DOWN.height, DOWN.width), HEIGHT, dtype=np.float32)


def as_dict(obs: FrictionObservation) -> dict[tuple[int, int], tuple[int, int, float]]:
    return {
        (int(i), int(j)): (int(k), int(n), float(c))
        for i, j, k, n, c in zip(
            obs.cell_i, obs.cell_j, obs.material, obs.pixels, obs.confidence, strict=True
        )
    }


# ---------------------------------------------------------------- eq. 7


def test_friction_occupancy_eq7_values() -> None:
    # O = 1 + 99 mu / 1.5: mu 0 -> 1, 0.75 -> 1 + 49.5 = 50.5, 1.5 -> 100.
    assert friction_occupancy(np.array([0.0, 0.75, 1.5])).tolist() == [1.0, 50.5, 100.0]
    # Clipped to [0, mu_max]; NaN stays NaN.
    out = friction_occupancy(np.array([-1.0, 3.0, np.nan]))
    assert out[:2].tolist() == [1.0, 100.0]
    assert math.isnan(out[2])
    # Another mu_max: mu 0.5 of 1.0 -> 1 + 49.5.
    assert float(friction_occupancy(0.5, 1.0)) == pytest.approx(50.5)


@given(st.floats(0.0, 1.5))
def test_friction_mu_inverts_eq7(mu: float) -> None:
    assert float(friction_mu(friction_occupancy(mu))) == pytest.approx(mu, abs=1e-12)


# ---------------------------------------------------------------- eqs. 8-10


def test_fuse_value_eq8_eq9_hand_case() -> None:
    # c_old = 0.6, c_new = 0.8: w = 0.36 / (0.36 + 0.64) = 0.36;
    # O = 0.36 * 20 + 0.64 * 70 = 7.2 + 44.8 = 52.0.
    assert float(fuse_value(20.0, 0.6, 70.0, 0.8)) == pytest.approx(52.0)
    # Equal confidences: w = 1/2, the mean.
    assert float(fuse_value(10.0, 0.7, 30.0, 0.7)) == pytest.approx(20.0)
    # An unknown cell takes the new value.
    assert float(fuse_value(np.nan, np.nan, 42.0, 0.3)) == 42.0


def test_fuse_confidence_eq10_hand_case() -> None:
    # 0.6 * 0.8 = 0.48; (1 - 0.6)(1 - 0.8) = 0.08; 0.48 / 0.56 = 0.857142...
    assert float(fuse_confidence(0.6, 0.8)) == pytest.approx(0.48 / 0.56)
    # 0.5 is the neutral element of Bayes' rule.
    assert float(fuse_confidence(0.5, 0.3)) == pytest.approx(0.3)
    # Clamped: 0.98 * 0.98 / (0.9604 + 0.0004) = 0.99958 -> 1 - eps = 0.98.
    assert float(fuse_confidence(0.999, 1.0)) == pytest.approx(0.98)
    # Inputs clamped too: c_new = 0 acts as eps = 0.02:
    # 0.5 * 0.02 / (0.01 + 0.5 * 0.98) = 0.02.
    assert float(fuse_confidence(0.5, 0.0)) == pytest.approx(0.02)
    # Unknown old: the clamped new.
    assert float(fuse_confidence(np.nan, 1.0)) == pytest.approx(0.98)


@given(st.floats(0.0, 1.0), st.floats(0.0, 1.0), st.floats(0.001, 0.49))
def test_fuse_confidence_is_commutative_and_clamped(a: float, b: float, eps: float) -> None:
    ab = float(fuse_confidence(a, b, eps))
    assert ab == float(fuse_confidence(b, a, eps))
    assert eps <= ab <= 1.0 - eps


def _layers(shape: tuple[int, int]) -> tuple[npt.NDArray[np.float32], ...]:
    return (
        np.full(shape, np.nan, np.float32),
        np.full(shape, np.nan, np.float32),
    )


def test_fuse_friction_unknown_and_known_cells() -> None:
    fo, fc = _layers((4, 4))
    mat = np.full((4, 4), -1, np.int16)
    ft = np.full((4, 4), np.nan, np.float64)
    # Cell (1, 1) known: O = 20, c = 0.6, material 7. Cell (2, 3) unknown.
    fo[1, 1], fc[1, 1], mat[1, 1], ft[1, 1] = 20.0, 0.6, 7, 1.0
    obs = FrictionObservation(
        cell_i=np.array([1, 2]),
        cell_j=np.array([1, 3]),
        material=np.array([1, 0]),
        confidence=np.array([0.8, 0.5], np.float32),
        pixels=np.array([30, 12], np.int32),
        window=Window(1, 3, 1, 4),
        n_masks=2,
    )
    # Mask 1 has mu = 1.0455 -> O = 1 + 99 * 1.0455 / 1.5 = 70.0 (to 1e-3);
    # mask 0 has mu = 0.3 -> O = 1 + 19.8 = 20.8.
    mu_of = [0.3, 69.0 / 99.0 * 1.5]
    w = fuse_friction(fo, fc, mat, ft, obs, mu_of, [4, 9], 5.0, FrictionParams())
    assert w == Window(1, 3, 1, 4)
    # Known: w = 0.36, O = 0.36 * 20 + 0.64 * 70 = 52; c = 0.48 / 0.56.
    assert fo[1, 1] == pytest.approx(52.0, abs=1e-4)
    assert fc[1, 1] == pytest.approx(0.48 / 0.56, abs=1e-6)
    assert mat[1, 1] == 9  # c_new 0.8 >= c_old 0.6: the new material dominates
    # Unknown: takes the new value and confidence as they are.
    assert fo[2, 3] == pytest.approx(20.8, abs=1e-5)
    assert fc[2, 3] == pytest.approx(0.5)
    assert mat[2, 3] == 4
    assert ft[1, 1] == ft[2, 3] == 5.0
    # Nothing else was touched.
    untouched = np.ones((4, 4), bool)
    untouched[1, 1] = untouched[2, 3] = False
    assert np.isnan(fo[untouched]).all()
    assert (mat[untouched] == -1).all()


def test_fuse_friction_keeps_material_of_the_more_confident_side() -> None:
    fo, fc = _layers((1, 1))
    mat = np.full((1, 1), 3, np.int16)
    ft = np.zeros((1, 1))
    fo[0, 0], fc[0, 0] = 50.0, 0.9
    obs = FrictionObservation(
        cell_i=np.array([0]),
        cell_j=np.array([0]),
        material=np.array([0]),
        confidence=np.array([0.4], np.float32),
        pixels=np.array([5], np.int32),
        window=Window(0, 1, 0, 1),
        n_masks=1,
    )
    fuse_friction(fo, fc, mat, ft, obs, [1.5], [8], 1.0, FrictionParams())
    assert mat[0, 0] == 3
    # w = 0.81 / (0.81 + 0.16) = 0.835; O = 0.835 * 50 + 0.165 * 100 = 58.25.
    assert fo[0, 0] == pytest.approx(0.81 / 0.97 * 50 + 0.16 / 0.97 * 100, abs=1e-4)


def test_fuse_friction_rejects_bad_inputs() -> None:
    fo, fc = _layers((2, 2))
    mat = np.full((2, 2), -1, np.int16)
    ft = np.zeros((2, 2))
    obs = FrictionObservation.empty(2)
    with pytest.raises(ValueError, match="one entry per mask"):
        fuse_friction(fo, fc, mat, ft, obs, [0.5], [0, 1], 0.0)
    with pytest.raises(ValueError, match="mu_of"):
        fuse_friction(fo, fc, mat, ft, obs, [0.5, 2.0], [0, 1], 0.0)
    with pytest.raises(ValueError, match="fric_t"):
        fuse_friction(fo, fc, mat, np.zeros((3, 3)), obs, [0.5, 0.5], [0, 1], 0.0)
    assert fuse_friction(fo, fc, mat, ft, obs, [0.5, 0.5], [0, 1], 0.0).empty


# ---------------------------------------------------------------- parameters


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"mu_max": 0.0}, "mu_max"),
        ({"d_max": math.inf}, "d_max"),
        ({"conf_eps": 0.5}, "conf_eps"),
        ({"pixel_stride": 0}, "pixel_stride"),
        ({"min_pixels": 1.5}, "min_pixels"),
    ],
)
def test_friction_params_name_the_bad_field(kwargs: dict[str, float], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        FrictionParams(**kwargs)  # type: ignore[arg-type]


def test_intrinsics_validation_and_matrix_round_trip() -> None:
    with pytest.raises(ValueError, match="fx"):
        CameraIntrinsics(fx=0.0, fy=1.0, cx=0.0, cy=0.0, width=2, height=2)
    with pytest.raises(ValueError, match="cy"):
        CameraIntrinsics(fx=1.0, fy=1.0, cx=0.0, cy=math.nan, width=2, height=2)
    with pytest.raises(ValueError, match="width"):
        CameraIntrinsics(fx=1.0, fy=1.0, cx=0.0, cy=0.0, width=0, height=2)
    again = CameraIntrinsics.from_matrix(DOWN.matrix, DOWN.width, DOWN.height)
    assert again == DOWN
    with pytest.raises(ValueError, match="column-major"):
        CameraIntrinsics.from_matrix(DOWN.matrix.T, 100, 100)


# ---------------------------------------------------------------- projection


@pytest.mark.parametrize("project", IMPLS, ids=IMPL_IDS)
def test_flat_ground_lands_on_the_analytic_cells(project: Project) -> None:
    masks = np.zeros((2, 100, 100), bool)
    masks[0, :, :50] = True  # u < 50 -> cells j < 5
    masks[1, :, 50:] = True
    obs = project(masks, np.array([0.9, 0.7]), flat_depth(), DOWN, down_pose(), SPEC)
    got = as_dict(obs)
    expected = {(i, j): (0 if j < 5 else 1, 100) for i in range(10) for j in range(10)}
    assert {c: (k, n) for c, (k, n, _) in got.items()} == expected
    assert obs.window == Window(0, 10, 0, 10)
    assert obs.confidence[obs.material == 1].tolist() == [pytest.approx(0.7)] * 50
    # The points themselves lie on the ground, z = 0.
    pts, _, _ = backproject(flat_depth(), DOWN)
    T = down_pose()
    world = pts @ T[:3, :3].T + T[:3, 3]
    assert np.abs(world[:, 2]).max() < 1e-9


@pytest.mark.parametrize("project", IMPLS, ids=IMPL_IDS)
def test_camera_offset_moves_the_cells(project: Project) -> None:
    spec = GridSpec(origin_x=-1.0, origin_y=-1.0, resolution=0.2, width=30, height=30)
    masks = np.ones((1, 100, 100), bool)
    # 2.0 m in x and 0.4 m in y are 10 and 2 cells.
    obs = project(masks, np.array([0.5]), flat_depth(), DOWN, down_pose(2.0, 0.4), spec)
    assert obs.window == Window(2, 12, 10, 20)
    assert set(obs.pixels.tolist()) == {100}


@pytest.mark.parametrize("project", IMPLS, ids=IMPL_IDS)
def test_overlap_goes_to_the_more_confident_mask(project: Project) -> None:
    masks = np.zeros((2, 100, 100), bool)
    masks[0] = True  # everywhere
    masks[1, :, :50] = True  # left half too
    obs = project(masks, np.array([0.4, 0.8]), flat_depth(), DOWN, down_pose(), SPEC)
    got = as_dict(obs)
    assert all(k == (1 if j < 5 else 0) for (_, j), (k, _, _) in got.items())
    # Confidences swapped: mask 0 wins every pixel of the overlap.
    obs = project(masks, np.array([0.8, 0.4]), flat_depth(), DOWN, down_pose(), SPEC)
    assert set(obs.material.tolist()) == {0}
    # Equal confidences: the lower index wins the pixel.
    obs = project(masks, np.array([0.5, 0.5]), flat_depth(), DOWN, down_pose(), SPEC)
    assert set(obs.material.tolist()) == {0}


@pytest.mark.parametrize("project", IMPLS, ids=IMPL_IDS)
def test_cell_majority_and_its_tie_rule(project: Project) -> None:
    masks = np.zeros((2, 100, 100), bool)
    # Cell column j = 0 spans u = 0..9: 3 columns of mask 0, 7 of mask 1.
    masks[0, :, 0:3] = True
    masks[1, :, 3:10] = True
    # Cell column j = 1 (u = 10..19): 5 and 5, a tie.
    masks[0, :, 10:15] = True
    masks[1, :, 15:20] = True
    obs = project(masks, np.array([0.9, 0.3]), flat_depth(), DOWN, down_pose(), SPEC)
    got = as_dict(obs)
    assert got[(0, 0)][:2] == (1, 70)  # most pixels, though less confident
    assert got[(0, 1)][:2] == (0, 50)  # tie: the more confident mask
    obs = project(masks, np.array([0.3, 0.9]), flat_depth(), DOWN, down_pose(), SPEC)
    assert as_dict(obs)[(0, 1)][:2] == (1, 50)


@pytest.mark.parametrize("project", IMPLS, ids=IMPL_IDS)
def test_depth_limits_and_no_return(project: Project) -> None:
    depth = flat_depth()
    depth[:, :20] = 0.0  # no return
    depth[:, 20:40] = np.nan  # no return (ROS 32FC1)
    depth[:, 40:60] = 10.0  # at d_max: excluded (0 < z < d_max)
    masks = np.ones((1, 100, 100), bool)
    obs = project(masks, np.array([0.5]), depth, DOWN, down_pose(), SPEC)
    assert obs.pixels.sum() == 100 * 40
    assert obs.cell_j.min() == 6
    # A larger d_max takes the 10 m pixels too (they land farther out).
    wide = GridSpec(origin_x=-10.0, origin_y=-10.0, resolution=0.2, width=100, height=100)
    params = FrictionParams(d_max=10.5)
    assert project(masks, [0.5], depth, DOWN, down_pose(), wide, params).pixels.sum() == 100 * 60
    # All zero depth: an empty observation, not an error.
    empty = project(masks, [0.5], np.zeros_like(depth), DOWN, down_pose(), SPEC)
    assert empty.size == 0
    assert empty.window.empty


@pytest.mark.parametrize("project", IMPLS, ids=IMPL_IDS)
def test_points_outside_the_grid_are_dropped(project: Project) -> None:
    small = GridSpec(origin_x=0.0, origin_y=0.0, resolution=0.2, width=3, height=100)
    masks = np.ones((1, 100, 100), bool)
    obs = project(masks, [0.5], flat_depth(), DOWN, down_pose(), small)
    assert set(obs.cell_j.tolist()) == {0, 1, 2}
    assert obs.cell_i.max() < 5  # world y < 1 m
    # x in [0, 0.6) is u = 50..79; y in [0, 20) is v <= 49: 30 x 50 pixels.
    assert obs.pixels.sum() == 30 * 50


def test_stride_and_min_pixels() -> None:
    masks = np.ones((1, 100, 100), bool)
    conf = [0.5]
    strided = project_masks(
        masks, conf, flat_depth(), DOWN, down_pose(), SPEC, FrictionParams(pixel_stride=2)
    )
    # Every other row and column: 5 x 5 pixels per cell.
    assert set(strided.pixels.tolist()) == {25}
    ref = project_masks_reference(
        masks, conf, flat_depth(), DOWN, down_pose(), SPEC, FrictionParams(pixel_stride=2)
    )
    assert as_dict(strided) == as_dict(ref)
    sparse = np.zeros((1, 100, 100), bool)
    sparse[0, :5, :] = True  # 5 pixel rows: 50 pixels in the cells of row i = 9
    sparse[0, 10, :] = True  # 1 pixel row: 10 pixels in the cells of row i = 8
    kept = project_masks(
        sparse, conf, flat_depth(), DOWN, down_pose(), SPEC, FrictionParams(min_pixels=20)
    )
    assert set(kept.cell_i.tolist()) == {9}


BAD_T = np.eye(4)
BAD_T[0, 3] = np.nan
INF_T = np.eye(4)
INF_T[2, 2] = np.inf
SCALED_T = np.diag([2.0, 2.0, 2.0, 1.0])


@pytest.mark.parametrize("project", IMPLS, ids=IMPL_IDS)
@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"T_w_c": BAD_T}, "non-finite"),
        ({"T_w_c": INF_T}, "non-finite"),
        ({"T_w_c": SCALED_T}, "rigid"),
        ({"T_w_c": np.eye(3)}, "4x4"),
        ({"depth": np.full((100, 100), -1.0, np.float32)}, "negative"),
        ({"depth": np.full((100, 100), np.inf, np.float32)}, "infinite"),
        ({"depth": np.full((100, 100), 2000, np.uint16)}, "depth_to_metres"),
        ({"depth": np.full((50, 100), 2.0, np.float32)}, "intrinsics"),
        ({"masks": np.ones((1, 100, 99), bool)}, "masks"),
        ({"masks": np.ones((1, 100, 100), np.uint8)}, "bool"),
        ({"confidences": [1.5]}, r"\[0, 1\]"),
        ({"confidences": [np.nan]}, r"\[0, 1\]"),
        ({"confidences": [0.5, 0.5]}, "one per mask"),
    ],
)
def test_bad_input_raises(project: Project, change: dict[str, object], match: str) -> None:
    args: dict[str, object] = {
        "masks": np.ones((1, 100, 100), bool),
        "confidences": [0.5],
        "depth": flat_depth(),
        "intrinsics": DOWN,
        "T_w_c": down_pose(),
        "spec": SPEC,
    }
    args.update(change)
    with pytest.raises(ValueError, match=match):
        project(**args)


def test_depth_to_metres() -> None:
    assert depth_to_metres(np.array([0, 5000, 12500], np.uint16), 5000).tolist() == [0, 1, 2.5]
    with pytest.raises(ValueError, match="integer"):
        depth_to_metres(np.array([1.0]), 5000)


# ---------------------------------------------------------------- fast vs reference


def _rotation(yaw: float, pitch: float, roll: float) -> npt.NDArray[np.float64]:
    cy, sy, cp, sp, cr, sr = (
        math.cos(yaw),
        math.sin(yaw),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(roll),
        math.sin(roll),
    )
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    yaw=st.floats(-math.pi, math.pi),
    pitch=st.floats(-1.5, 1.5),
    roll=st.floats(-math.pi, math.pi),
    res=st.sampled_from([0.05, 0.1, 0.25]),
    stride=st.integers(1, 3),
    k=st.integers(1, 4),
)
def test_fast_agrees_with_reference(
    *, seed: int, yaw: float, pitch: float, roll: float, res: float, stride: int, k: int
) -> None:
    """Tolerance: identical, except that pixels whose world point falls within
    ~1e-12 m of a cell edge may land in the neighbouring cell (the two paths
    round differently); at most 1 pixel in 1000 may move."""
    rng = np.random.default_rng(seed)
    intr = CameraIntrinsics(fx=60.0, fy=55.0, cx=31.5, cy=23.5, width=64, height=48)
    depth = rng.uniform(0.2, 12.0, (48, 64)).astype(np.float32)
    depth[rng.random((48, 64)) < 0.1] = 0.0
    depth[rng.random((48, 64)) < 0.05] = np.nan
    masks = rng.random((k, 48, 64)) < 0.5
    conf = rng.choice([0.3, 0.5, 0.5, 0.9], size=k)  # repeats exercise the tie rules
    T = np.eye(4)
    T[:3, :3] = _rotation(yaw, pitch, roll)
    T[:3, 3] = rng.uniform(-3, 3, 3)
    spec = GridSpec(
        origin_x=-8.0, origin_y=-7.0, resolution=res, width=round(14 / res), height=round(15 / res)
    )
    params = FrictionParams(pixel_stride=stride)
    fast = as_dict(project_masks(masks, conf, depth, intr, T, spec, params))
    ref = as_dict(project_masks_reference(masks, conf, depth, intr, T, spec, params))
    moved = sum(
        abs(fast.get(c, (0, 0, 0.0))[1] - ref.get(c, (0, 0, 0.0))[1])
        for c in fast.keys() | ref.keys()
    )
    total = sum(v[1] for v in ref.values())
    assert moved <= max(2, total // 1000)
    same = [c for c in fast.keys() & ref.keys() if fast[c][1] == ref[c][1]]
    assert all(fast[c] == ref[c] for c in same)


# ---------------------------------------------------------------- real data


@pytest.mark.data
def test_tum_rgbd_frame_projects() -> None:
    import cv2

    folder = data_dir() / "tum_rgbd"
    if not (folder / "TUM_depth.png").exists():
        pytest.skip(f"TUM RGB-D frame not found under {folder} (set TRAVMAP_DATA)")
    meta = json.loads((folder / "camera_primesense.json").read_text())
    # Open3D stores the matrix column-major.
    K = np.asarray(meta["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T
    intr = CameraIntrinsics.from_matrix(K, meta["width"], meta["height"])
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (525.0, 525.0, 319.5, 239.5)
    raw = cv2.imread(str(folder / "TUM_depth.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    depth = depth_to_metres(raw, 5000.0)  # 5000 units per metre

    pts, _, _ = backproject(depth, intr)
    valid = int(np.count_nonzero((depth > 0) & (depth < 10.0)))
    assert pts.shape == (valid, 3)
    assert valid > 0.5 * depth.size
    # An indoor scene: returns between ~1.4 m and ~9.4 m.
    assert 1.0 < pts[:, 2].min() < 2.0
    assert 5.0 < pts[:, 2].max() < 10.0

    # Identity pose: the grid lies in the camera's x-y plane; +-8 m holds every point.
    spec = GridSpec(origin_x=-8.0, origin_y=-8.0, resolution=0.25, width=64, height=64)
    mask = np.ones((1, *depth.shape), bool)
    obs = project_masks(mask, [0.8], depth, intr, np.eye(4), spec)
    assert obs.size > 100
    assert int(obs.pixels.sum()) == valid
    ref = project_masks_reference(
        mask, [0.8], depth, intr, np.eye(4), spec, FrictionParams(pixel_stride=2)
    )
    fast = project_masks(mask, [0.8], depth, intr, np.eye(4), spec, FrictionParams(pixel_stride=2))
    assert as_dict(fast) == as_dict(ref)


@pytest.mark.parametrize("project", IMPLS, ids=IMPL_IDS)
def test_points_off_the_mapped_surface_are_dropped(project: Project) -> None:
    # The LiDAR says cells j >= 7 have their surface 0.5 m up (a box top) and
    # knows nothing of row 0: ground pixels (z = 0) there are not on it.
    surface = np.zeros(SPEC.shape, np.float32)
    surface[:, 7:] = 0.5
    surface[0, :] = np.nan
    masks = np.ones((1, 100, 100), bool)
    obs = project(masks, np.array([0.9]), flat_depth(), DOWN, down_pose(), SPEC, surface_z=surface)
    got = as_dict(obs)
    assert all(j < 7 or i == 0 for i, j in got)
    assert (0, 9) in got  # unknown surface: kept
    assert (5, 3) in got
    assert len(got) == 10 * 7 + 3
    # Within the tolerance the surface check changes nothing.
    near = np.full(SPEC.shape, 0.08, np.float32)
    obs2 = project(masks, np.array([0.9]), flat_depth(), DOWN, down_pose(), SPEC, surface_z=near)
    assert len(as_dict(obs2)) == 100
    with pytest.raises(ValueError, match="surface_z must have the grid's shape"):
        project(masks, np.array([0.9]), flat_depth(), DOWN, down_pose(), SPEC, surface_z=near[:5])


# ---------------------------------------------------------------- mask bleed at depth edges


def test_depth_edges_mark_occlusion_jumps_not_grazing_ground() -> None:
    # Ground seen at a grazing angle grows ~12 % in depth per row (a 212 x 120
    # camera 0.8 m up, 10 m ahead); an occlusion edge jumps 70 % (a ramp's top
    # at 6 m against the ground at 10 m behind it).
    rows = 10.0 * 1.12 ** np.arange(-5, 5, dtype=np.float64)
    grazing = np.repeat(rows[:, None], 8, axis=1).astype(np.float32)
    assert not depth_edges(grazing, 0.25, 2).any()
    occl = np.full((12, 8), 10.0, np.float32)
    occl[:6] = 6.0  # rows 0-5 the near ramp, rows 6-11 the far ground
    occl[0, 0] = 0.0  # no return: marks nothing
    occl[11, 7] = np.nan
    e = depth_edges(occl, 0.25, 0)
    assert np.flatnonzero(e.any(axis=1)).tolist() == [5, 6]  # both sides of the jump
    e2 = depth_edges(occl, 0.25, 2)
    assert np.flatnonzero(e2.all(axis=1)).tolist() == [3, 4, 5, 6, 7, 8]  # dilated by 2
    assert not e2[0].any()
    assert not e2[11].any()


@pytest.mark.parametrize("project", IMPLS, ids=IMPL_IDS)
def test_a_mask_bleeding_across_an_occlusion_edge_projects_as_the_exact_mask(
    project: Project,
) -> None:
    """A box top 0.8 m up under columns u < 40 (depth 1.2 m), the ground beyond (2 m):
    the box's mask bled 2 px onto the ground (as SAM's and the simulator's do) paints
    the box's material onto ground cells, unless pixels near the depth jump are dropped.
    The snow ramp's mask bled onto the OSB ramp 4 m behind its top that way, and
    that first label stuck (docs/DESIGN.md, "Mask bleed at depth edges")."""
    depth = flat_depth()
    depth[:, :40] = 1.2
    exact = np.zeros((1, 100, 100), bool)
    exact[0, :, :40] = True
    bled = np.zeros((1, 100, 100), bool)
    bled[0, :, :42] = True
    conf = np.array([0.9])
    on = FrictionParams(depth_edge_rel=0.25, depth_edge_px=2)
    off = FrictionParams()
    got = {
        (name, p.depth_edge_rel): as_dict(project(m, conf, depth, DOWN, down_pose(), SPEC, p))
        for name, m in (("exact", exact), ("bled", bled))
        for p in (on, off)
    }
    # Without the filter the bled columns (ground, x = -0.19 and -0.17 m) add pixels
    # to cell column 4 that the box never covered.
    assert got["bled", None] != got["exact", None]
    assert got["bled", 0.25] == got["exact", 0.25]
    # The filter drops only a band at the edge: the box's other cells are all there.
    assert len(got["exact", 0.25]) >= len(got["exact", None]) - 10
