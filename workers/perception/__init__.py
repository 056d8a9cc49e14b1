"""Perception backends behind two Protocols: material recognition and segmentation.

* :mod:`.protocols` — :class:`MaterialRecognizer`, :class:`Segmenter` and
  their value types (the orchestrator's only view of perception).
* :mod:`.openai_vlm` — :class:`OpenAIVLM`, any OpenAI-compatible VLM.
* :mod:`.backends` — :func:`make_segmenter`, every segmentation backend:
  :mod:`.sam3_onnx` (SAM3 on onnxruntime, with :mod:`.clip_tokenizer`),
  :mod:`.sam3_torch` (the official sam3 package), the simulator's.
* :mod:`.fake` — scripted in-process doubles for unit tests.
* :mod:`.errors` — :class:`PerceptionError` and its subclasses.
"""

from workers.perception.backends import make_segmenter
from workers.perception.errors import (
    BackendUnavailableError,
    ModelFilesError,
    PerceptionError,
    SegmenterError,
    VLMError,
    VLMQuotaExceeded,
    VLMRateLimited,
    VLMResponseError,
    VLMTimeout,
)
from workers.perception.openai_vlm import OpenAIVLM, VLMClientStats
from workers.perception.protocols import (
    MU_LIMIT,
    MaterialAnswer,
    MaterialGuess,
    MaterialRecognizer,
    SegmentationOutput,
    Segmenter,
)

__all__ = [
    "MU_LIMIT",
    "BackendUnavailableError",
    "MaterialAnswer",
    "MaterialGuess",
    "MaterialRecognizer",
    "ModelFilesError",
    "OpenAIVLM",
    "PerceptionError",
    "SegmentationOutput",
    "Segmenter",
    "SegmenterError",
    "VLMClientStats",
    "VLMError",
    "VLMQuotaExceeded",
    "VLMRateLimited",
    "VLMResponseError",
    "VLMTimeout",
    "make_segmenter",
]
