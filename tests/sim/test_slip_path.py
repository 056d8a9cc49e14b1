"""workers.sim.slip_path: the scene's path driven under the traction limit.

The claims of docs/DESIGN.md "The simulated robot slips": a climb the
friction cannot hold stalls (wheels spinning, the robot backing off and
giving the waypoint up); a slippery descent slides past the command; a
grippy climb slips a little and arrives; the wheel odometry and command
then differ from the true motion, and the estimator recovers the true mu
from the drive (lower bounds where it grips).
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import pytest

from workers.sim.scene import SceneError, load_scene, parse_scene
from workers.sim.simulator import OdomSample, Simulator
from workers.sim.slip_path import pitch_along
from workers.sim.terrain import Terrain
from workers.sim.trajectory import Trajectory
from workers.traction import MaterialEvidence, TractionEstimator, TractionParams, posterior

BASE: dict[str, Any] = {
    "name": "one-ramp",
    "resolution": 0.25,
    "bounds": [[-1.0, -3.0], [10.0, 3.0]],
    "ground": {"material": "concrete"},
    "materials": {
        "concrete": {"friction": 0.75},
        "snow": {"friction": 0.20},
        "rubber": {"friction": 0.80},
    },
    "ramps": [{"center": [5.5, 0.0], "length": 3.0, "width": 2.0, "yaw_deg": 0.0,
               "slope_deg": 12.0, "material": "snow"}],
    "trajectory": {"speed": 0.5, "sensor_height": 0.8, "traction": True,
                   "waypoints": [[1.0, 0.0], [6.0, 0.0], [3.0, 0.0]]},
}  # fmt: skip


def _scene(material: str = "snow", slope: float = 12.0, waypoints: Any = None) -> Any:
    d = copy.deepcopy(BASE)
    d["ramps"][0].update(material=material, slope_deg=slope)
    if waypoints is not None:
        d["trajectory"]["waypoints"] = waypoints
    return parse_scene(d)


def _traj(scene: Any) -> Trajectory:
    return Trajectory(scene.trajectory, Terrain.from_scene(scene), frictions=scene.frictions)


def test_the_scene_option_parses_round_trips_and_rejects_a_non_bool() -> None:
    s = _scene()
    assert s.trajectory.traction
    assert parse_scene(s.to_dict()) == s
    d = copy.deepcopy(BASE)
    del d["trajectory"]["traction"]
    assert not parse_scene(d).trajectory.traction
    d["trajectory"]["traction"] = "yes"
    with pytest.raises(SceneError, match=r"trajectory\.traction"):
        parse_scene(d)


def test_a_snow_climb_too_steep_stalls_spins_and_is_given_up() -> None:
    # mu 0.2 < tan 12 deg + c_rr = 0.23: the wheels cannot climb it.
    t = _traj(_scene())
    d = t.drive
    assert d is not None
    assert d.stalls == 1
    assert d.legs == 2
    on = d.material == 1
    moving = on & (np.abs(d.v_true) > 0.05) & (d.v_cmd > 0)  # backing down, it grips
    assert moving.any()
    assert d.slipping[moving].mean() > 0.9
    # The robot never gets far up (the ramp starts at x = 4), and it slides back.
    assert d.x.max() < 4.6
    assert d.v_true[on].min() < -0.1
    # The wheels spin: odometry far above the true speed while climbing.
    up = on & (d.v_true > 0.05)
    assert float(np.median(d.v_wheel[up] / d.v_true[up])) > 1.5
    # The leg given up, the robot turns for the next waypoint from where it is and arrives.
    assert math.dist((d.x[-1], d.y[-1]), (3.0, 0.0)) < 0.05
    with pytest.raises(ValueError, match="frictions"):
        Trajectory(_scene().trajectory, Terrain.from_scene(_scene()))
    kin_spec = parse_scene({**copy.deepcopy(BASE), "trajectory": {
        **BASE["trajectory"], "traction": False}}).trajectory  # fmt: skip
    assert t.duration_s > Trajectory(kin_spec, Terrain.from_scene(_scene())).duration_s


def test_a_rubber_climb_grips_slips_a_little_and_arrives() -> None:
    d = _traj(_scene("rubber", 12.0, [[1.0, 0.0], [6.0, 0.0]])).drive
    assert d is not None
    assert d.stalls == 0
    assert not d.slipping.any()
    assert math.dist((d.x[-1], d.y[-1]), (6.0, 0.0)) < 0.05
    cruise = (d.material == 2) & (np.abs(d.v_cmd - 0.5) < 1e-9) & (d.v_true > 0.45)
    # Steady climb: u = tan 12 + c_rr = 0.233 of mu 0.8 -> slip s0 atanh(0.29) = 0.024.
    slip = 1.0 - d.v_true[cruise] / d.v_wheel[cruise]
    assert float(np.mean(slip)) == pytest.approx(0.08 * math.atanh(0.2326 / 0.8), abs=0.004)


def test_a_snow_descent_slides_past_the_command_and_overshoots() -> None:
    # Start high on a 15 deg snow ramp heading down: u needed -0.25, mu 0.2: it slides.
    d = _traj(_scene("snow", 15.0, [[6.5, 0.0], [2.5, 0.0], [2.5, 2.0]])).drive
    assert d is not None
    down = (d.material == 1) & (d.alpha < -0.2)
    assert d.slipping[down].mean() > 0.8
    assert d.v_true.max() > d.v_cmd.max() + 0.2  # faster than it was told
    # It could not stop at (2.5, 0): the turn for the next leg starts past it.
    turning = np.nonzero(d.w != 0.0)[0]
    assert d.x[turning[0]] < 2.5 - 0.05


def test_pitch_along_is_signed_by_heading() -> None:
    s = _scene("snow", 12.0)
    terr = Terrain.from_scene(s)
    x, y = np.array([5.5]), np.array([0.0])
    up, _ = pitch_along(terr, x, y, 0.0)
    down, _ = pitch_along(terr, x, y, math.pi)
    across, mat = pitch_along(terr, x, y, math.pi / 2)
    assert up[0] == pytest.approx(math.radians(12.0))
    assert down[0] == pytest.approx(-math.radians(12.0))
    assert abs(across[0]) < 1e-12
    assert mat[0] == 1


def test_the_simulator_gives_odometry_events_in_time_order() -> None:
    sim = Simulator(_scene(), camera_rate_hz=None, lidar_rate_hz=None, odom_rate_hz=50.0)
    evs = list(sim.events(0.0, 5.0))
    assert len(evs) == 250
    odo = [e for e in evs if isinstance(e, OdomSample)]
    assert len(odo) == len(evs)
    assert [e.seq for e in evs] == list(range(250))
    # The command starts at cruise; the wheels (noise 5 mm/s) follow the controller.
    assert odo[0].v_cmd == pytest.approx(0.5)
    assert abs(odo[0].v_wheel) < 0.03
    kin = Simulator(parse_scene({**copy.deepcopy(BASE), "trajectory": {
        **BASE["trajectory"], "traction": False}}), camera_rate_hz=None, lidar_rate_hz=None,
        odom_rate_hz=10.0)  # fmt: skip
    e = kin.odom_sample(5)
    assert (e.v_wheel, e.v_cmd, e.w) == (0.5, 0.5, 0.0)


def test_the_estimator_recovers_each_materials_mu_from_the_slip_ramps_drive() -> None:
    """The shipped learning scene, driven: with the true pose and pitch, the traction
    estimator (workers.traction) finds snow's and OSB's mu within 0.03 (saturation and
    partial slip), and rubber's bound only raises it (grip: mu >= u)."""
    import importlib.resources

    path = importlib.resources.files("workers.sim.scenes").joinpath("slip-ramps.json")
    s = load_scene(str(path))
    terr = Terrain.from_scene(s)
    d = _traj(s).drive
    assert d is not None
    # The true pose, as tf has it: on the surface, its x axis along the heading, pitched.
    z = terr.height(d.x, d.y)
    ca = np.cos(d.alpha)
    fwd = np.stack([np.cos(d.yaw) * ca, np.sin(d.yaw) * ca, np.sin(d.alpha)], axis=1)
    pos = np.stack([d.x, d.y, z], axis=1)
    tp = TractionParams()
    est = TractionEstimator(tp)
    ev = {m: MaterialEvidence() for m in range(len(s.materials))}
    for k in range(d.t_s.size):
        r = est.observe(float(d.t_s[k]), pos[k], fwd[k], float(d.v_wheel[k]),
                        float(d.alpha[k]), int(d.material[k]))  # fmt: skip
        if r is not None:
            ev[r.material].add(r, tp)
    for name, prior in (("snow", 0.5), ("osb", 0.6)):
        m = s.material_id(name)
        p = posterior(prior, 0.1, ev[m], tp)
        assert p.n >= 5, (name, p)
        assert p.mean == pytest.approx(s.frictions[m], abs=0.03), (name, p)
    rubber = s.material_id("rubber")
    p = posterior(0.55, 0.1, ev[rubber], tp)
    assert p.mean > 0.6
    assert p.used <= 0.55 + tp.max_raise + 1e-9


def test_generated_traction_scenes_climb_the_slippery_ramp_and_others_stay_as_they_were() -> None:
    from workers.sim.generate import SLIPPERY, generate_scene, generate_scene_dict

    plain = generate_scene_dict(2)
    assert "traction" not in plain["trajectory"]
    assert plain == generate_scene_dict(2, traction=False)
    s = generate_scene(2, traction=True)
    assert s.trajectory.traction
    d = _traj(s).drive
    assert d is not None
    # Ramp 0 is always slippery; the path climbs it, and the wheels saturate somewhere.
    assert s.ramps[0].material in SLIPPERY
    assert s.material_id(s.ramps[0].material) in set(d.material.tolist())
    assert d.slipping.any()
