"""A sensor message's pose (service/pipelines/context.py, ``Runtime.wait_pose``): the
pose at its stamp, waited for as a tf2 message filter waits, never the nearest one
while the right one may still come.

Found in `travmap demo` under load: the simulator publishes tf at each sensor stamp
and at 50 Hz for odometry. When the 50 Hz pose came before the scan's own, the
nearest pose (up to 50 ms old) was taken at once; at a ramp's foot the pitch of that
instant tilted the scan, and its far points made swaths of false steps (RMSE 51
against 21 in the loaded demo).
"""

from __future__ import annotations

import asyncio

import numpy as np

from service.friction_cache import FrictionCache
from service.pipelines.context import Runtime, map_params_from_config
from service.runtime.config import ServiceConfig
from service.runtime.keys import Keys
from service.runtime.poses import PoseBuffer
from workers.terrain_map import TerrainMap

MS = 1_000_000


def _pitched(deg: float, x: float) -> np.ndarray:
    a = np.radians(deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[0, 3] = x
    return T


def _runtime(pose_wait_s: float = 0.2) -> Runtime:
    base = ServiceConfig()
    cfg = base.model_copy(
        update={"service": base.service.model_copy(update={"pose_wait_s": pose_wait_s})}
    )
    return Runtime(
        cfg=cfg, bus=None, keys=Keys(), map=TerrainMap(map_params_from_config(cfg)),  # type: ignore[arg-type]
        poses=PoseBuffer(), cache=FrictionCache(), spawn=lambda coro, name: None,
    )  # fmt: skip


async def test_a_scan_waits_for_its_own_pose_not_the_odometry_pose_before_it() -> None:
    rt = _runtime()
    rt.poses.add("map", "lidar", 980 * MS, _pitched(0.0, 0.0))  # odometry, 20 ms before
    stamp = 1000 * MS

    async def pose_arrives() -> None:
        await asyncio.sleep(0.03)  # the scan's own tf, 30 ms after the scan
        rt.poses.add("map", "lidar", stamp, _pitched(15.0, 0.01))
        rt.pose_arrived.set()

    task = asyncio.create_task(pose_arrives())
    T = await rt.wait_pose("lidar", stamp)
    await task
    assert T is not None
    # the pitched pose of the scan's instant, not the flat one 20 ms before
    np.testing.assert_allclose(T, _pitched(15.0, 0.01), atol=1e-9)


async def test_with_no_pose_at_the_stamp_the_nearest_is_taken_at_the_deadline() -> None:
    rt = _runtime(pose_wait_s=0.05)
    rt.poses.add("map", "lidar", 980 * MS, _pitched(0.0, 0.0))
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    T = await rt.wait_pose("lidar", 1000 * MS)
    assert loop.time() - t0 >= 0.045  # it waited for the pose of the stamp
    assert T is not None
    np.testing.assert_allclose(T, _pitched(0.0, 0.0))
    # bracketed (a velocity): never the nearest one
    assert await rt.wait_pose("lidar", 1000 * MS, bracketed=True) is None


async def test_between_two_poses_the_interpolated_one_is_taken_at_once() -> None:
    rt = _runtime(pose_wait_s=5.0)
    rt.poses.add("map", "lidar", 980 * MS, _pitched(0.0, 0.0))
    rt.poses.add("map", "lidar", 1020 * MS, _pitched(0.0, 0.04))
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    T = await rt.wait_pose("lidar", 1000 * MS)
    assert loop.time() - t0 < 1.0
    assert T is not None
    assert abs(T[0, 3] - 0.02) < 1e-9
