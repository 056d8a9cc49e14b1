"""Friction learnt from wheel slip, through the running service on real Zenoh.

The map holds a 15 deg snow descent that the VLM called 0.5 (drivable,
O ~ 78). The robot (workers.sim.slip: traction-limited, noisy pose and
wheel odometry) drives down it and slides (true mu 0.2). Its tf and
``sensors/odom`` go over a real loopback session into the real
Orchestrator; the snow cells must turn lethal in the next traversability
grid, health must count the slide, and ``map/explain`` must say where the
cell's mu comes from.
"""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

from schemas.codec import decode, encode
from schemas.messages import CellExplanationMsg, CellQuery, GridMap, GridWindow, Transform, Twist
from schemas.windows import GridAssembler
from service.pipelines import Orchestrator
from service.runtime.bus import Bus, BusConfig
from service.runtime.config import ServiceConfig
from service.runtime.keys import Keys
from tests.conftest import eventually, free_tcp_port
from workers.friction import friction_occupancy
from workers.perception.protocols import MaterialAnswer, MaterialGuess
from workers.sim.slip import ProfileSegment, SlipDriveParams, simulate_slip_drive

SLOPE = math.radians(-15.0)  # descending along +x
LENGTH = 6.0


class _Idle:
    """Recogniser and segmenter that are never asked: no camera frames in this test."""

    async def recognize(self, *a: object, **k: object) -> object:
        raise AssertionError("not asked")

    async def segment(self, *a: object, **k: object) -> object:
        raise AssertionError("not asked")

    async def aclose(self) -> None:
        return None


def _ramp_cloud() -> np.ndarray:
    """The ramp's surface as a LiDAR would sample it: z = x tan(slope), world frame."""
    rng = np.random.default_rng(0)
    x = rng.uniform(-1.0, LENGTH * math.cos(SLOPE) + 1.0, 40000)
    y = rng.uniform(-2.0, 2.0, 40000)
    z = np.clip(x, 0.0, None) * math.tan(SLOPE) + rng.normal(0, 0.005, x.size)
    return np.column_stack([x, y, z]).astype(np.float32)


def _pose(p: np.ndarray, alpha: float) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(alpha), math.sin(alpha)
    T[:3, :3] = [[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]]  # x forward, pitched by alpha
    T[:3, 3] = p
    return T


@pytest.mark.timeout(300)  # a cold numba cache compiles every kernel in warm_up first
async def test_a_slide_on_snow_makes_it_lethal_in_the_next_grid() -> None:
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys()
    cfg = ServiceConfig()
    async with Bus.open(BusConfig(listen=(ep,), shared_memory=False)) as sbus:
        idle = _Idle()
        orch = Orchestrator(cfg, sbus, keys, idle, idle)  # type: ignore[arg-type]
        # The map as the LiDAR and the camera left it: the ramp's slope, snow at the VLM's 0.5.
        guess = MaterialGuess(name="packed snow", mu=0.5)
        (snow,) = orch.cache.update(MaterialAnswer(materials=(guess,), latency_s=1, model="t"), 0)
        orch.map.integrate_scan(_ramp_cloud(), np.eye(4), 0.0)
        L = orch.map.grid.layers
        on_ramp = np.isfinite(L["alpha"]) & (np.abs(L["zmean"]) > 0.05)
        L["material"][on_ramp] = snow
        L["fric_o"][on_ramp] = friction_occupancy(0.5)
        L["fric_c"][on_ramp] = 0.8
        orch.rt.fusion_wake.set()  # as the geometry pipeline does after a scan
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
        try:
            # The first grid waits for warm_up's compiles on a cold cache: a condition, not a clock.
            assert await eventually(lambda: trav.grid is not None, timeout_s=240.0)
            async with Bus.open(BusConfig(connect=(ep,), shared_memory=False)) as rbus:
                tf = rbus.publisher(keys.tf)
                odom = rbus.publisher(keys.odom)
                assert await odom.wait_matching()
                d = simulate_slip_drive(
                    [ProfileSegment(length_m=LENGTH, alpha_rad=SLOPE, material=0, mu=0.2)],
                    drive=SlipDriveParams(v0=0.3), seed=4,
                )  # fmt: skip
                t0 = time.time_ns()
                for k in range(len(d.t_s)):
                    stamp = t0 + int(d.t_s[k] * 1e9)
                    T = _pose(d.position_w[k], float(d.alpha[k]))
                    tf.put(encode(Transform(stamp_ns=stamp, parent="map", child="base_link",
                                            matrix=T)))  # fmt: skip
                    v = np.array([d.v_wheel[k], 0.0, 0.0])
                    tw = Twist(stamp_ns=stamp, frame="base_link", linear=v, angular=np.zeros(3))
                    odom.put(encode(tw))
                    await asyncio.sleep(0.004)  # 50 Hz odometry, 5x compressed

                def lethal_share() -> float:
                    g = trav.grid
                    if g is None:
                        return 0.0
                    o = g.layers["occupancy"]
                    snow_cells = (L["material"] == snow)[: o.shape[0], : o.shape[1]]
                    return float((o[snow_cells] == 100).mean()) if snow_cells.any() else 0.0

                assert await eventually(lambda: orch.stats["slides"] >= 1, timeout_s=10.0)
                assert await eventually(lambda: lethal_share() > 0.9, timeout_s=10.0), (
                    f"snow cells lethal: {lethal_share():.2f}"
                )
                post = orch.cache.posterior_of(snow, cfg.learning.traction_params())
                assert abs(post.mean - 0.2) <= 0.03
                assert post.slid
                (reply,) = await sbus.get(keys.map_explain, encode(CellQuery(x=3.0, y=0.0)))
                fields = decode(reply.payload, CellExplanationMsg).fields
                assert "VLM 0.50" in str(fields["mu_source"])
                assert "slip observations" in str(fields["mu_source"])
                assert "SLID" in str(fields["mu_source"])
        finally:
            stop.set()
            await service
            watcher.cancel()
            await asyncio.gather(watcher, return_exceptions=True)
