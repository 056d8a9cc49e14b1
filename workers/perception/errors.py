"""Errors raised by perception backends.

One base class, :class:`PerceptionError`; every backend translates its
third-party errors (httpx, OpenCV, onnxruntime) into one of these at its
boundary, so the orchestrator needs to catch only this package's types.
"""

from __future__ import annotations

__all__ = [
    "BackendUnavailableError",
    "ModelFilesError",
    "PerceptionError",
    "SegmenterError",
    "VLMError",
    "VLMQuotaExceeded",
    "VLMRateLimited",
    "VLMResponseError",
    "VLMTimeout",
]


class PerceptionError(Exception):
    """Base class of every error a perception backend raises."""


class VLMError(PerceptionError):
    """The vision-language model could not give an answer.

    ``status`` is the HTTP status of the last response when there was one.
    """

    def __init__(self, message: str, *, status: int | None = None) -> None:
        super().__init__(message)
        self.status = status


class VLMResponseError(VLMError):
    """The model answered, but the answer is malformed or violates the schema.

    Also raised for a refusal and for an answer cut off at the token limit.
    """


class VLMRateLimited(VLMError):  # noqa: N818 -- name fixed by the perception contract
    """HTTP 429 after the retries were spent.

    ``retry_after_s`` is the server's advice (seconds) when it gave one.
    """

    def __init__(
        self, message: str, *, status: int | None = 429, retry_after_s: float | None = None
    ) -> None:
        super().__init__(message, status=status)
        self.retry_after_s = retry_after_s


class VLMQuotaExceeded(VLMRateLimited):
    """HTTP 429 with error code ``insufficient_quota``: retrying cannot help."""


class VLMTimeout(VLMError):  # noqa: N818 -- name fixed by the perception contract
    """No answer within the client's timeout, on every attempt."""


class SegmenterError(PerceptionError):
    """The segmenter could not segment the frame."""


class ModelFilesError(SegmenterError):
    """A model folder, model file or tokenizer vocabulary is missing or unusable.

    ``path`` is the file or folder that was missing or failed to load.
    """

    def __init__(self, message: str, *, path: str) -> None:
        super().__init__(message)
        self.path = path


class BackendUnavailableError(SegmenterError):
    """The backend cannot run here: an optional package or a device is absent."""
