"""The simulated arena's scene file: format, validation, loading.

A scene is a flat ground plane with wedge-shaped ramps on it, a table of
materials, the ground-truth grid (``bounds`` and ``resolution``) and the
robot's path. The format is JSON::

    {
      "name": "paper-arena",
      "resolution": 0.25,
      "bounds": [[-2.0, -2.0], [22.0, 14.0]],
      "ground": {"material": "concrete"},
      "materials": {
        "concrete": {"friction": 0.75, "color": [128, 128, 128], "aliases": ["grey concrete"]},
        "snow": {"friction": 0.20}
      },
      "ramps": [
        {"center": [4.0, 3.0], "length": 3.0, "width": 1.5, "yaw_deg": 0.0,
         "slope_deg": 20.74, "material": "snow"}
      ],
      "trajectory": {"speed": 0.5, "sensor_height": 0.8, "waypoints": [[0.0, 0.0], [10.0, 0.0]]}
    }

Optional fields: top-level ``version`` (1) and ``description``; per material
``color`` (RGB 0-255, default derived from the name), ``aliases``, ``note``
(free text, e.g. where the value comes from) and ``estimate`` (true when the
friction has no trustworthy table value); per trajectory ``turn_rate_deg_s``
(in-place turn rate at waypoints, default 60) and ``traction`` (true: the
robot is driven under the traction limit and slips, stalls and slides with
each material's friction, :mod:`workers.sim.slip_path`; default false:
kinematic). Unknown fields are rejected,
so a typo never silently falls back to a default.

A ramp is a wedge: in its local frame (origin at ``center``, +x along
``length`` after rotating ``yaw_deg`` counter-clockwise from world +x) the top
face rises from 0 at ``x = -length/2`` to ``length * tan(slope)`` at
``x = +length/2``; the other faces are vertical.

Material ids are the positions in the ``materials`` mapping (file order),
the ground's material included. Every error is a :class:`SceneError` whose
message starts with the offending field, e.g.
``ramps[2].slope_deg: must be in (0, 90), got 95``.
"""

from __future__ import annotations

import hashlib
import importlib.resources
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec

__all__ = [
    "FORMAT_VERSION",
    "PAPER_ARENA",
    "Material",
    "Ramp",
    "Scene",
    "SceneError",
    "TrajectorySpec",
    "load_scene",
    "paper_arena",
    "parse_scene",
]

FORMAT_VERSION = 1
"""The newest scene format version this loader reads."""
PAPER_ARENA = "paper-arena.json"
"""The packaged scene (``workers/sim/scenes/``) used when none is given."""
MU_MAX = 1.5
"""METHOD.md's mu_max: a friction above it has no friction-occupancy value."""
DEFAULT_TURN_RATE_DEG_S = 60.0


class SceneError(ValueError):
    """A scene file that cannot be read or is not a valid scene.

    ``field`` is the offending field's path (``ramps[2].slope_deg``), empty
    when the problem is the file as a whole.
    """

    def __init__(self, field: str, problem: str) -> None:
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}" if field else problem)


@dataclass(frozen=True, slots=True, kw_only=True)
class Material:
    """One surface material.

    friction: static friction coefficient of a rubber wheel on it, dimensionless.
    color: base RGB (0-255) the camera renders it with.
    aliases: other names a VLM may use for it.
    note: where the friction value comes from. estimate: no trustworthy table value.
    """

    name: str
    friction: float
    color: tuple[int, int, int]
    aliases: tuple[str, ...] = ()
    note: str | None = None
    estimate: bool = False


@dataclass(frozen=True, slots=True, kw_only=True)
class Ramp:
    """A wedge on the ground. Metres and degrees as in the file, world frame."""

    center: tuple[float, float]
    length: float
    width: float
    yaw_deg: float
    slope_deg: float
    material: str

    @property
    def yaw(self) -> float:
        """Direction of ascent, rad, counter-clockwise from world +x."""
        return math.radians(self.yaw_deg)

    @property
    def slope(self) -> float:
        """Slope of the top face, rad."""
        return math.radians(self.slope_deg)

    @property
    def height(self) -> float:
        """Height of the high edge above the ground, m."""
        return self.length * math.tan(self.slope)

    @property
    def area(self) -> float:
        """Footprint area, m^2."""
        return self.length * self.width

    def footprint(self) -> npt.NDArray[np.float64]:
        """``(4, 2)`` world xy corners, counter-clockwise from the low-edge right corner."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        hl, hw = self.length / 2, self.width / 2
        local = np.array([[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]])
        rot = np.array([[c, -s], [s, c]])
        out: npt.NDArray[np.float64] = local @ rot.T + np.asarray(self.center)
        return out


@dataclass(frozen=True, slots=True, kw_only=True)
class TrajectorySpec:
    """The robot's path: straight drives between waypoints at ``speed`` (m/s),
    turning in place at each waypoint at ``turn_rate_deg_s``.

    sensor_height: the camera's height above the robot base, m.
    waypoints: world xy, m.
    """

    speed: float
    sensor_height: float
    waypoints: tuple[tuple[float, float], ...]
    turn_rate_deg_s: float = DEFAULT_TURN_RATE_DEG_S
    #: Drive under the traction limit (workers.sim.slip_path): the robot slips,
    #: stalls and slides on its path with each material's true friction.
    traction: bool = False


@dataclass(frozen=True, slots=True, kw_only=True)
class Scene:
    """A validated scene. Build with :func:`parse_scene` or :func:`load_scene`."""

    name: str
    resolution: float
    bounds: tuple[tuple[float, float], tuple[float, float]]
    ground_material: str
    materials: tuple[Material, ...]
    ramps: tuple[Ramp, ...]
    trajectory: TrajectorySpec
    description: str | None = None

    @property
    def material_names(self) -> tuple[str, ...]:
        """Name of each material id."""
        return tuple(m.name for m in self.materials)

    @property
    def frictions(self) -> tuple[float, ...]:
        """Friction coefficient of each material id."""
        return tuple(m.friction for m in self.materials)

    @property
    def aliases(self) -> tuple[tuple[str, ...], ...]:
        """Aliases of each material id."""
        return tuple(m.aliases for m in self.materials)

    @property
    def colors(self) -> npt.NDArray[np.uint8]:
        """``(K, 3)`` base RGB of each material id."""
        return np.array([m.color for m in self.materials], dtype=np.uint8).reshape(-1, 3)

    def material_id(self, name: str) -> int:
        """The id of material ``name``; KeyError names the known ones."""
        names = self.material_names
        if name not in names:
            msg = f"unknown material {name!r} (known: {', '.join(names)})"
            raise KeyError(msg)
        return names.index(name)

    @property
    def ground_id(self) -> int:
        return self.material_id(self.ground_material)

    @property
    def ramp_material_ids(self) -> tuple[int, ...]:
        return tuple(self.material_id(r.material) for r in self.ramps)

    def grid_spec(self) -> GridSpec:
        """The ground-truth grid: ``bounds`` on the ``resolution`` lattice."""
        return GridSpec.from_bounds(self.bounds[0], self.bounds[1], self.resolution)

    def to_dict(self) -> dict[str, Any]:
        """The scene in file form; ``parse_scene(s.to_dict()) == s``."""
        materials: dict[str, Any] = {}
        for m in self.materials:
            entry: dict[str, Any] = {"friction": m.friction, "color": list(m.color)}
            if m.aliases:
                entry["aliases"] = list(m.aliases)
            if m.note is not None:
                entry["note"] = m.note
            if m.estimate:
                entry["estimate"] = True
            materials[m.name] = entry
        out: dict[str, Any] = {"version": FORMAT_VERSION, "name": self.name}
        if self.description is not None:
            out["description"] = self.description
        out |= {
            "resolution": self.resolution,
            "bounds": [list(self.bounds[0]), list(self.bounds[1])],
            "ground": {"material": self.ground_material},
            "materials": materials,
            "ramps": [
                {
                    "center": list(r.center),
                    "length": r.length,
                    "width": r.width,
                    "yaw_deg": r.yaw_deg,
                    "slope_deg": r.slope_deg,
                    "material": r.material,
                }
                for r in self.ramps
            ],
            "trajectory": {
                "speed": self.trajectory.speed,
                "sensor_height": self.trajectory.sensor_height,
                "waypoints": [list(w) for w in self.trajectory.waypoints],
                "turn_rate_deg_s": self.trajectory.turn_rate_deg_s,
            }
            | ({"traction": True} if self.trajectory.traction else {}),
        }
        return out


# --- validation helpers: each names the field it checks -------------------------------


def _mapping(value: object, field: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise SceneError(field, f"must be an object, got {type(value).__name__}")
    return value


def _only(obj: Mapping[str, Any], field: str, required: set[str], optional: set[str]) -> None:
    prefix = f"{field}." if field else ""
    for key in obj:
        if key not in required and key not in optional:
            allowed = ", ".join(sorted(required | optional))
            raise SceneError(f"{prefix}{key}", f"unknown field (allowed: {allowed})")
    for key in sorted(required):
        if key not in obj:
            raise SceneError(f"{prefix}{key}", "required field is missing")


def _number(value: object, field: str) -> float:
    # bool is an int subclass; `true` as a length is a mistake, not 1.0.
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise SceneError(field, f"must be a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise SceneError(field, f"must be finite, got {value!r}")
    return x


def _positive(value: object, field: str) -> float:
    x = _number(value, field)
    if x <= 0:
        raise SceneError(field, f"must be > 0, got {value!r}")
    return x


def _string(value: object, field: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise SceneError(field, f"must be a non-empty string, got {value!r}")
    return value


def _xy(value: object, field: str) -> tuple[float, float]:
    if isinstance(value, str | bytes) or not isinstance(value, Sequence) or len(value) != 2:
        raise SceneError(field, f"must be [x, y], got {value!r}")
    return (_number(value[0], f"{field}[0]"), _number(value[1], f"{field}[1]"))


def _list(value: object, field: str) -> Sequence[Any]:
    if isinstance(value, str | bytes) or not isinstance(value, Sequence):
        raise SceneError(field, f"must be a list, got {type(value).__name__}")
    return value


def _default_color(name: str) -> tuple[int, int, int]:
    # Stable across runs and machines (unlike hash()): the same name always
    # renders the same colour.
    d = hashlib.sha256(name.encode()).digest()
    return (64 + d[0] % 160, 64 + d[1] % 160, 64 + d[2] % 160)


def _material(name: str, value: object, field: str) -> Material:
    obj = _mapping(value, field)
    _only(obj, field, {"friction"}, {"color", "aliases", "note", "estimate"})
    mu = _number(obj["friction"], f"{field}.friction")
    if not 0.0 <= mu <= MU_MAX:
        raise SceneError(f"{field}.friction", f"must be in [0, {MU_MAX}] (mu_max), got {mu!r}")
    color = _default_color(name)
    if "color" in obj:
        c = _list(obj["color"], f"{field}.color")
        if len(c) != 3:
            raise SceneError(f"{field}.color", f"must be [r, g, b], got {obj['color']!r}")
        for k, ck in enumerate(c):
            if isinstance(ck, bool) or not isinstance(ck, int) or not 0 <= ck <= 255:
                raise SceneError(f"{field}.color[{k}]", f"must be an integer 0-255, got {ck!r}")
        color = (int(c[0]), int(c[1]), int(c[2]))
    aliases: tuple[str, ...] = ()
    if "aliases" in obj:
        items = _list(obj["aliases"], f"{field}.aliases")
        aliases = tuple(_string(a, f"{field}.aliases[{k}]") for k, a in enumerate(items))
    note = _string(obj["note"], f"{field}.note") if "note" in obj else None
    estimate = obj.get("estimate", False)
    if not isinstance(estimate, bool):
        raise SceneError(f"{field}.estimate", f"must be true or false, got {estimate!r}")
    return Material(
        name=name, friction=mu, color=color, aliases=aliases, note=note, estimate=estimate
    )


def _ramp(value: object, field: str, materials: Sequence[str]) -> Ramp:
    obj = _mapping(value, field)
    _only(obj, field, {"center", "length", "width", "yaw_deg", "slope_deg", "material"}, set())
    slope = _number(obj["slope_deg"], f"{field}.slope_deg")
    if not 0.0 < slope < 90.0:
        raise SceneError(f"{field}.slope_deg", f"must be in (0, 90), got {obj['slope_deg']!r}")
    material = _string(obj["material"], f"{field}.material")
    if material not in materials:
        raise SceneError(
            f"{field}.material",
            f"unknown material {material!r} (known: {', '.join(materials)})",
        )
    return Ramp(
        center=_xy(obj["center"], f"{field}.center"),
        length=_positive(obj["length"], f"{field}.length"),
        width=_positive(obj["width"], f"{field}.width"),
        yaw_deg=_number(obj["yaw_deg"], f"{field}.yaw_deg"),
        slope_deg=slope,
        material=material,
    )


def _trajectory(value: object, field: str) -> TrajectorySpec:
    obj = _mapping(value, field)
    _only(obj, field, {"speed", "sensor_height", "waypoints"}, {"turn_rate_deg_s", "traction"})
    items = _list(obj["waypoints"], f"{field}.waypoints")
    if len(items) < 2:
        raise SceneError(f"{field}.waypoints", f"needs at least 2 points, got {len(items)}")
    points = tuple(_xy(p, f"{field}.waypoints[{k}]") for k, p in enumerate(items))
    for k in range(1, len(points)):
        if math.dist(points[k - 1], points[k]) < 1e-6:
            raise SceneError(
                f"{field}.waypoints[{k}]", f"repeats the previous point {points[k - 1]}"
            )
    rate = DEFAULT_TURN_RATE_DEG_S
    if "turn_rate_deg_s" in obj:
        rate = _positive(obj["turn_rate_deg_s"], f"{field}.turn_rate_deg_s")
    traction = obj.get("traction", False)
    if not isinstance(traction, bool):
        raise SceneError(f"{field}.traction", f"must be true or false, got {traction!r}")
    return TrajectorySpec(
        speed=_positive(obj["speed"], f"{field}.speed"),
        sensor_height=_positive(obj["sensor_height"], f"{field}.sensor_height"),
        waypoints=points,
        turn_rate_deg_s=rate,
        traction=traction,
    )


def _overlap(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> bool:
    """Whether two convex polygons (``(n, 2)``) share positive area (separating axes)."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        for ex, ey in edges:
            axis = np.array([-ey, ex])
            pa, pb = a @ axis, b @ axis
            # Touching edges (shared boundary) are not an overlap.
            tol = 1e-9 * max(1.0, float(np.abs(axis).max()))
            if pa.max() <= pb.min() + tol or pb.max() <= pa.min() + tol:
                return False
    return True


def parse_scene(data: object) -> Scene:
    """Validate a decoded scene document (see the module docstring) into a :class:`Scene`.

    Raises:
        SceneError: naming the first offending field.
    """
    root = _mapping(data, "scene")
    _only(
        root,
        "",
        {"name", "resolution", "bounds", "ground", "materials", "ramps", "trajectory"},
        {"version", "description"},
    )
    if "version" in root:
        version = root["version"]
        if isinstance(version, bool) or not isinstance(version, int) or version < 1:
            raise SceneError("version", f"must be a positive integer, got {version!r}")
        if version > FORMAT_VERSION:
            raise SceneError(
                "version", f"{version} is newer than this reader supports ({FORMAT_VERSION})"
            )
    name = _string(root["name"], "name")
    description = _string(root["description"], "description") if "description" in root else None
    resolution = _positive(root["resolution"], "resolution")

    b = _list(root["bounds"], "bounds")
    if len(b) != 2:
        raise SceneError("bounds", f"must be [[x_min, y_min], [x_max, y_max]], got {b!r}")
    lo, hi = _xy(b[0], "bounds[0]"), _xy(b[1], "bounds[1]")
    if hi[0] <= lo[0] or hi[1] <= lo[1]:
        raise SceneError("bounds", f"max must exceed min on both axes, got {lo} .. {hi}")

    mats = _mapping(root["materials"], "materials")
    if not mats:
        raise SceneError("materials", "needs at least one material")
    materials = tuple(
        _material(_string(k, f"materials[{k!r}]"), v, f"materials.{k}") for k, v in mats.items()
    )
    names = [m.name for m in materials]

    ground = _mapping(root["ground"], "ground")
    _only(ground, "ground", {"material"}, set())
    ground_material = _string(ground["material"], "ground.material")
    if ground_material not in names:
        raise SceneError(
            "ground.material",
            f"unknown material {ground_material!r} (known: {', '.join(names)})",
        )

    ramp_items = _list(root["ramps"], "ramps")
    ramps = tuple(_ramp(r, f"ramps[{k}]", names) for k, r in enumerate(ramp_items))
    feet = [r.footprint() for r in ramps]
    for k, foot in enumerate(feet):
        outside = (foot[:, 0] < lo[0] - 1e-9) | (foot[:, 0] > hi[0] + 1e-9)
        outside |= (foot[:, 1] < lo[1] - 1e-9) | (foot[:, 1] > hi[1] + 1e-9)
        if outside.any():
            raise SceneError(
                f"ramps[{k}]", f"footprint {foot.round(3).tolist()} leaves bounds {lo} .. {hi}"
            )
        for q in range(k):
            # Ground truth gives every cell one surface: ramps may touch, not overlap.
            if _overlap(foot, feet[q]):
                raise SceneError(f"ramps[{k}]", f"footprint overlaps ramps[{q}]")

    return Scene(
        name=name,
        resolution=resolution,
        bounds=(lo, hi),
        ground_material=ground_material,
        materials=materials,
        ramps=ramps,
        trajectory=_trajectory(root["trajectory"], "trajectory"),
        description=description,
    )


def load_scene(path: str | Path | None = None) -> Scene:
    """Read and validate a JSON scene file; ``None`` gives :func:`paper_arena`.

    Raises:
        SceneError: the file is missing or unreadable, not JSON, or not a
            valid scene (the message names the field).
    """
    if path is None:
        return paper_arena()
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise SceneError("", f"cannot read scene file {str(p)!r}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise SceneError("", f"scene file {str(p)!r} is not UTF-8 text") from None
    return _parse_text(text, str(p))


def _parse_text(text: str, source: str) -> Scene:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        msg = f"{source} is not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}"
        raise SceneError("", msg) from None
    return parse_scene(data)


def paper_arena() -> Scene:
    """The paper's arena (nine ramps in three blocks), shipped with the package."""
    res = importlib.resources.files("workers.sim.scenes").joinpath(PAPER_ARENA)
    return _parse_text(res.read_text(encoding="utf-8"), f"<package>/{PAPER_ARENA}")
