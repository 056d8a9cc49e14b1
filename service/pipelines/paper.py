"""The paper's pipeline (``--mode paper``): VLM, then SAM, then projection, one image at a time.

Frames that arrive while an image is in flight are skipped (only the newest
is kept), as in the paper, where real time meant one image per 3-6 s.
"""

from __future__ import annotations

from service.pipelines.camera import CameraPairing
from service.pipelines.friction import FrictionPipeline
from service.pipelines.vlm import VlmScheduler

__all__ = ["PaperPipeline"]


class PaperPipeline:
    """Drives the VLM and the friction pipeline in the paper's order."""

    def __init__(
        self, camera: CameraPairing, vlm: VlmScheduler, friction: FrictionPipeline
    ) -> None:
        self.camera = camera
        self.vlm = vlm
        self.friction = friction

    async def run(self) -> None:
        cache = self.friction.rt.cache
        while True:
            frame = await self.camera.next_frame()
            ids = await self.vlm.ask(frame)
            if not ids:
                continue
            prompts = [(i, cache.materials[i].prompt) for i in ids]
            await self.friction.segment_and_fuse(frame, prompts)
