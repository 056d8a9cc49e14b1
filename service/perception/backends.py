"""The backends a worker process can serve, by name.

* ``sim``: :class:`workers.sim.segmenter.SimSegmenter`, with the label image
  of each frame asked from the simulator over the bus (``sim/labels``, served
  by ``service.sim_node``), so a simulated worker can run in its own process
  exactly where a SAM3 worker would.
* ``sam3-onnx``, ``sam3-torch``: the real SAM3 backends of
  :func:`workers.perception.backends.make_segmenter` (onnxruntime on CPU or
  CUDA; the official ``sam3`` package), which this worker factory calls.
* recognize: ``openai`` (:class:`workers.perception.openai_vlm.OpenAIVLM`,
  any OpenAI-compatible endpoint) and ``sim`` (the same client against a VLM
  simulator URL, which is only a different endpoint).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from schemas.codec import decode, encode
from schemas.errors import SchemaError
from schemas.messages import Image
from service.runtime.bus import Bus, BusError, Query
from service.runtime.keys import Keys
from workers.perception import backends as perception_backends
from workers.perception.errors import SegmenterError
from workers.perception.protocols import SegmentationOutput, Segmenter
from workers.sim.frames import FrameRegistry, MaterialTable

__all__ = [
    "RECOGNIZE_BACKENDS",
    "SEGMENT_BACKENDS",
    "SimBusSegmenter",
    "make_segmenter",
    "serve_sim_labels",
    "sim_labels_key",
]

log = logging.getLogger(__name__)

SEGMENT_BACKENDS: Final = perception_backends.BACKENDS
RECOGNIZE_BACKENDS: Final = ("openai", "sim")


def sim_labels_key(keys: Keys) -> str:
    """Queryable of the simulator: payload the frame's stamp (ASCII ns), reply its labels.

    The reply is an ``Image`` ``mono8`` of material id + 1 (0: no material).
    """
    return f"{keys.root}/sim/labels"


def serve_sim_labels(bus: Bus, keys: Keys, registry: FrameRegistry) -> None:
    """Answer ``sim/labels`` queries from the renderer's registry (in the simulator process)."""

    async def handle(query: Query) -> bytes:
        try:
            stamp = int((query.payload or b"").decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            msg = "sim/labels: the payload must be the frame's stamp in ns (ASCII digits)"
            raise ValueError(msg) from None
        labels = registry.labels_for(stamp)
        if labels is None:
            msg = f"sim/labels: no frame stamped {stamp} (evicted or never rendered)"
            raise LookupError(msg)
        data = (labels.astype(np.int16) + 1).astype(np.uint8)
        return encode(Image(stamp_ns=stamp, frame="labels", encoding="mono8", data=data))

    bus.queryable(sim_labels_key(keys), handle)


class SimBusSegmenter:
    """A :class:`Segmenter`: the simulator's segmenter, its labels fetched over the bus."""

    def __init__(
        self,
        bus: Bus,
        keys: Keys,
        table: MaterialTable,
        *,
        latency_s: float | tuple[float, float] = 0.15,
        boundary_px: int = 2,
        seed: int | None = None,
        timeout_s: float = 2.0,
    ) -> None:
        self.bus = bus
        self.key = sim_labels_key(keys)
        self.timeout_s = timeout_s
        self._labels: dict[int, npt.NDArray[np.int16]] = {}
        self.inner = perception_backends.make_segmenter(
            "sim", label_source=lambda stamp, _rgb: self._labels.get(stamp), table=table,
            sim_options={"latency_s": latency_s, "boundary_px": boundary_px, "seed": seed},
        )  # fmt: skip

    async def segment(
        self, rgb: npt.NDArray[np.uint8], prompts: Sequence[str], *, stamp_ns: int = 0
    ) -> SegmentationOutput:
        try:
            replies = await self.bus.get(
                self.key, str(int(stamp_ns)).encode(), timeout_s=self.timeout_s
            )
        except BusError as exc:
            raise SegmenterError(f"cannot ask the simulator for labels: {exc}") from None
        ok = [r for r in replies if r.ok]
        if not ok:
            why = "; ".join(r.error or "" for r in replies) or "no simulator serves sim/labels"
            raise SegmenterError(f"no label image for stamp {stamp_ns}: {why}")
        try:
            img = decode(ok[0].payload, Image)
        except SchemaError as exc:
            raise SegmenterError(f"bad label image: {exc}") from None
        self._labels[stamp_ns] = img.data.astype(np.int16) - 1
        try:
            return await self.inner.segment(rgb, prompts, stamp_ns=stamp_ns)
        finally:
            self._labels.pop(stamp_ns, None)

    async def aclose(self) -> None:
        await self.inner.aclose()


def make_segmenter(
    backend: str,
    *,
    bus: Bus | None = None,
    keys: Keys | None = None,
    table: MaterialTable | None = None,
    model: str | None = None,
    device: str = "cpu",
    vocab: str | None = None,
    **sim: Any,
) -> Segmenter:
    """The segmenter a worker serves.

    Raises:
        ValueError: an unknown backend, a missing argument, or a SAM3 backend
            this build does not have (the message says which).
    """
    if backend == "sim":
        if bus is None or keys is None or table is None:
            msg = "the sim backend needs the bus, the keys and the scene's material table"
            raise ValueError(msg)
        return SimBusSegmenter(bus, keys, table, **sim)
    if backend not in SEGMENT_BACKENDS:
        msg = f"unknown segmentation backend {backend!r}; known: {', '.join(SEGMENT_BACKENDS)}"
        raise ValueError(msg)
    # ModelFilesError / BackendUnavailableError (SegmenterError) say what is missing.
    return perception_backends.make_segmenter(
        backend,  # type: ignore[arg-type]  # checked against BACKENDS above
        model_dir=model,
        device=device,
        vocab_path=vocab,  # None: the model folder, then installed copies (find_vocabulary)
    )
