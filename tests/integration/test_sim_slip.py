"""The simulated robot slips on its own path, and the service learns snow's mu from it.

End to end on real Zenoh (loopback): :func:`service.sim_node.run_sim_node`
plays a scene whose trajectory has ``traction`` on (workers.sim.slip_path)
— a 12 deg snow ramp the robot tries to climb twice — with the simulated
VLM under the biased preset (snow called 0.5 where the truth is 0.2). The
service maps the LiDAR, asks the VLM over HTTP, and learns from the sim's
``sensors/odom``, ``sensors/cmd_vel`` and ``tf``: its snow mu must move from
the VLM's 0.5 to the truth, and the snow ramp (lethal in truth: 0.2 cos 12 <
sin 12) must turn lethal in the map.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from schemas.codec import decode, encode
from schemas.messages import GridMap, GridWindow, Transform
from schemas.windows import GridAssembler
from service.perception import PoolSegmenter as ZenohSegmenter
from service.pipelines import Orchestrator
from service.runtime.bus import Bus, BusConfig
from service.runtime.config import ServiceConfig
from service.runtime.keys import Keys
from service.sim_node import FRAME_BASE, FRAME_MAP, ODOM_HZ, odom_messages, run_sim_node
from tests.conftest import free_tcp_port
from workers.friction import friction_occupancy
from workers.perception.openai_vlm import OpenAIVLM
from workers.perception.protocols import MaterialAnswer, MaterialGuess
from workers.sim.ground_truth import ground_truth
from workers.sim.scene import parse_scene
from workers.sim.sensors import CameraConfig, LidarConfig
from workers.sim.simulator import OdomSample, Simulator
from workers.sim.vlm_server import parse_vlm_bias

SNOW_RAMP = {
    "name": "snow-climb",
    "resolution": 0.25,
    "bounds": [[-1.0, -3.0], [10.0, 3.0]],
    "ground": {"material": "concrete"},
    "materials": {
        "concrete": {"friction": 0.75, "color": [128, 128, 128], "aliases": ["grey concrete"]},
        "snow": {"friction": 0.20, "color": [240, 244, 250], "aliases": ["white snow"]},
    },
    "ramps": [
        {"center": [5.5, 0.0], "length": 3.0, "width": 2.0, "yaw_deg": 0.0, "slope_deg": 12.0,
         "material": "snow"},
    ],
    "trajectory": {"speed": 0.5, "sensor_height": 0.8, "traction": True,
                   "waypoints": [[1.0, 0.0], [6.0, 0.0], [3.0, 0.0], [6.0, 0.0], [3.0, 0.0]]},
}  # fmt: skip


@pytest.mark.slow  # ~20 s of wall time (41 s of sim at 4x); the fast tier is below
@pytest.mark.timeout(300)  # a cold numba cache compiles every kernel in warm_up first
async def test_the_sim_drive_teaches_the_service_snow() -> None:
    scene = parse_scene(SNOW_RAMP)
    port, vport = free_tcp_port(), free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys()
    cfg = ServiceConfig().replace(
        vlm={"base_url": f"http://127.0.0.1:{vport}/v1", "min_interval_s": 0.2}
    )
    async with Bus.open(BusConfig(listen=(ep,), shared_memory=False)) as sbus:
        vlm = OpenAIVLM(base_url=cfg.vlm.base_url, timeout_s=20.0)
        seg = ZenohSegmenter(sbus, keys, timeout_s=2.0)
        orch = Orchestrator(cfg, sbus, keys, vlm, seg)
        # Compile before the robot drives (run() warms up again, then at no cost): the
        # drive is played once, and must not pass while a cold cache compiles.
        orch.warm_up()
        stop = asyncio.Event()
        service = asyncio.create_task(orch.run(stop))
        trav = GridAssembler()
        sub = sbus.subscribe(Keys.stream(keys.map_traversability), maxsize=256)

        async def watch() -> None:
            async for s in sub:
                msg = decode(s.payload)
                assert isinstance(msg, GridMap | GridWindow)
                trav.push(msg)

        watcher = asyncio.create_task(watch())
        t0 = time.monotonic()
        try:
            counts = await run_sim_node(
                scene, BusConfig(connect=(ep,), shared_memory=False), rate=4.0,
                vlm_port=vport, vlm_latency_s=(0.3, 0.3), seg_latency_s=0.05, mu_noise=0.02,
                vlm_bias=parse_vlm_bias("preset", seed=1),
                camera=CameraConfig(width=212, height=120, fx=107.0, fy=107.0, pitch_deg=25.0),
                lidar=LidarConfig(beams=32, columns=256),
            )  # fmt: skip
            await asyncio.sleep(1.0)
        finally:
            stop.set()
            await service
            watcher.cancel()
            await asyncio.gather(watcher, return_exceptions=True)
            await vlm.aclose()
    wall = time.monotonic() - t0
    assert counts["odom"] > 1000, counts
    params = cfg.learning.traction_params()
    snow = [m for m in orch.cache.materials if orch.cache.fleet_name(m) == "snow"]
    assert snow, f"no snow in the cache: {[orch.cache.fleet_name(m) for m in orch.cache.materials]}"
    post = orch.cache.posterior_of(snow[0], params)
    # The biased VLM said about 0.5 (preset +0.3, words' spread 0.1); the wheels say
    # 0.2 (see the fast test below).
    assert post.prior_mean > 0.35, post
    assert post.n >= 2, post
    assert post.used == pytest.approx(0.2, abs=0.03), post
    assert orch.stats["slip_evidence"] >= 2
    # The snow ramp is lethal in truth; the map must say so where it has it.
    g = trav.grid
    assert g is not None
    gt = ground_truth(scene)
    di, dj = gt.spec.offset_of(g.spec)
    occ = g.layers["occupancy"].astype(np.float64)
    ramp = gt.ramp_mask
    ii, jj = np.nonzero(ramp)
    vals = [occ[i - di, j - dj] for i, j in zip(ii, jj, strict=True)
            if 0 <= i - di < occ.shape[0] and 0 <= j - dj < occ.shape[1]]  # fmt: skip
    vals = [v for v in vals if v >= 0]
    assert vals
    assert float(np.mean(np.array(vals) == 100)) > 0.8, (
        f"snow ramp lethal share {np.mean(np.array(vals) == 100):.2f} of {len(vals)}"
    )
    print(
        f"wall {wall:.1f} s, sim counts {counts}, slip stats {orch.stats['slip_evidence']}, {post}"
    )


class _Idle:
    """Recogniser and segmenter that are never asked: no camera frames in this test."""

    async def recognize(self, *a: object, **k: object) -> object:
        raise AssertionError("not asked")

    async def segment(self, *a: object, **k: object) -> object:
        raise AssertionError("not asked")

    async def aclose(self) -> None:
        return None


@pytest.mark.timeout(300)  # a cold numba cache compiles every kernel in warm_up first
async def test_the_sim_odometry_teaches_the_service_snow_fast() -> None:
    """The fast tier: the map as the LiDAR and the biased VLM would leave it (the ramp's
    surface, snow at 0.5), and the simulator's own drive — :class:`Simulator` events
    encoded by :func:`service.sim_node.odom_messages`, as the sim node publishes them —
    ``tf``, ``sensors/odom`` and ``sensors/cmd_vel`` over real Zenoh, 10x compressed."""
    scene = parse_scene(SNOW_RAMP)
    sim = Simulator(scene, camera_rate_hz=None, lidar_rate_hz=None, odom_rate_hz=ODOM_HZ)
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys()
    cfg = ServiceConfig()
    async with Bus.open(BusConfig(listen=(ep,), shared_memory=False)) as sbus:
        idle = _Idle()
        orch = Orchestrator(cfg, sbus, keys, idle, idle)  # type: ignore[arg-type]
        orch.warm_up()
        guess = MaterialGuess(name="packed snow", mu=0.5)
        (snow,) = orch.cache.update(MaterialAnswer(materials=(guess,), latency_s=1, model="t"), 0)
        rng = np.random.default_rng(0)
        x = rng.uniform(0.0, 9.0, 60000)
        y = rng.uniform(-2.5, 2.5, x.size)
        z = sim.terrain.height(x, y) + rng.normal(0, 0.005, x.size)
        orch.map.integrate_scan(np.column_stack([x, y, z]).astype(np.float32), np.eye(4), 0.0)
        L = orch.map.grid.layers
        on_ramp = np.isfinite(L["alpha"]) & (L["zmean"] > 0.03)
        L["material"][on_ramp] = snow
        L["fric_o"][on_ramp] = friction_occupancy(0.5)
        L["fric_c"][on_ramp] = 0.8
        stop = asyncio.Event()
        service = asyncio.create_task(orch.run(stop))
        try:
            async with Bus.open(BusConfig(connect=(ep,), shared_memory=False)) as rbus:
                tf, odom, cmd = (rbus.publisher(k) for k in (keys.tf, keys.odom, keys.cmd_vel))
                assert await odom.wait_matching()
                t0 = time.time_ns()
                for n, ev in enumerate(sim.events(), start=1):
                    assert isinstance(ev, OdomSample)
                    stamp = t0 + ev.stamp_ns
                    T = sim.pose_at(ev.t)
                    tf.put(encode(Transform(stamp_ns=stamp, parent=FRAME_MAP, child=FRAME_BASE,
                                            matrix=T)))  # fmt: skip
                    o, c = odom_messages(ev, stamp)
                    odom.put(encode(o))
                    cmd.put(encode(c))
                    if n % 5 == 0:
                        await asyncio.sleep(0.01)  # 50 Hz odometry, 10x compressed
                await asyncio.sleep(0.5)
        finally:
            stop.set()
            await service
    post = orch.cache.posterior_of(snow, cfg.learning.traction_params())
    assert post.n >= 2, (post, orch.stats)
    # From the VLM's 0.5 to the truth, 0.2, within 0.03 (the estimator's claim). The
    # climb stalls within 0.4 m of the ramp's foot, where the map's pitch (its heights
    # 0.5 m ahead and behind, service ground_under) straddles the kink and reads low:
    # with that pitch in the force balance mu read 0.15-0.17; the pose's pitch is
    # the body's (workers/traction.py, docs/DESIGN.md "Which pitch").
    assert post.used == pytest.approx(0.2, abs=0.03), post
    assert orch.stats["slip_evidence"] >= 2
