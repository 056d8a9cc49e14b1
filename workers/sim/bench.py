"""Render timings of the simulated sensors (targets: <= 60 ms per 848x480 RGB-D frame and
per 128x1024 LiDAR scan, one core).

``python -m workers.sim.bench`` prints them. Elementwise numpy is single-threaded;
run with ``OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1`` so the few small matrix
products are too.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import numpy as np

from workers.sim.raycast import cast_camera, cast_lidar, cast_rays_reference, lidar_rays
from workers.sim.scene import Scene, paper_arena
from workers.sim.simulator import Simulator

__all__ = ["RenderTimings", "render_timings"]


@dataclass(frozen=True, slots=True, kw_only=True)
class RenderTimings:
    """Median milliseconds over ``n`` poses along the path.

    camera_ms, lidar_ms: a whole event (RGB, noisy depth, labels / noisy points, labels).
    camera_cast_ms, lidar_cast_ms: the fast ray casts alone.
    camera_reference_ms, lidar_reference_ms: the float64 every-ray-against-every-wedge
    reference cast of the same rays (the speed-up is the ratio).
    """

    n: int
    camera_ms: float
    lidar_ms: float
    camera_cast_ms: float
    lidar_cast_ms: float
    camera_reference_ms: float
    lidar_reference_ms: float

    def report(self) -> str:
        return (
            f"camera 848x480 RGB-D frame: {self.camera_ms:6.1f} ms "
            f"(cast {self.camera_cast_ms:.1f} ms, reference cast {self.camera_reference_ms:.0f} "
            f"ms, x{self.camera_reference_ms / self.camera_cast_ms:.0f})\n"
            f"LiDAR 128x1024 scan:        {self.lidar_ms:6.1f} ms "
            f"(cast {self.lidar_cast_ms:.1f} ms, reference cast {self.lidar_reference_ms:.0f} "
            f"ms, x{self.lidar_reference_ms / self.lidar_cast_ms:.0f})\n"
            f"median of {self.n} poses along the path"
        )


def _ms(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return (time.perf_counter() - t0) * 1e3


def render_timings(
    scene: Scene | None = None, *, n: int = 10, reference: bool = True
) -> RenderTimings:
    """Time the default sensors at ``n`` poses spread along ``scene``'s path (default: paper arena).

    ``reference=False`` skips the slow reference casts (reported as NaN).
    """
    sim = Simulator(paper_arena() if scene is None else scene)
    times = [sim.duration_s * (k + 0.5) / n for k in range(n)]
    sim.camera_frame(0)  # warm-up: first-call allocations
    sim.lidar_scan(0)
    cam: list[float] = []
    lid: list[float] = []
    cam_cast: list[float] = []
    lid_cast: list[float] = []
    cam_ref: list[float] = []
    lid_ref: list[float] = []
    intr = sim.intrinsics
    el, az = sim.lidar.elevation(), sim.lidar.azimuth()
    rays_c, rays_l = intr.rays(), lidar_rays(el, az)
    for t in times:
        seq = round(t * 10)
        cam.append(_ms(partial(sim.camera_frame, seq)))
        lid.append(_ms(partial(sim.lidar_scan, seq)))
        T_c, T_l = sim.camera_pose_at(seq / 10), sim.lidar_pose_at(seq / 10)
        cam_cast.append(_ms(partial(cast_camera, sim.wedges, T_c, intr)))
        lid_cast.append(_ms(partial(cast_lidar, sim.wedges, T_l, el, az)))
        if reference:
            d_c, d_l = rays_c @ T_c[:3, :3].T, rays_l @ T_l[:3, :3].T
            cam_ref.append(_ms(partial(cast_rays_reference, sim.wedges, T_c[:3, 3], d_c)))
            lid_ref.append(_ms(partial(cast_rays_reference, sim.wedges, T_l[:3, 3], d_l)))

    def med(xs: list[float]) -> float:
        return statistics.median(xs) if xs else float(np.nan)

    return RenderTimings(
        n=n,
        camera_ms=med(cam),
        lidar_ms=med(lid),
        camera_cast_ms=med(cam_cast),
        lidar_cast_ms=med(lid_cast),
        camera_reference_ms=med(cam_ref),
        lidar_reference_ms=med(lid_ref),
    )


if __name__ == "__main__":
    print(render_timings().report())
