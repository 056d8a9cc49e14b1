"""Scenes nobody tuned to: random ramps, random materials, a path that passes them.

:func:`generate_scene` draws, from one seed:

* 6-15 ramps (wedges), each 1.5-4 m long, 1-2.5 m wide, rotated anywhere
  (yaw 0-360 deg), rising 3-30 deg, of a material drawn from
  :data:`MATERIALS` (the simulator's table: INTEROP.md's friction values,
  the ones that slide included: snow, ice, wet tiles);
* placed without overlap, at least ``gap_m`` apart (footprint corners
  checked with a margin), in a square arena sized for their number;
* a path of straight legs through waypoints that pass close beside ramps
  (about one robot width off a side) and, where two ramps stand near, through
  the gap between them, so the map's step ring, narrow passages and slopes
  all come into play.

With ``traction=True`` the robot is driven under the traction limit
(``trajectory.traction``, :mod:`workers.sim.slip_path`) and the path also
climbs up to three ramps (the slippery one among them) from their low edge
to 70 % of their length, turns on the slope and descends, so it spins,
slips or slides where the material says. Without it (the default) a seed
gives the same scene as before.

The document is the scene file format (:mod:`workers.sim.scene`), so it is
validated by :func:`~workers.sim.scene.parse_scene` like any hand-written
scene. Pure: numpy and the standard library; metres, degrees as in the file.
"""

from __future__ import annotations

import math
from typing import Any, Final

import numpy as np

from workers.sim.scene import Ramp, Scene, _overlap, parse_scene

__all__ = ["MATERIALS", "generate_scene", "generate_scene_dict"]

#: name -> (friction, RGB, aliases, note). INTEROP.md's friction table.
MATERIALS: Final[dict[str, tuple[float, tuple[int, int, int], tuple[str, ...], str]]] = {
    "concrete": (0.75, (128, 128, 128), ("grey concrete", "cement"), "dry concrete 0.75"),
    "asphalt": (0.68, (60, 60, 64), ("tarmac", "blacktop"), "dry asphalt 0.65-0.72"),
    "gravel": (0.35, (150, 140, 120), ("dirt road", "loose gravel"), "gravel/dirt road 0.35"),
    "grass": (0.35, (70, 140, 60), ("lawn", "green grass"), "grass 0.35 (dry)"),
    "snow": (0.20, (240, 244, 250), ("white snow", "packed snow"), "packed snow 0.20"),
    "ice": (0.10, (200, 225, 240), ("sheet ice", "frozen surface"), "ice 0.08-0.15"),
    "wet tiles": (0.30, (180, 190, 200), ("wet tile floor", "slippery tiles"),
                  "wet glazed tiles, estimate"),
    "rubber": (0.80, (46, 46, 50), ("black rubber", "rubber mat"), "rubber on concrete 0.6-0.85"),
}  # fmt: skip
#: The ones a robot slides on at modest slopes (T <= 0 from atan(mu) on).
SLIPPERY: Final = ("snow", "ice", "wet tiles")


def _ramp(rng: np.random.Generator, center: tuple[float, float], materials: list[str]) -> Ramp:
    return Ramp(
        center=center,
        length=round(float(rng.uniform(1.5, 4.0)), 2),
        width=round(float(rng.uniform(1.0, 2.5)), 2),
        yaw_deg=round(float(rng.uniform(0.0, 360.0)), 1),
        slope_deg=round(float(rng.uniform(3.0, 30.0)), 2),
        material=materials[int(rng.integers(len(materials)))],
    )


def _grown(r: Ramp, margin: float) -> np.ndarray:
    """The footprint grown by ``margin`` m on every side (for the spacing check)."""
    return Ramp(
        center=r.center, length=r.length + 2 * margin, width=r.width + 2 * margin,
        yaw_deg=r.yaw_deg, slope_deg=r.slope_deg, material=r.material,
    ).footprint()  # fmt: skip


def _beside(r: Ramp, rng: np.random.Generator, offset_m: float) -> tuple[float, float]:
    """A point about ``offset_m`` off one of the ramp's long sides, near its middle."""
    c, s = math.cos(r.yaw), math.sin(r.yaw)
    side = 1.0 if rng.random() < 0.5 else -1.0
    along = float(rng.uniform(-0.3, 0.3)) * r.length
    d = r.width / 2 + offset_m
    # Ramp frame: x along the ascent, y across; the side is +-y.
    return (r.center[0] + along * c - side * d * s, r.center[1] + along * s + side * d * c)


def _climb(r: Ramp) -> list[tuple[float, float]]:
    """Waypoints that climb ramp ``r`` from 1.2 m before its low edge to 70 % of its
    length, turn on the slope, and come back down to the start."""
    c, s = math.cos(r.yaw), math.sin(r.yaw)
    foot = -r.length / 2 - 1.2
    up = -r.length / 2 + 0.7 * r.length
    f = (r.center[0] + foot * c, r.center[1] + foot * s)
    u = (r.center[0] + up * c, r.center[1] + up * s)
    return [f, u, f]


def generate_scene_dict(seed: int, *, gap_m: float = 1.0, traction: bool = False) -> dict[str, Any]:
    """The scene document for ``seed`` (see the module docstring)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(6, 16))
    # An arena that fits n ramps with room to drive, its edges on 0.25 m cell lines.
    half = math.ceil((4.0 + 2.2 * math.sqrt(n)) * 4) / 4
    materials = list(MATERIALS)
    # At least one slippery ramp in every scene: those are the ones that matter.
    ramps: list[Ramp] = []
    tries = 0
    while len(ramps) < n and tries < 5000:
        tries += 1
        c = (round(float(rng.uniform(-half + 3, half - 3)), 2),
             round(float(rng.uniform(-half + 3, half - 3)), 2))  # fmt: skip
        r = _ramp(rng, c, materials if ramps else list(SLIPPERY))
        if np.abs(r.footprint()).max() > half - 1.0:
            continue
        grown = _grown(r, gap_m / 2)
        if any(_overlap(grown, _grown(o, gap_m / 2)) for o in ramps):
            continue
        ramps.append(r)
    # The path: from a corner, beside a ramp, between the two nearest ramps where
    # there are two close enough, beside the next, ... to the opposite corner.
    order = sorted(range(len(ramps)), key=lambda i: math.atan2(ramps[i].center[1],
                                                                ramps[i].center[0]))  # fmt: skip
    waypoints: list[tuple[float, float]] = [(-half + 1.0, -half + 1.0)]
    # Traction scenes climb the first (slippery) ramp and two others, after passing beside.
    climbs = {0, *order[:2]} if traction else set()
    for k in order[: max(4, len(order) // 2)]:
        r = ramps[k]
        others = [o for o in ramps if o is not r]
        near = min(others, key=lambda o: math.dist(o.center, r.center), default=None)
        if near is not None and math.dist(near.center, r.center) < 6.0 and rng.random() < 0.5:
            # Between the two: the midpoint of their centres (ramps never overlap it).
            mid = ((r.center[0] + near.center[0]) / 2, (r.center[1] + near.center[1]) / 2)
            waypoints.append(mid)
        else:
            waypoints.append(_beside(r, rng, float(rng.uniform(0.6, 1.2))))
        if k in climbs:
            waypoints += _climb(r)
            climbs.discard(k)
    for k in sorted(climbs):  # the slippery ramp, if the path did not pass it
        waypoints += _climb(ramps[k])
    waypoints.append((half - 1.0, half - 1.0))
    lim = half - 0.5
    clipped = [
        (round(min(lim, max(-lim, x)), 2), round(min(lim, max(-lim, y)), 2)) for x, y in waypoints
    ]
    # Two ramps' midpoint can repeat a point already on the path: drop repeats.
    waypoints = [w for k, w in enumerate(clipped) if k == 0 or math.dist(w, clipped[k - 1]) > 0.3]
    used = sorted({r.material for r in ramps} | {"concrete"})
    return {
        "version": 1,
        "name": f"generated-{seed}",
        "description": (
            f"travmap sim generate --seed {seed}: {len(ramps)} random ramps (3-30 deg, any "
            "yaw), materials from the simulator's table, a path beside and between them"
        ),
        "resolution": 0.25,
        "bounds": [[-half, -half], [half, half]],
        "ground": {"material": "concrete"},
        "materials": {
            m: {
                "friction": MATERIALS[m][0],
                "color": list(MATERIALS[m][1]),
                "aliases": list(MATERIALS[m][2]),
                "note": MATERIALS[m][3],
            }
            for m in used
        },
        "ramps": [
            {
                "center": list(r.center),
                "length": r.length,
                "width": r.width,
                "yaw_deg": r.yaw_deg,
                "slope_deg": r.slope_deg,
                "material": r.material,
            }
            for r in ramps
        ],
        "trajectory": {
            "speed": 0.5,
            "sensor_height": 0.8,
            "turn_rate_deg_s": 60.0,
            "waypoints": [list(w) for w in waypoints],
        }
        | ({"traction": True} if traction else {}),
    }


def generate_scene(seed: int, *, gap_m: float = 1.0, traction: bool = False) -> Scene:
    """The validated :class:`Scene` for ``seed``."""
    return parse_scene(generate_scene_dict(seed, gap_m=gap_m, traction=traction))
