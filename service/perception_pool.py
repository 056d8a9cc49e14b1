"""Kept for callers of the first pool: see :mod:`service.perception`.

``ZenohSegmenter`` is now :class:`service.perception.PoolSegmenter` (load
sharing, failover, seam checks) and ``SegmentationWorker`` is
:class:`service.perception.SegmentWorker` (a per-worker queryable).
"""

from __future__ import annotations

from service.perception.client import PoolSegmenter as ZenohSegmenter
from service.perception.worker import SegmentWorker as SegmentationWorker

__all__ = ["SegmentationWorker", "ZenohSegmenter"]
