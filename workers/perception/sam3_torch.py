"""SAM3 through the official ``sam3`` package (PyTorch), for GPU hosts.

An optional backend (``pip install 'travmap[sam3-torch]'``: the
facebookresearch ``sam3`` package, PyTorch with CUDA, Python 3.12). The
package is imported only when :class:`Sam3TorchSegmenter` is built, so the
rest of travmap never needs torch.

Per frame: ``Sam3Processor.set_image`` once (the image backbone), then per
prompt ``reset_all_prompts`` and ``set_text_prompt`` (text encoder and
decoder); the processor already applies SAM3's post-processing (score =
sigmoid(logit) * sigmoid(presence) > threshold; masks resized to the frame,
sigmoid > 0.5), so its kept masks are unioned per material and the highest
score is the confidence (:func:`~.sam3_onnx.thresholded_to_material`).

Weights: the user's ``sam3.pt`` (Meta's SAM License, gated; never
downloaded here), in ``model_dir`` or given as ``checkpoint``.
"""

from __future__ import annotations

import asyncio
import importlib
import inspect
import os
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from workers.perception.clip_tokenizer import find_vocabulary
from workers.perception.errors import BackendUnavailableError, ModelFilesError, SegmenterError
from workers.perception.protocols import SegmentationOutput, check_prompts, check_rgb
from workers.perception.sam3_onnx import parse_device, thresholded_to_material

__all__ = ["CHECKPOINT_FILE", "Sam3TorchSegmenter"]

CHECKPOINT_FILE = "sam3.pt"
"""The checkpoint's name as Meta publishes it."""

Importer = Callable[[str], Any]


def _import_sam3(importer: Importer) -> tuple[Any, Any, Any]:
    """(build_sam3_image_model, Sam3Processor, PIL.Image), or BackendUnavailableError."""
    try:
        builder = importer("sam3.model_builder")
        processor = importer("sam3.model.sam3_image_processor")
        pil_image = importer("PIL.Image")
    except ImportError as exc:
        msg = (
            "backend sam3-torch needs the official sam3 package with PyTorch "
            f"(pip install 'travmap[sam3-torch]'; Python 3.12, CUDA): {exc}"
        )
        raise BackendUnavailableError(msg) from None
    return builder.build_sam3_image_model, processor.Sam3Processor, pil_image


def _accepted(fn: Callable[..., Any], kwargs: dict[str, Any]) -> dict[str, Any]:
    """The keyword arguments ``fn`` takes (the sam3 API grew arguments across releases)."""
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return kwargs
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return kwargs
    return {k: v for k, v in kwargs.items() if k in params}


def _to_numpy(x: Any) -> npt.NDArray[Any]:
    """A torch tensor (any device, bf16 included) or array-like as a numpy array."""
    if hasattr(x, "detach"):
        t = x.detach()
        if getattr(t, "is_floating_point", lambda: False)():
            t = t.float()  # numpy has no bfloat16
        return np.asarray(t.cpu().numpy())
    return np.asarray(x)


class Sam3TorchSegmenter:
    """:class:`~workers.perception.protocols.Segmenter` over the official ``Sam3Processor``.

    Args:
        model_dir: folder holding ``sam3.pt`` (and optionally the CLIP vocabulary).
        device: ``"cuda"``, ``"cuda:N"`` or ``"cpu"`` (slow: tens of seconds a frame).
        checkpoint: the checkpoint file, if not ``model_dir/sam3.pt``.
        vocab_path: the CLIP vocabulary; default: the model folder, else the
            copy the sam3 package ships.
        score_threshold: the processor's confidence threshold (SAM3: 0.5).
        importer: how modules are imported (tests pass their own).

    Raises:
        BackendUnavailableError: sam3, torch or Pillow is not installed.
        ModelFilesError: no checkpoint, or it does not load.
        ValueError: a bad device string or threshold.
    """

    def __init__(
        self,
        model_dir: str | os.PathLike[str] | None = None,
        *,
        device: str = "cuda",
        checkpoint: str | os.PathLike[str] | None = None,
        vocab_path: str | os.PathLike[str] | None = None,
        score_threshold: float = 0.5,
        importer: Importer = importlib.import_module,
    ) -> None:
        if not 0.0 < score_threshold < 1.0:
            msg = f"score_threshold must be in (0, 1), got {score_threshold!r}"
            raise ValueError(msg)
        kind, index = parse_device(device)
        self.device = "cpu" if kind == "cpu" else f"cuda:{index}"
        self.score_threshold = float(score_threshold)
        build, processor_cls, self._pil = _import_sam3(importer)
        if checkpoint is not None:
            ckpt = Path(checkpoint)
        elif model_dir is not None:
            ckpt = Path(model_dir) / CHECKPOINT_FILE
        else:
            msg = f"backend sam3-torch needs a model folder holding {CHECKPOINT_FILE}"
            raise ModelFilesError(msg, path=CHECKPOINT_FILE)
        if not ckpt.is_file():
            msg = f"SAM3 checkpoint not found: {ckpt} (bring Meta's {CHECKPOINT_FILE})"
            raise ModelFilesError(msg, path=str(ckpt))
        bpe: str | None = None
        if vocab_path is not None or model_dir is not None:
            try:
                bpe = str(
                    find_vocabulary(
                        vocab_path=vocab_path, model_dir=model_dir, search_packages=False
                    )
                )
            except ModelFilesError:
                if vocab_path is not None:
                    raise
                bpe = None  # the sam3 package's own assets/ copy
        kwargs: dict[str, Any] = {
            "checkpoint_path": str(ckpt),
            "load_from_HF": False,
            "device": "cpu" if kind == "cpu" else "cuda",
            "eval_mode": True,
        }
        if bpe is not None:
            kwargs["bpe_path"] = bpe
        try:
            if kind == "cuda":
                torch = importer("torch")
                torch.cuda.set_device(index)
            model = build(**_accepted(build, kwargs))
            self._processor = processor_cls(
                model,
                **_accepted(
                    processor_cls,
                    {"device": self.device, "confidence_threshold": self.score_threshold},
                ),
            )
        except (BackendUnavailableError, ModelFilesError):
            raise
        # torch and sam3 raise RuntimeError, OSError, KeyError, AssertionError...
        # while loading: the builder is the boundary where they are translated.
        except Exception as exc:
            msg = f"cannot load SAM3 from {ckpt} on {self.device}: {exc}"
            raise ModelFilesError(msg, path=str(ckpt)) from None
        self.checkpoint = ckpt
        # One processor state at a time: the GPU runs one frame at a time anyway.
        self._lock = threading.Lock()
        self._closed = False
        self.calls = 0
        """Completed ``segment`` calls."""

    def segment_blocking(
        self, rgb: npt.NDArray[np.uint8], prompts: Sequence[str]
    ) -> SegmentationOutput:
        """:meth:`segment` in the calling thread.

        Raises:
            ValueError, TypeError: bad image or prompts.
            SegmenterError: closed, or the model failed.
        """
        check_rgb(rgb)
        check_prompts(prompts)
        if self._closed:
            msg = "Sam3TorchSegmenter is closed"
            raise SegmenterError(msg)
        t0 = time.perf_counter()
        h, w = rgb.shape[:2]
        masks = np.zeros((len(prompts), h, w), dtype=np.bool_)
        confidences = np.zeros(len(prompts), dtype=np.float32)
        proc = self._processor
        try:
            with self._lock:
                state = proc.set_image(self._pil.fromarray(rgb)) if prompts else {}
                for k, prompt in enumerate(prompts):
                    proc.reset_all_prompts(state)
                    state = proc.set_text_prompt(prompt=prompt, state=state)
                    mask, conf = thresholded_to_material(
                        _to_numpy(state["scores"]),
                        _to_numpy(state["masks"]),
                        (h, w),
                        score_threshold=self.score_threshold,
                    )
                    masks[k] = mask
                    confidences[k] = np.float32(conf)
        # Translate torch/CUDA failures (RuntimeError, torch.OutOfMemoryError, ...).
        except Exception as exc:
            msg = f"SAM3 (torch) failed on a {w}x{h} frame with prompts {list(prompts)}: {exc}"
            raise SegmenterError(msg) from None
        self.calls += 1
        return SegmentationOutput(
            prompts=tuple(prompts),
            masks=masks,
            confidences=confidences,
            latency_s=time.perf_counter() - t0,
        )

    async def segment(
        self, rgb: npt.NDArray[np.uint8], prompts: Sequence[str], *, stamp_ns: int = 0
    ) -> SegmentationOutput:
        """One mask and confidence per prompt; the model runs in a worker thread."""
        check_rgb(rgb)
        return await asyncio.to_thread(self.segment_blocking, rgb, tuple(prompts))

    async def aclose(self) -> None:
        """Mark closed; later calls raise SegmenterError."""
        self._closed = True
