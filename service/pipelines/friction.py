"""The friction pipeline: camera frame -> segmentation -> projection -> friction window.

Improved mode segments the newest frame with the friction cache's prompts at
the segmenter's own rate, whatever the VLM is doing. A reply is checked
against its request (:func:`workers.perception.validate.check_segmentation`)
before it touches the map; a bad one is counted and skipped.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.errors import SchemaError
from service.pipelines.camera import CameraFrame, CameraPairing
from service.pipelines.context import Runtime
from service.pipelines.publish import MapPublisher
from service.pipelines.vlm import VlmScheduler
from workers.friction import project_masks
from workers.grid import Window
from workers.perception.errors import PerceptionError
from workers.perception.protocols import SegmentationOutput, Segmenter
from workers.perception.validate import check_segmentation

__all__ = ["FrictionPipeline"]

log = logging.getLogger(__name__)


class FrictionPipeline:
    """Owns the segmenter; writes the friction layers of the map."""

    def __init__(
        self,
        rt: Runtime,
        segmenter: Segmenter,
        camera: CameraPairing,
        vlm: VlmScheduler,
        publisher: MapPublisher,
    ) -> None:
        self.rt = rt
        self.segmenter = segmenter
        self.camera = camera
        self.vlm = vlm
        self.publisher = publisher

    async def segment_and_fuse(self, frame: CameraFrame, prompts: list[tuple[int, str]]) -> bool:
        """Segment ``frame`` for ``prompts`` (cache id, prompt) and fuse what was found.

        Returns whether the map changed.
        """
        rt = self.rt
        if not prompts:
            return False
        texts = [p for _, p in prompts]
        try:
            # asyncio.timeout, not wait_for: on Python 3.11 wait_for hands back the
            # segmenter's own result or error when it ends as this task is cancelled
            # (a worker pool failing at shutdown), and the cancellation is lost.
            async with asyncio.timeout(rt.cfg.segmenter.timeout_s):
                out: SegmentationOutput = await self.segmenter.segment(
                    frame.rgb, texts, stamp_ns=frame.stamp_ns
                )
            out = check_segmentation(out, texts, frame.depth.shape[:2])
        except (PerceptionError, TimeoutError, SchemaError, ValueError) as exc:
            rt.stats["seg_failures"] += 1
            why = str(exc) or type(exc).__name__
            rt.warn.warning("segmentation", type(exc).__name__, f"frame skipped: {why}")
            return False
        keep = [k for k in range(len(prompts)) if out.masks[k].any()]  # empty mask: not there
        valid = (frame.depth > 0) & np.isfinite(frame.depth)
        ground = valid[valid.shape[0] // 3 :]
        if ground.any():
            covered = out.masks[:, valid.shape[0] // 3 :].any(axis=0)
            self.vlm.unexplained = float((ground & ~covered).sum() / ground.sum())
        if not keep:
            return False
        ids = np.array([prompts[k][0] for k in keep], dtype=np.int64)
        mu = np.array([rt.cache.mu_of(int(i)) for i in ids], dtype=np.float64)
        fused = await rt.guard(
            f"camera frame {frame.stamp_ns}",
            self._project_and_fuse(
                frame, masks=out.masks[keep], confidences=out.confidences, keep=keep, ids=ids, mu=mu
            ),
        )
        if fused is None:
            return False
        rt.stats["frames_segmented"] += 1
        self.publisher.friction_changed()
        rt.fusion_wake.set()
        return True

    async def _project_and_fuse(
        self,
        frame: CameraFrame,
        *,
        masks: npt.NDArray[np.bool_],
        confidences: Any,
        keep: list[int],
        ids: npt.NDArray[np.int64],
        mu: npt.NDArray[np.float64],
    ) -> Window:
        """Eqs. 4-10 in worker threads: the projection, pure and the costly part,
        runs outside the map lock (so it overlaps the geometry kernels on another
        core); covering the camera's reach and fusing hold it."""
        rt = self.rt
        spec, surface = await rt.in_map(
            lambda: rt.map.begin_friction(frame.T_w_c), who="camera_begin"
        )
        obs = await asyncio.to_thread(
            project_masks, masks, np.asarray(confidences, dtype=np.float32)[keep], frame.depth,
            frame.intrinsics, frame.T_w_c, spec, rt.map.params.friction, surface_z=surface,
        )  # fmt: skip
        window: Window = await rt.in_map(
            lambda: rt.map.end_friction(
                spec, obs, mu=mu, material_ids=ids, stamp_s=frame.stamp_ns * 1e-9
            ),
            who="camera_fuse",
        )
        return window

    async def run(self) -> None:
        """Improved mode: every frame, the cached prompts; the VLM only when due.

        The scheduler sees every frame this pipeline takes, after its
        segmentation, so "unexplained ground" is judged on that frame.
        """
        while True:
            frame = await self.camera.next_frame()
            prompts = self.rt.cache.prompts(self.rt.clock())
            if not prompts:
                self.rt.stats["frames_skipped"] += 1
            else:
                await self.segment_and_fuse(frame, prompts)
            self.vlm.maybe_ask(frame)
