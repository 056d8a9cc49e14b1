"""The fleet on the virtual clock: two robots' orchestrators share slip evidence.

Robot A's wheels report the slip-ramps drive; robot B maps the same stream but
its wheels never report (it never drives the snow). Their fleet reports cross
between their buses (MemoryBus.bridge, as the router carries them in
tests/test_fleet.py, which runs two `serve` processes and `travmap fleet` on a
real router). B's snow mu must come to A's, as `experiment learning`'s fleet rows
rely on.
"""

from __future__ import annotations

import math
from typing import Any

import pytest

from service.experiment.learning import VARIANTS, learning_scene_path
from service.experiment.runner import RunSpec, StreamSpec, run_group
from service.sim_node import SMALL_CAMERA, SMALL_LIDAR


@pytest.mark.slow  # ~25 s: two orchestrators over the first 24 s of slip-ramps (one snow stall)
def test_robot_b_learns_snow_from_robot_a_on_the_virtual_clock() -> None:
    v = {x.name: x for x in VARIANTS}
    never = (math.inf, math.inf)
    specs = [
        RunSpec(variant=v["fleet-robot-a"], seed=1, robot="a", fleet="ab"),
        RunSpec(variant=v["fleet-robot-b"], seed=1, robot="b", fleet="ab", odom_s=never),
    ]
    stream = StreamSpec(
        scene=learning_scene_path(), camera=SMALL_CAMERA, lidar=SMALL_LIDAR, duration_s=24.0,
        vlm_bias="preset",
    )  # fmt: skip
    seen: dict[str, Any] = {}

    def observe(spec: RunSpec, orch: Any, *_: Any) -> None:
        seen[spec.robot] = orch

    run_group(stream, specs, observe=observe)
    a, b = seen["a"], seen["b"]
    params = a.cfg.learning.traction_params()

    def snow(orch: Any) -> int:
        ids = [m for m in orch.cache.materials if orch.cache.fleet_name(m) == "snow"]
        assert ids, [orch.cache.fleet_name(m) for m in orch.cache.materials]
        return int(ids[0])

    post_a = a.cache.posterior_of(snow(a), params)
    post_b = b.cache.posterior_of(snow(b), params)
    assert a.stats["slip_evidence"] >= 2
    assert a.stats["odom_straddling"] > 0  # the snow ramp's foot: wheels on two materials
    assert b.stats.get("odom", 0) == 0  # B's wheels said nothing ...
    assert b.cache.own_evidence() == {}
    assert set(b.cache.evidence["snow"]) == {"a"}  # ... what it knows of snow is A's
    assert post_a.used == pytest.approx(0.2, abs=0.03), post_a
    assert post_b.prior_mean > 0.35, post_b  # the biased VLM's answer
    assert post_b.used == pytest.approx(post_a.used, abs=0.02), (post_a, post_b)
