"""Scene format, validation and the packaged paper arena (workers/sim/scene.py), and
``travmap sim info`` on good and bad scene files."""

from __future__ import annotations

import copy
import itertools
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.cli import main as cli_main
from workers.sim.scene import SceneError, load_scene, paper_arena, parse_scene

REPO = Path(__file__).resolve().parents[2]

# The binding example of the scene format, verbatim.
EXAMPLE = """
{
  "name": "paper-arena",
  "resolution": 0.25,
  "bounds": [[-2.0, -2.0], [22.0, 14.0]],
  "ground": {"material": "concrete"},
  "materials": {
    "concrete": {"friction": 0.75, "color": [128, 128, 128], "aliases": ["grey concrete", "concrete floor"]},
    "snow": {"friction": 0.20, "color": [240, 244, 250], "aliases": ["white snow", "packed snow"]}
  },
  "ramps": [
    {"center": [4.0, 3.0], "length": 3.0, "width": 1.5, "yaw_deg": 0.0, "slope_deg": 20.74, "material": "snow"}
  ],
  "trajectory": {"speed": 0.5, "sensor_height": 0.8, "waypoints": [[0.0, 0.0], [10.0, 0.0]]}
}
"""  # noqa: E501


def _example() -> dict[str, Any]:
    data: dict[str, Any] = json.loads(EXAMPLE)
    # Three ramps so errors can name ramps[2]; spaced along x, inside the bounds.
    ramp = data["ramps"][0]
    data["ramps"] = [dict(ramp, center=[4.0 + 5.0 * k, 3.0]) for k in range(3)]
    return data


def test_binding_example_loads(tmp_path: Path) -> None:
    path = tmp_path / "example.json"
    path.write_text(EXAMPLE)
    scene = load_scene(path)
    assert scene.name == "paper-arena"
    assert scene.material_names == ("concrete", "snow")  # ids in mapping order
    assert scene.frictions == (0.75, 0.20)
    assert scene.aliases == (("grey concrete", "concrete floor"), ("white snow", "packed snow"))
    assert scene.colors.tolist() == [[128, 128, 128], [240, 244, 250]]
    assert scene.colors.dtype == np.uint8
    assert scene.ground_id == 0
    assert scene.ramp_material_ids == (1,)
    (ramp,) = scene.ramps
    assert ramp.center == (4.0, 3.0)
    assert ramp.height == pytest.approx(3.0 * math.tan(math.radians(20.74)))
    assert scene.trajectory.waypoints == ((0.0, 0.0), (10.0, 0.0))
    spec = scene.grid_spec()
    assert (spec.origin_x, spec.origin_y, spec.width, spec.height) == (-2.0, -2.0, 96, 64)


def test_optional_fields_default() -> None:
    data = _example()
    data["materials"]["snow"] = {"friction": 0.2}
    scene = parse_scene(data)
    snow = scene.materials[1]
    assert snow.aliases == ()
    assert snow.note is None
    assert snow.estimate is False
    assert all(64 <= c < 224 for c in snow.color)  # derived from the name
    assert parse_scene(data).materials[1].color == snow.color  # and stable


def test_round_trip() -> None:
    scene = parse_scene(_example())
    assert parse_scene(json.loads(json.dumps(scene.to_dict()))) == scene
    arena = paper_arena()
    assert parse_scene(arena.to_dict()) == arena


def _set(data: dict[str, Any], path: str, value: Any) -> None:
    *parents, last = path.split(".")
    node: Any = data
    for p in parents:
        node = node[int(p)] if p.isdigit() else node[p]
    if value is _DELETE:
        del node[last]
    elif last.isdigit():
        node[int(last)] = value
    else:
        node[last] = value


_DELETE = object()

BAD_CASES = [
    ("ramps.2.slope_deg", 95, "ramps[2].slope_deg: must be in (0, 90), got 95"),
    ("ramps.0.slope_deg", 0, "ramps[0].slope_deg: must be in (0, 90), got 0"),
    ("ramps.1.length", "3", "ramps[1].length: must be a number, got '3'"),
    ("ramps.1.width", -1.5, "ramps[1].width: must be > 0, got -1.5"),
    ("ramps.0.material", "ice", "ramps[0].material: unknown material 'ice'"),
    ("ramps.0.center", [1.0], "ramps[0].center: must be [x, y]"),
    ("ramps.0.slpoe_deg", 20.0, "ramps[0].slpoe_deg: unknown field"),
    ("ramps.2.yaw_deg", _DELETE, "ramps[2].yaw_deg: required field is missing"),
    ("materials.snow.friction", -0.1, "materials.snow.friction: must be in [0, 1.5]"),
    ("materials.snow.friction", True, "materials.snow.friction: must be a number"),
    ("materials.snow.color", [1, 2], "materials.snow.color: must be [r, g, b]"),
    ("materials.snow.color", [1, 2, 300], "materials.snow.color[2]: must be an integer 0-255"),
    ("materials.snow.aliases", "white snow", "materials.snow.aliases: must be a list"),
    ("materials.snow.estimate", "yes", "materials.snow.estimate: must be true or false"),
    ("ground.material", "grass", "ground.material: unknown material 'grass'"),
    ("resolution", 0, "resolution: must be > 0, got 0"),
    ("resolution", float("nan"), "resolution: must be finite"),
    ("bounds", [[5.0, 0.0], [1.0, 4.0]], "bounds: max must exceed min"),
    ("trajectory.waypoints", [[0.0, 0.0]], "trajectory.waypoints: needs at least 2 points"),
    ("trajectory.waypoints", [[0, 0], [1, 0], [1, 0]], "trajectory.waypoints[2]: repeats"),
    ("trajectory.speed", 0.0, "trajectory.speed: must be > 0"),
    ("trajectory", _DELETE, "trajectory: required field is missing"),
    ("version", 2, "version: 2 is newer than this reader supports (1)"),
    ("colour", 1, "colour: unknown field"),
]


@pytest.mark.parametrize(("path", "value", "message"), BAD_CASES)
def test_errors_name_the_field(path: str, value: Any, message: str) -> None:
    data = _example()
    _set(data, path, value)
    with pytest.raises(SceneError) as info:
        parse_scene(data)
    assert str(info.value).startswith(message)
    assert isinstance(info.value, ValueError)


def test_geometric_errors() -> None:
    data = _example()
    data["ramps"][1]["center"] = [5.0, 3.5]  # overlaps ramps[0]
    with pytest.raises(SceneError, match=r"^ramps\[1\]: footprint overlaps ramps\[0\]"):
        parse_scene(data)
    data = _example()
    data["ramps"][1]["center"] = [7.0, 3.0]  # shares an edge with ramps[0]: allowed
    assert len(parse_scene(data).ramps) == 3
    data = _example()
    data["ramps"][2]["yaw_deg"] = 45.0
    data["ramps"][2]["center"] = [20.5, 3.0]  # a corner leaves x_max = 22
    with pytest.raises(SceneError, match=r"^ramps\[2\]: footprint .* leaves bounds"):
        parse_scene(data)


def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(SceneError, match="cannot read scene file"):
        load_scene(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"name": "x",\n "resolution": }')
    with pytest.raises(SceneError, match=r"not valid JSON: .* line 2 column"):
        load_scene(bad)
    with pytest.raises(SceneError, match=r"^scene: must be an object"):
        parse_scene([1, 2])


def test_paper_arena() -> None:
    scene = paper_arena()
    assert load_scene(None) == scene
    assert scene.name == "paper-arena"
    assert scene.ground_material == "concrete"
    by_name = {m.name: m for m in scene.materials}
    assert by_name["concrete"].friction == 0.75
    assert by_name["snow"].friction == 0.20
    assert 0.6 <= by_name["rubber"].friction <= 0.85
    assert by_name["osb"].friction == 0.5
    assert by_name["osb"].estimate
    assert by_name["osb"].note
    assert len(scene.ramps) == 9
    blocks: dict[float, list[str]] = {}
    for r in scene.ramps:
        blocks.setdefault(r.slope_deg, []).append(r.material)
    assert sorted(blocks) == [8.86, 16.15, 20.74]
    assert all(sorted(m) == ["osb", "rubber", "snow"] for m in blocks.values())
    res = scene.resolution
    for r in scene.ramps:
        assert r.yaw_deg % 90 == 0
        foot = r.footprint()
        # Edges on cell boundaries, so the ramp mask is exactly the ramps.
        np.testing.assert_allclose(foot / res, np.round(foot / res), atol=1e-9)
    for a, b in itertools.combinations(scene.ramps, 2):
        fa, fb = a.footprint(), b.footprint()
        gap_x = max(fb[:, 0].min() - fa[:, 0].max(), fa[:, 0].min() - fb[:, 0].max())
        gap_y = max(fb[:, 1].min() - fa[:, 1].max(), fa[:, 1].min() - fb[:, 1].max())
        assert max(gap_x, gap_y) >= 1.5


def _write_bad(tmp_path: Path) -> Path:
    data = _example()
    data["ramps"][2]["slope_deg"] = 95
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    return path


def test_cli_info(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert cli_main(["sim", "info"]) == 0
    out = capsys.readouterr().out
    assert "paper-arena" in out
    assert "9 ramps" in out
    assert "20.74" in out
    path = tmp_path / "good.json"
    path.write_text(json.dumps(_example()))
    assert cli_main(["sim", "info", "--scene", str(path)]) == 0
    assert "3 ramps" in capsys.readouterr().out


def test_cli_bad_scene_exits_2(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    path = _write_bad(tmp_path)
    assert cli_main(["sim", "info", "--scene", str(path)]) == 2
    err = capsys.readouterr().err
    assert "ramps[2].slope_deg: must be in (0, 90), got 95" in err
    assert str(path) in err
    assert cli_main(["sim", "info", "--scene", str(tmp_path / "nope.json")]) == 2
    assert "cannot read scene file" in capsys.readouterr().err


def test_cli_bad_scene_subprocess(tmp_path: Path) -> None:
    """End to end through ``python -m service``: status 2 and the message on stderr."""
    path = _write_bad(tmp_path)
    proc = subprocess.run(
        [sys.executable, "-m", "service", "sim", "info", "--scene", str(path)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 2
    assert "ramps[2].slope_deg: must be in (0, 90), got 95" in proc.stderr


def test_deep_copy_of_example_unchanged() -> None:
    """parse_scene does not modify its input."""
    data = _example()
    before = copy.deepcopy(data)
    parse_scene(data)
    assert data == before
