"""A slow VLM (a self-hosted model on a busy GPU) no longer starves the map.

``travmap demo --vlm-latency 20,30`` against the old fixed 20 s timeout: every
request timed out, was retried and failed, and no frame was segmented in the
whole run. Here the same situation, scaled down (answers in 1.5 s, a first
timeout of 0.6 s), on the real robot node (simulator, VLM simulator over HTTP,
segmentation worker) and the real service with the client ``travmap serve``
builds from its configuration.
"""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pytest

from schemas.codec import decode
from schemas.messages import GridMap
from service.cli.demo import free_port
from service.cli.serve import vlm_client
from service.perception import PoolSegmenter as ZenohSegmenter
from service.pipelines import Orchestrator
from service.runtime.bus import Bus, BusConfig
from service.runtime.config import ServiceConfig
from service.runtime.keys import Keys
from service.sim_node import run_sim_node
from tests.integration.test_service import SMALL_CAMERA, SMALL_LIDAR, _scene


async def _run(cfg: ServiceConfig) -> tuple[dict[str, int], Any, GridMap | None]:
    port, vport = free_port(), free_port()
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys()
    cfg = cfg.replace(vlm={"base_url": f"http://127.0.0.1:{vport}/v1", "min_interval_s": 0.2})
    last: list[GridMap] = []
    async with Bus.open(BusConfig(listen=(ep,), shared_memory=False)) as sbus:
        vlm = vlm_client(cfg)
        orch = Orchestrator(cfg, sbus, keys, vlm, ZenohSegmenter(sbus, keys, timeout_s=2.0))
        stop = asyncio.Event()
        service = asyncio.create_task(orch.run(stop))
        sub = sbus.subscribe(keys.map_traversability, maxsize=4)

        async def watch() -> None:
            async for s in sub:
                last[:] = [decode(s.payload, GridMap)]

        watcher = asyncio.create_task(watch())
        await run_sim_node(
            _scene(waypoints=[[0.0, 0.0], [4.0, 0.0]]),  # 8 s of driving
            BusConfig(connect=(ep,), shared_memory=False),
            vlm_port=vport, vlm_latency_s=(1.5, 1.5), seg_latency_s=0.05, mu_noise=0.05,
            camera=SMALL_CAMERA, lidar=SMALL_LIDAR,
        )  # fmt: skip
        await asyncio.sleep(0.5)
        stop.set()
        await service
        watcher.cancel()
        await asyncio.gather(watcher, return_exceptions=True)
        stats = vlm.stats()
        await vlm.aclose()
    return dict(orch.stats), stats, last[0] if last else None


@pytest.mark.timeout(120)
async def test_a_slow_vlm_is_waited_for_and_frames_are_segmented() -> None:
    cfg = ServiceConfig().replace(
        vlm={"timeout_s": 0.6, "timeout_min_s": 0.6, "timeout_max_s": 10.0, "max_retries": 3}
    )
    counters, vlm, grid = await _run(cfg)
    assert vlm.timeouts >= 1  # the first attempt was too impatient ...
    assert vlm.answers >= 1  # ... the next ones waited long enough
    assert counters["frames_segmented"] > 5, counters
    # Beside and behind the robot, where the camera never looked, the slope is
    # costed with the assumed mu: the map is not blind there.
    assert grid is not None
    occ, assumed = grid.layers["occupancy"], grid.layers["assumed"]
    assert int(np.count_nonzero(assumed)) > 50
    assert int(np.count_nonzero((occ >= 0) & ~assumed)) > 50  # and friction where it looked
