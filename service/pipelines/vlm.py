"""The VLM scheduler: when to ask the VLM, and what to write into the friction cache.

Improved mode keeps the VLM off the critical path. It is asked only when the
cache is empty, the robot moved, ground pixels are unexplained, the colours
changed, or the answer is stale; at most ``vlm.max_in_flight`` requests run
at once. An answer only ever writes into the friction cache (and is
published on ``perception/materials``); segmentation reads the cache.
"""

from __future__ import annotations

import logging

import numpy as np
import numpy.typing as npt

from schemas.codec import encode
from schemas.messages import MaterialEstimate, MaterialInfo
from service.pipelines.camera import CameraFrame
from service.pipelines.context import Runtime
from workers.perception.errors import PerceptionError
from workers.perception.protocols import MaterialRecognizer

__all__ = ["VlmScheduler", "colour_histogram"]

log = logging.getLogger(__name__)


def colour_histogram(rgb: npt.NDArray[np.uint8]) -> npt.NDArray[np.float64]:
    """A coarse, normalised joint colour histogram of the lower (ground) half."""
    lower = rgb[rgb.shape[0] // 2 :: 4, ::4].reshape(-1, 3) // 64
    idx = lower[:, 0].astype(np.int64) * 16 + lower[:, 1] * 4 + lower[:, 2]
    h: npt.NDArray[np.float64] = np.bincount(idx, minlength=64).astype(np.float64)
    return h / max(float(h.sum()), 1.0)


class VlmScheduler:
    """Owns the recognizer and ``perception/materials``; writes the friction cache."""

    def __init__(self, rt: Runtime, recognizer: MaterialRecognizer) -> None:
        self.rt = rt
        self.recognizer = recognizer
        self._pub = rt.bus.publisher(rt.keys.perception_materials, congestion="block")
        self.in_flight = 0
        self._last_s = -1e9
        self._last_pos: npt.NDArray[np.float64] | None = None
        self._last_hist: npt.NDArray[np.float64] | None = None
        #: Share of ground pixels (with depth) that no cached material explained
        #: in the last segmented frame; the friction pipeline reports it.
        self.unexplained = 0.0

    def due(self, frame: CameraFrame, now: float) -> str | None:
        """Why the VLM should see ``frame`` now, or None."""
        v = self.rt.cfg.vlm
        if self.in_flight >= v.max_in_flight or now - self._last_s < v.min_interval_s:
            return None
        if len(self.rt.cache) == 0:
            return "empty"
        pos = frame.T_w_c[:3, 3]
        if (
            self._last_pos is not None
            and np.linalg.norm(pos - self._last_pos) > v.refresh_distance_m
        ):
            return "moved"
        if self.unexplained > v.refresh_unexplained:
            return "unexplained"
        if self._last_hist is not None:
            change = float(np.abs(colour_histogram(frame.rgb) - self._last_hist).sum())
            if change > v.refresh_image_change:
                return "image"
        if now - self._last_s > v.stale_s:
            return "stale"
        return None

    def maybe_ask(self, frame: CameraFrame) -> None:
        """Ask the VLM about ``frame`` in the background if it is due."""
        now = self.rt.clock()
        reason = self.due(frame, now)
        if reason is None:
            return
        self.in_flight += 1
        self._last_s = now
        self._last_pos = frame.T_w_c[:3, 3].copy()
        self._last_hist = colour_histogram(frame.rgb)
        self.unexplained = 0.0
        log.info("asking the VLM (%s)", reason)
        self.rt.spawn(self._ask_counted(frame), f"vlm-{self.rt.stats['vlm_requests']}")

    async def _ask_counted(self, frame: CameraFrame) -> None:
        await self.ask(frame, reserved=True)

    async def ask(self, frame: CameraFrame, *, reserved: bool = False) -> list[int]:
        """One VLM request; the cache ids of the materials it named (empty on failure).

        ``reserved``: the caller already counted this request in ``in_flight``.
        """
        rt = self.rt
        if not reserved:
            self.in_flight += 1
        rt.stats["vlm_requests"] += 1
        try:
            answer = await self.recognizer.recognize(frame.rgb, hints=rt.cache.hints())
        except (PerceptionError, ValueError) as exc:
            # ValueError: an image the client cannot encode; counted like any failure.
            rt.stats["vlm_failures"] += 1
            log.warning("VLM request failed: %s", exc)
            return []
        finally:
            self.in_flight -= 1
        ids = rt.cache.update(answer, rt.clock())
        if rt.cfg.cache.path:
            # Small file, written atomically: a restart starts from what was learnt.
            try:
                rt.cache.save(rt.cfg.cache.path)
            except OSError as exc:
                log.warning("could not save the friction cache: %s", exc)
        msg = MaterialEstimate(
            stamp_ns=frame.stamp_ns,
            materials=tuple(
                MaterialInfo(name=rt.cache.name_of(i), mu=rt.cache.mu_of(i), confidence=None)
                for i in ids
            ),
            source=answer.model,
            latency_s=answer.latency_s,
        )
        self._pub.put(encode(msg))
        return ids
