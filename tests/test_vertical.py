"""Vertical-face points: marked next to walls, never on sloped or flat surfaces."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas.grid import GridSpec
from workers.vertical import VerticalFilter, VerticalFilterReference, VerticalParams

SPEC = GridSpec(origin_x=-2.0, origin_y=-2.0, resolution=0.25, width=16, height=16)
IMPLS = [VerticalFilter, VerticalFilterReference]


def _empty() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """zmin, zmax and block layers of an empty map."""
    return (
        np.full(SPEC.shape, np.inf, np.float32),
        np.full(SPEC.shape, -np.inf, np.float32),
        np.full(SPEC.shape, -1, np.int32),
    )


def _wall_scene(rng: np.random.Generator, n: int = 6000) -> tuple[np.ndarray, np.ndarray]:
    """Flat ground, then a 0.8 m box from x = 0 (a cell boundary) whose face looks at -x."""
    ground = np.column_stack([rng.uniform(-2, 0, n), rng.uniform(-2, 2, n), rng.normal(0, 0.01, n)])
    top = np.column_stack(
        [rng.uniform(0, 2, n // 2), rng.uniform(-2, 2, n // 2), 0.8 + rng.normal(0, 0.01, n // 2)]
    )
    wall = np.column_stack(
        [rng.normal(0, 0.01, n // 2), rng.uniform(-2, 2, n // 2), rng.uniform(0, 0.8, n // 2)]
    )
    pts = np.vstack([ground, top, wall])
    truth = np.zeros(len(pts), bool)
    truth[len(ground) + len(top) :] = True
    return pts, truth


@pytest.mark.parametrize("impl", IMPLS)
def test_wall_points_are_marked_and_surfaces_kept(impl: type) -> None:
    pts, wall = _wall_scene(np.random.default_rng(1))
    marked = impl().mark(pts, SPEC, *_empty())
    assert marked[wall].mean() > 0.95
    # The surfaces lose at most the two 5 cm strips beside the face.
    assert not marked[~wall & (np.abs(pts[:, 0]) > 0.10)].any()
    assert marked[~wall].mean() < 0.06


@pytest.mark.parametrize("impl", IMPLS)
def test_memory_catches_a_few_stray_face_points_in_a_later_scan(impl: type) -> None:
    rng = np.random.default_rng(4)
    f = impl()
    zmin, zmax, block = _empty()
    pts, _ = _wall_scene(rng)
    f.mark(pts, SPEC, zmin, zmax, block)
    i, j = SPEC.world_to_cell(pts[:, :2])
    np.minimum.at(zmin, (i, j), pts[:, 2].astype(np.float32))
    np.maximum.at(zmax, (i, j), pts[:, 2].astype(np.float32))
    # Later, from afar: a sparse scan that brings two face returns and a little ground.
    later = np.array(
        [[-0.003, 0.61, 0.55], [0.004, -1.3, 0.3], [-0.6, 0.6, 0.0], [-0.9, 0.2, 0.01]]
    )
    marked = f.mark(later, SPEC, zmin, zmax, block)
    assert marked.tolist() == [True, True, False, False]
    # Without the memory, the same scan looks innocent: no cell of it spans a step.
    assert not impl().mark(later, SPEC, *_empty()).any()


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("slope_deg", [8.86, 16.15, 20.74, 35.0])
def test_sloped_and_flat_surfaces_are_never_marked(impl: type, slope_deg: float) -> None:
    rng = np.random.default_rng(2)
    xy = rng.uniform(-2, 2, (8000, 2))
    z = xy[:, 0] * math.tan(math.radians(slope_deg)) + rng.normal(0, 0.01, len(xy))
    assert not impl().mark(np.column_stack([xy, z]), SPEC, *_empty()).any()


def test_fast_agrees_with_reference_over_scans() -> None:
    rng = np.random.default_rng(3)
    fast, ref = VerticalFilter(), VerticalFilterReference()
    zmin, zmax, block = _empty()
    for _ in range(3):
        pts, _ = _wall_scene(rng, n=1500)
        pts = np.vstack([pts, rng.uniform(-3, 3, (300, 3))])  # some outside the grid, some noise
        a = fast.mark(pts, SPEC, zmin, zmax, block)
        b = ref.mark(pts, SPEC, zmin, zmax)
        assert np.array_equal(a, b)
        i, j = SPEC.world_to_cell(pts[:, :2])
        ok = SPEC.contains(i, j)
        np.minimum.at(zmin, (i[ok], j[ok]), pts[ok, 2].astype(np.float32))
        np.maximum.at(zmax, (i[ok], j[ok]), pts[ok, 2].astype(np.float32))


def test_memory_grows_and_resets_at_its_cap() -> None:
    rng = np.random.default_rng(5)
    pts, wall = _wall_scene(rng)
    small = VerticalFilter(VerticalParams(max_memory=1024))
    zmin, zmax, block = _empty()
    assert small.mark(pts, SPEC, zmin, zmax, block)[wall].mean() > 0.95
    assert 0 < small.remembered <= 1024
    assert (block >= 0).sum() == small.remembered


def test_compact_keeps_only_the_blocks_the_map_still_points_to() -> None:
    """After the map's window slid (issue 11), memory of cells that left is freed:
    the kept blocks are renumbered and the same scan is marked the same way."""
    rng = np.random.default_rng(6)
    pts, wall = _wall_scene(rng)
    f = VerticalFilter()
    zmin, zmax, block = _empty()
    before = f.mark(pts, SPEC, zmin, zmax, block)
    n = f.remembered
    assert n > 10
    lo = f._lo[: f.remembered].copy()
    gone = block.copy()
    half = block.shape[1] // 2
    block[:, :half] = -1  # these cells left for the tile store
    kept = gone[:, half:][gone[:, half:] >= 0]
    f.compact(block)
    assert f.remembered == kept.size < n
    assert sorted(block[block >= 0].tolist()) == list(range(kept.size))  # renumbered 0..k-1
    # Each kept cell's memory moved with it.
    np.testing.assert_array_equal(f._lo[block[:, half:][block[:, half:] >= 0]], lo[kept])
    assert f._lo.shape[0] <= max(1024, 4 * kept.size)  # the pool shrank to fit
    assert f.nbytes == f._lo.nbytes + f._hi.nbytes + f._cnt.nbytes
    again = f.mark(pts, SPEC, zmin, zmax, block)
    assert again[wall].mean() > 0.9
    assert before.shape == again.shape
    with pytest.raises(ValueError, match="int32 layer"):
        f.compact(block.astype(np.int64))


def test_bad_input() -> None:
    f = VerticalFilter()
    with pytest.raises(ValueError, match=r"\(N, 3\+\)"):
        f.mark(np.zeros((4, 2)), SPEC, *_empty())
    with pytest.raises(ValueError, match="grid's shape"):
        f.mark(np.zeros((4, 3)), SPEC, np.zeros((2, 2), np.float32), np.zeros((2, 2), np.float32),
               np.zeros((2, 2), np.int32))  # fmt: skip
    with pytest.raises(ValueError, match="int32 layer"):
        f.mark(np.zeros((4, 3)), SPEC, *_empty()[:2], np.zeros(SPEC.shape, np.int64))
    with pytest.raises(ValueError, match="sub_dz"):
        VerticalParams(sub_dz=0.0)
    assert f.mark(np.zeros((0, 3)), SPEC, *_empty()).shape == (0,)
