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
    return time.perf_counter() - t0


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
