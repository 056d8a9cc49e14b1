"""Camera pairing: colour + depth + intrinsics + pose -> the newest :class:`CameraFrame`.

Colour and depth arrive on separate keys and are paired by exact stamp. Only
the newest complete frame is kept: perception is slower than the camera, and
a frame replaced before anyone took it is counted as skipped.

A pair perception cannot use (mono8, empty, depth or intrinsics at another
size) is counted in ``bad_frames`` and skipped. A jump back in time (bag
loop) clears the unpaired images: otherwise each new image would be the
oldest in its store and deleted at once, for ever.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.messages import CameraInfo, DepthImage, Image
from service.pipelines.context import Runtime
from service.runtime.clock_jump import ClockJumpDetector
from workers.friction import CameraIntrinsics
from workers.perception.validate import CameraFrameError, check_camera_frame

__all__ = ["CameraFrame", "CameraPairing"]

log = logging.getLogger(__name__)

#: Unpaired colour or depth images kept per stream, waiting for their partner.
_UNPAIRED = 4


@dataclass(frozen=True, slots=True)
class CameraFrame:
    """One colour+depth pair with everything needed to project it.

    rgb: (H, W, 3) uint8; depth: (H, W) float32 metres (0 or NaN: no depth);
    T_w_c: 4x4 camera optical frame -> world; recv_s: the runtime clock at pairing.
    """

    stamp_ns: int
    rgb: npt.NDArray[np.uint8]
    depth: npt.NDArray[np.float32]
    intrinsics: CameraIntrinsics
    T_w_c: npt.NDArray[np.float64]
    recv_s: float


class CameraPairing:
    """Owns ``sensors/camera/*``; offers the newest posed frame to perception."""

    def __init__(self, rt: Runtime) -> None:
        self.rt = rt
        self.latest: CameraFrame | None = None
        #: Increases with every new frame (the VLM scheduler watches it).
        self.latest_seq = 0
        self._wake = asyncio.Event()
        self._color: dict[int, Image] = {}
        self._depth: dict[int, DepthImage] = {}
        self.info: CameraInfo | None = None
        self.clock = ClockJumpDetector(rt.cfg.service.clock_jump_s, "camera")

    async def add(self, msg: Image | DepthImage) -> None:
        """One colour or depth image; pairs it when its partner is there."""
        if self.clock.observe(msg.stamp_ns):
            self.rt.stats["clock_jumps"] += 1
            self._color.clear()
            self._depth.clear()
        store: dict[int, Any] = self._color if isinstance(msg, Image) else self._depth
        store[msg.stamp_ns] = msg
        while len(store) > _UNPAIRED:
            del store[min(store)]
        await self._pair(msg.stamp_ns)

    async def _pair(self, stamp_ns: int) -> None:
        rt = self.rt
        color = self._color.get(stamp_ns)
        depth = self._depth.get(stamp_ns)
        if color is None or depth is None or self.info is None:
            return
        del self._color[stamp_ns], self._depth[stamp_ns]
        rt.stats["frames_camera"] += 1
        info = self.info
        try:
            check_camera_frame(
                color.encoding, color.data.shape, depth.data.shape, (info.width, info.height)
            )
        except CameraFrameError as exc:
            rt.stats["bad_frames"] += 1
            rt.warn.warning(
                "camera", type(exc).__name__, f"skipping camera frame {stamp_ns}: {exc}"
            )
            return
        T = await rt.wait_pose(depth.frame, stamp_ns)
        if T is None:
            rt.stats["no_pose"] += 1
            return
        rgb = color.data if color.encoding == "rgb8" else color.data[..., ::-1]
        try:
            intr = CameraIntrinsics.from_matrix(info.K, info.width, info.height)
            metres = depth.metres()
        except ValueError as exc:
            rt.skip("camera", f"camera frame {stamp_ns}", exc)
            return
        if self.latest is not None:
            rt.stats["frames_skipped"] += 1  # replaced before anyone took it
        self.latest = CameraFrame(stamp_ns, np.ascontiguousarray(rgb), metres, intr, T, rt.clock())
        self.latest_seq += 1
        self._wake.set()

    async def next_frame(self) -> CameraFrame:
        """The newest frame, waiting for one; it is taken (nobody else gets it)."""
        while self.latest is None:
            self._wake.clear()
            await self._wake.wait()
        frame, self.latest = self.latest, None
        return frame

    async def run_images(self, sub: Any, kind: type[Image] | type[DepthImage]) -> None:
        async for sample in sub:
            msg = self.rt.decode(sample, kind)
            if msg is not None:
                await self.add(msg)

    async def run_info(self, sub: Any) -> None:
        async for sample in sub:
            msg = self.rt.decode(sample, CameraInfo)
            if msg is not None:
                self.info = msg
