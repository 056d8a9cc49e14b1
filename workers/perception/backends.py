"""One factory for every segmentation backend: ``make_segmenter(backend, ...)``.

* ``"sam3-onnx"``: :class:`~.sam3_onnx.Sam3OnnxSegmenter`, SAM3 exported by
  samexporter 0.5.0 (or older) on onnxruntime, CPU or CUDA.
* ``"sam3-torch"``: :class:`~.sam3_torch.Sam3TorchSegmenter`, the official
  ``sam3`` package (the ``sam3-torch`` extra), for GPU hosts.
* ``"sim"``: :class:`workers.sim.segmenter.SimSegmenter`, the simulator's
  segmenter over rendered label images.

Every one satisfies :class:`~workers.perception.protocols.Segmenter`. The
backend modules are imported only when chosen (onnxruntime, torch and the
simulator stay unloaded otherwise).
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Literal, TypedDict, get_args

from workers.perception.protocols import Segmenter

if TYPE_CHECKING:
    from workers.sim.frames import MaterialTable
    from workers.sim.segmenter import LabelSource

__all__ = ["BACKENDS", "SegmenterBackend", "SimOptions", "make_segmenter"]

SegmenterBackend = Literal["sam3-onnx", "sam3-torch", "sim"]
BACKENDS: tuple[SegmenterBackend, ...] = get_args(SegmenterBackend)
"""The backend names, for ``argparse`` choices."""


class SimOptions(TypedDict, total=False):
    """Keyword options of :class:`workers.sim.segmenter.SimSegmenter` (see there)."""

    latency_s: float | tuple[float, float]
    boundary_px: int
    seed: int | None
    base_confidence: float
    confidence_noise: float


def make_segmenter(
    backend: SegmenterBackend,
    *,
    model_dir: str | os.PathLike[str] | None = None,
    device: str = "cpu",
    vocab_path: str | os.PathLike[str] | None = None,
    score_threshold: float = 0.5,
    mask_threshold: float = 0.5,
    intra_op_threads: int | None = None,
    label_source: LabelSource | None = None,
    table: MaterialTable | None = None,
    sim_options: SimOptions | None = None,
) -> Segmenter:
    """Build the segmenter ``backend``.

    Args:
        backend: ``"sam3-onnx"``, ``"sam3-torch"`` or ``"sim"``.
        model_dir: the model folder (sam3-onnx: samexporter's export with its
            three ``.onnx`` files; sam3-torch: ``sam3.pt``). Required for both.
        device: ``"cpu"``, ``"cuda"`` or ``"cuda:N"`` (SAM3 backends).
        vocab_path: CLIP vocabulary file or folder (SAM3 backends); default:
            looked up in ``model_dir``, then in installed packages.
        score_threshold: keep SAM3 detections scoring above it.
        mask_threshold: sam3-onnx: a pixel is in a mask above this probability.
        intra_op_threads: sam3-onnx: onnxruntime threads per call (None: its default).
        label_source: sim: where each frame's label image comes from
            (:func:`workers.sim.segmenter.registry_label_source`).
        table: sim: the world's materials.
        sim_options: sim: latency, boundary error, seed and confidences.

    Raises:
        ValueError: unknown backend, or a required argument missing.
        ModelFilesError: the model folder, a model file or the vocabulary is
            missing or broken.
        BackendUnavailableError: the backend cannot run here (no sam3
            package, no CUDA provider).
    """
    if backend == "sam3-onnx":
        if model_dir is None:
            msg = "backend sam3-onnx needs model_dir (--model DIR: samexporter's SAM3 export)"
            raise ValueError(msg)
        from workers.perception.sam3_onnx import Sam3OnnxSegmenter

        return Sam3OnnxSegmenter(
            model_dir,
            device=device,
            vocab_path=vocab_path,
            score_threshold=score_threshold,
            mask_threshold=mask_threshold,
            intra_op_threads=intra_op_threads,
        )
    if backend == "sam3-torch":
        if model_dir is None:
            msg = "backend sam3-torch needs model_dir (--model DIR holding sam3.pt)"
            raise ValueError(msg)
        from workers.perception.sam3_torch import Sam3TorchSegmenter

        return Sam3TorchSegmenter(
            model_dir, device=device, vocab_path=vocab_path, score_threshold=score_threshold
        )
    if backend == "sim":
        if label_source is None or table is None:
            msg = "backend sim needs label_source and table (the simulator's frames and materials)"
            raise ValueError(msg)
        from workers.sim.segmenter import SimSegmenter

        return SimSegmenter(label_source, table, **(sim_options or {}))
    msg = f"unknown segmenter backend {backend!r}; choose one of {', '.join(BACKENDS)}"
    raise ValueError(msg)
