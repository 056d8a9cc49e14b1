"""Perception across the bus: worker processes and the pool clients that use them.

* :mod:`service.perception.worker`: the worker runtime (a queryable per
  worker, a liveliness token with name, backend and capacity, load and health).
* :mod:`service.perception.client`: :class:`PoolSegmenter` and
  :class:`PoolRecognizer`, the Protocols over a pool, with load sharing,
  failover and the seam checks.
* :mod:`service.perception.frames`: JPEG or raw frames in requests.
* :mod:`service.perception.backends`: which local backend a worker serves.
"""

from __future__ import annotations

from service.perception.client import (
    PoolClient,
    PoolRecognizer,
    PoolSegmenter,
    WorkerPool,
    pool_report,
)
from service.perception.worker import FAULTS, PerceptionWorker, RecognizeWorker, SegmentWorker

__all__ = [
    "FAULTS",
    "PerceptionWorker",
    "PoolClient",
    "PoolRecognizer",
    "PoolSegmenter",
    "RecognizeWorker",
    "SegmentWorker",
    "WorkerPool",
    "pool_report",
]
