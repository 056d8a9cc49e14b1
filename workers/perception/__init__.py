"""Perception backends behind two Protocols: material recognition and segmentation.

* :mod:`.protocols` — :class:`MaterialRecognizer`, :class:`Segmenter` and
  their value types (the orchestrator's only view of perception).
* :mod:`.openai_vlm` — :class:`OpenAIVLM`, any OpenAI-compatible VLM.
* :mod:`.fake` — scripted in-process doubles for unit tests.
* :mod:`.errors` — :class:`PerceptionError` and its subclasses.
"""

from workers.perception.errors import (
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
    "MaterialAnswer",
    "MaterialGuess",
    "MaterialRecognizer",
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
]
