"""The physical ground truth (workers/sim/steps.py, workers/sim/ground_truth.py).

Hand-made scenes with answers worked out on paper: a wedge's faces are
lethal where they are higher than the step limit, its surface keeps the
paper's equations; a 0.1 m kerb is passable and a 0.3 m one is not; a
rotated ramp's lethal cells follow its faces. Then the paper arena.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from schemas.grid import GridSpec
from workers.sim.ground_truth import (
    DEFAULT_STEP_LIMIT_M,
    LETHAL,
    UNKNOWN,
    ground_truth,
    physical_truth,
    trav_occupancy,
)
from workers.sim.scene import Scene, paper_arena, parse_scene
from workers.sim.steps import step_cells, step_faces
from workers.sim.terrain import NO_RAMP


def _scene(ramps: list[dict[str, Any]], bounds: tuple[tuple[float, float], ...]) -> Scene:
    return parse_scene({
        "name": "hand-made",
        "resolution": 0.25,
        "bounds": [list(bounds[0]), list(bounds[1])],
        "ground": {"material": "concrete"},
        "materials": {"concrete": {"friction": 0.75}, "rubber": {"friction": 0.8}},
        "ramps": ramps,
        "trajectory": {"speed": 0.5, "sensor_height": 0.8, "waypoints": [[0.5, 0.5], [1.0, 0.5]]},
    })  # fmt: skip


def _wedge(center: tuple[float, float], length: float, width: float, **kw: Any) -> dict[str, Any]:
    return {"center": list(center), "length": length, "width": width, "yaw_deg": 0.0,
            "slope_deg": 20.0, "material": "rubber"} | kw  # fmt: skip


def _cells(rows: range | list[int], cols: range | list[int]) -> set[tuple[int, int]]:
    return {(i, j) for i in rows for j in cols}


def _lethal(mask: np.ndarray) -> set[tuple[int, int]]:
    return {(int(i), int(j)) for i, j in np.argwhere(mask)}


def test_a_single_wedge_faces_lethal_surface_by_the_equations() -> None:
    """A 3 x 1.5 m, 20 deg wedge on x 1.5..4.5, y 1.25..2.75 (cell edges), 0.25 m cells.

    Worked out by hand: the sides (y = 1.25, 2.75: rows 4|5 and 10|11) are
    higher than 0.15 m beyond x = 1.5 + 0.15 / tan 20 = 1.912 m, which lies in
    column 7 (1.75..2.0); they end at the high end, x = 4.5, a cell edge, so
    column 18 touches them. The high end (x = 4.5: columns 17|18) is 1.09 m
    along all of y 1.25..2.75, corners included (rows 4..11). The low end
    has height 0: no face.
    """
    scene = _scene([_wedge((3.0, 2.0), 3.0, 1.5)], ((0.0, 0.0), (6.0, 4.0)))
    gt = ground_truth(scene)
    expected = _cells([4, 5, 10, 11], range(7, 19)) | _cells(range(4, 12), [17, 18])
    assert _lethal(gt.step) == expected
    phys = physical_truth(scene)
    assert (phys[gt.step] == LETHAL).all()
    # Off the faces the paper's equations hold: the ramp's own O_trav on its top...
    top = (gt.ramp == 0) & ~gt.step
    assert top.sum() == 12 * 6 - len(expected & _cells(range(5, 11), range(6, 18)))
    np.testing.assert_allclose(phys[top], trav_occupancy(0.8, math.radians(20.0)), atol=1e-12)
    # ... and flat concrete, 100 (1 - 0.75) = 25, everywhere else.
    np.testing.assert_allclose(phys[(gt.ramp == NO_RAMP) & ~gt.step], 25.0, atol=1e-12)
    # The paper's truth is unchanged by all this: 25 next to the faces.
    assert gt.trav[4, 10] == pytest.approx(25.0)


def test_the_step_limit_is_a_parameter() -> None:
    scene = _scene([_wedge((3.0, 2.0), 3.0, 1.5)], ((0.0, 0.0), (6.0, 4.0)))
    h = 3.0 * math.tan(math.radians(20.0))  # 1.092 m high end
    # A robot that climbs 1.1 m steps sees no face: the physical truth is the paper's.
    np.testing.assert_array_equal(physical_truth(scene, step_limit_m=1.1), ground_truth(scene).trav)
    # Just below the high end only it remains (plus the sides' last sliver, in the same cells).
    just = ground_truth(scene, step_limit_m=h - 0.01)
    assert _lethal(just.step) == _cells(range(4, 12), [17, 18])
    # Exactly the high end's height: still passable (the rule is "higher than").
    assert not ground_truth(scene, step_limit_m=h).step.any()
    with pytest.raises(ValueError, match="step_limit_m"):
        physical_truth(scene, step_limit_m=-0.1)
    with pytest.raises(ValueError, match="step_limit_m"):
        physical_truth(scene, step_limit_m=math.nan)
    assert DEFAULT_STEP_LIMIT_M == 0.15


@pytest.mark.parametrize(("kerb_m", "lethal"), [(0.1, False), (0.3, True)])
def test_a_kerb_below_the_step_limit_is_passable_above_it_lethal(
    kerb_m: float, lethal: bool
) -> None:
    """A 3 m wide kerb of ``kerb_m``: three shallow 4 x 1 m wedges side by side (touching),
    x 1..5, y 1..4, rising to ``kerb_m`` at x = 5 (columns 19|20).

    Their shared sides have no height difference (no face); the outer sides
    (y = 1, 4: rows 3|4 and 15|16) rise from 0 to ``kerb_m``, above 0.15 m
    only beyond x = 3 (the middle, for 0.3 m), i.e. columns 12..20.
    """
    slope = math.degrees(math.atan(kerb_m / 4.0))
    ramps = [_wedge((3.0, y), 4.0, 1.0, slope_deg=slope) for y in (1.5, 2.5, 3.5)]
    scene = _scene(ramps, ((0.0, 0.0), (7.0, 5.0)))
    step = ground_truth(scene).step
    if not lethal:
        assert not step.any()
        return
    kerb = _cells(range(3, 17), [19, 20])  # the whole 3 m face, both sides of it
    sides = _cells([3, 4, 15, 16], range(12, 21))
    assert _lethal(step) == kerb | sides
    # The touching sides (y = 2, 3) are no face: their cells stay by the equations.
    assert not step[7:9, 4:12].any()
    assert not step[11:13, 4:12].any()
    faces = [f for f in step_faces(scene) if f.other != NO_RAMP]
    assert len(faces) == 4  # each shared side, once from each wedge
    assert all(f.jump_a == pytest.approx(0.0, abs=1e-12) for f in faces)


def test_wedges_end_to_end_step_by_the_difference() -> None:
    """A wedge whose high end (0.6 m) meets the low end of the next: a 0.6 m step there,
    and none at the second's low end elsewhere."""
    slope = math.degrees(math.atan(0.6 / 2.0))
    ramps = [_wedge((2.0, 2.0), 2.0, 1.0, slope_deg=slope),
             _wedge((4.0, 2.0), 2.0, 1.0, slope_deg=slope)]  # fmt: skip
    scene = _scene(ramps, ((0.0, 0.0), (7.0, 4.0)))
    shared = [f for f in step_faces(scene) if f.ramp == 0 and f.other == 1]
    assert len(shared) == 1
    assert shared[0].edge == "high"
    assert shared[0].jump_a == pytest.approx(0.6)
    assert shared[0].jump_b == pytest.approx(0.6)
    step = ground_truth(scene).step
    # x = 3.0 is the edge of columns 11|12; y 1.5..2.5 spans rows 5..10 (corners touch).
    assert _cells(range(5, 11), [11, 12]) <= _lethal(step)


def _seg_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    t = np.clip(((p - a) @ d) / (d @ d), 0.0, 1.0)
    out: np.ndarray = np.linalg.norm(p - (a + t[:, None] * d), axis=1)
    return out


def test_a_rotated_ramp_faces_follow_it() -> None:
    """A 3 x 1.5 m, 20 deg ramp rotated by 30 deg on a 0.1 m grid.

    Every point of its lethal face parts (sampled every mm) lies in a lethal
    cell; every lethal cell is within half a diagonal of one of them; and
    the lethal set is not the unrotated ramp's.
    """
    ramp = _wedge((5.0, 5.0), 3.0, 1.5, yaw_deg=30.0)
    scene = _scene([ramp], ((0.0, 0.0), (10.0, 10.0)))
    spec = GridSpec(origin_x=0.0, origin_y=0.0, resolution=0.1, width=100, height=100)
    step = ground_truth(scene, spec).step
    c, s = math.cos(math.radians(30.0)), math.sin(math.radians(30.0))

    def world(u: float, v: float) -> np.ndarray:
        return np.array([5.0 + c * u - s * v, 5.0 + s * u + c * v])

    u0 = -1.5 + 0.15 / math.tan(math.radians(20.0))  # the sides pass 0.15 m here
    parts = [(world(u0, -0.75), world(1.5, -0.75)), (world(u0, 0.75), world(1.5, 0.75)),
             (world(1.5, -0.75), world(1.5, 0.75))]  # fmt: skip
    for a, b in parts:
        t = np.linspace(0.0, 1.0, int(np.hypot(*(b - a)) / 1e-3) + 1)[1:-1]
        p = a + t[:, None] * (b - a)
        i, j = np.floor(p[:, 1] / 0.1).astype(int), np.floor(p[:, 0] / 0.1).astype(int)
        assert step[i, j].all()
    x, y = spec.cell_centers()
    centres = np.stack([x[step], y[step]], axis=1)
    near = np.min([_seg_dist(centres, a, b) for a, b in parts], axis=0)
    assert near.max() <= 0.1 * math.sqrt(2) / 2 + 1e-9
    # No lethal cell near the low end or along the sides' low part.
    low = [(world(-1.5, -0.75), world(-1.5, 0.75))]
    assert np.min([_seg_dist(centres, a, b) for a, b in low], axis=0).min() > 0.3
    flat = ground_truth(_scene([dict(ramp, yaw_deg=0.0)], ((0.0, 0.0), (10.0, 10.0))), spec)
    assert (flat.step != step).sum() > 50


def test_the_paper_arena_every_side_and_high_end_lethal() -> None:
    scene = paper_arena()
    gt = ground_truth(scene)
    phys = gt.physical
    res = scene.resolution
    x, y = gt.spec.cell_centers()
    for k, r in enumerate(scene.ramps):
        cells = gt.ramp == k
        up = 1.0 if r.yaw_deg == 0.0 else -1.0  # the arena's ramps rise along +x or -x
        (cx, cy), hl, hw = r.center, r.length / 2, r.width / 2
        u = (x - cx) * up  # along the ascent
        v = y - cy
        # The high end: the ramp's last column and the ground's first beyond it, full width.
        high = (np.abs(v) < hw) & (np.abs(u - hl) < res)
        assert high.sum() == 2 * r.width / res
        assert (phys[high] == LETHAL).all(), k
        # The sides: the ramp's edge rows and the ground's next to them, wherever the
        # side is higher than 0.15 m over the cell's whole length.
        side_min_u = -hl + 0.15 / math.tan(r.slope)
        sides = (np.abs(np.abs(v) - hw) < res) & (u - res / 2 >= side_min_u) & (u < hl)
        assert sides.sum() >= 4 * 8, k
        assert (phys[sides] == LETHAL).all(), k
        # Where the side is below 0.15 m over the whole cell, the cell is not lethal by it.
        low_side = (np.abs(np.abs(v) - hw) < res) & (u + res / 2 <= side_min_u) & (u > -hl)
        assert low_side.any(), k
        assert not gt.step[low_side].any(), k
        # The ramp's surface off the faces is exactly the paper's truth.
        surface = cells & ~gt.step
        assert surface.sum() >= (r.length / res - 2) * (r.width / res - 2)
        np.testing.assert_array_equal(phys[surface], gt.trav[surface])
    # Nothing else is lethal that the paper calls free ground, away from the ramps.
    assert (phys >= gt.trav).all()
    assert not (gt.step & (phys < LETHAL)).any()
    assert (phys != UNKNOWN).all()
    # The ground away from every face is 25, as in the paper's truth.
    assert np.allclose(phys[(gt.ramp == NO_RAMP) & ~gt.step], 25.0)


def test_cells_outside_the_scene_are_unknown() -> None:
    scene = _scene([_wedge((3.0, 2.0), 3.0, 1.5)], ((0.0, 0.0), (6.0, 4.0)))
    spec = GridSpec(origin_x=-1.0, origin_y=0.0, resolution=0.25, width=32, height=16)
    phys = physical_truth(scene, spec)
    assert (phys[:, :4] == UNKNOWN).all()
    assert (phys[:, 4:28] >= 0).all()
    assert (phys[:, 28:] == UNKNOWN).all()
    # The step cells on a shifted grid are the same places in the world.
    ours = step_cells(scene, spec)
    np.testing.assert_array_equal(ours[:, 4:28], ground_truth(scene).step)
