"""Compile every numba kernel into its on-disk cache before the suite starts.

``make test`` runs this once before pytest: on a fresh clone numba's cache is
cold, and the first process to call a kernel compiles it (20-60 s on a loaded
2-core machine). Without this step that cost lands in whichever test runs
first (a ``serve`` process timed on its health, a signal test timed on its
start), and under pytest-xdist in every worker at once. Each process after
this one loads the kernels from ``__pycache__`` in about a second.

It runs the kernels as the service does at start (both modes'
:meth:`Orchestrator.warm_up`, the bag mapper's, the PointCloud2 compaction)
plus the few only the readers and interpolation call.

Run: ``python tests/warm_kernels.py`` (prints the seconds it took).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from types import SimpleNamespace

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def warm() -> float:
    """Compile (or load) the kernels; the seconds it took."""
    t0 = time.perf_counter()
    from service.pipelines.context import map_params_from_config
    from service.pipelines.orchestrator import Orchestrator
    from service.ros2.kernels import warm_up as warm_ros2
    from service.runtime.config import ServiceConfig
    from workers.terrain_map import TerrainMap

    warm_ros2()
    for mode in ("improved", "paper"):
        cfg = ServiceConfig().replace(service={"mode": mode})
        params = map_params_from_config(cfg)
        # warm_up reads only ``self.rt.map.params``: no bus, no tasks.
        fake = SimpleNamespace(rt=SimpleNamespace(map=TerrainMap(params)))
        Orchestrator.warm_up(fake)  # type: ignore[arg-type]
    from service.pipelines.planning import Planner

    Planner.warm_up()
    _warm_readers()
    _warm_checked_clouds()
    return time.perf_counter() - t0


def _warm_checked_clouds() -> None:
    """What the service's own warm-up leaves out and most test modules call: the
    non-finite check on float32 and float64 clouds (the service passes
    ``assume_finite``), the range gate without a pose, and the fit with normals."""
    import numpy as np

    from schemas.grid import GridSpec
    from workers.geometry import N_MOMENTS, SlopeParams, accumulate_moments, fit_slope
    from workers.grid import Window

    spec = GridSpec(origin_x=-2.0, origin_y=-2.0, resolution=0.5, width=8, height=8)
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-1.5, 1.5, (200, 2)), rng.normal(0, 0.01, 200)])
    for dtype in (np.float32, np.float64):
        moments = np.zeros((*spec.shape, N_MOMENTS))
        zmin = np.full(spec.shape, np.inf, dtype=np.float32)
        zmax = np.full(spec.shape, -np.inf, dtype=np.float32)
        accumulate_moments(moments, zmin, zmax, spec, pts.astype(dtype))
        accumulate_moments(moments, zmin, zmax, spec, pts.astype(dtype), max_range=10.0)
        fit_slope(
            moments, zmin, zmax, Window.full(spec.shape), SlopeParams(),
            resolution=spec.resolution,
        )  # fmt: skip


def _warm_readers() -> None:
    """The LZF decoder of compressed PCD files."""
    import numpy as np

    from workers import pointcloud_io

    kernel = getattr(pointcloud_io, "_lzf_kernel", None)
    if kernel is not None:
        # As the reader calls it: a read-only view of the file's bytes; a literal run of 3.
        src = np.frombuffer(bytes([2, 97, 98, 99]), dtype=np.uint8)
        dst = np.empty(3, dtype=np.uint8)
        kernel(src, dst)


if __name__ == "__main__":
    print(f"numba kernels warm in {warm():.1f} s", flush=True)
