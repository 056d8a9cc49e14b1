"""The two perception seams: material recognition (a VLM) and segmentation.

The orchestrator is written against these Protocols only. Real backends
(:class:`~workers.perception.openai_vlm.OpenAIVLM`, a SAM3 segmenter), the
simulator's backends (:mod:`workers.sim.vlm_server`,
:mod:`workers.sim.segmenter`) and the test doubles in
:mod:`workers.perception.fake` all satisfy them.

Images are ``(H, W, 3) uint8`` RGB (not OpenCV's BGR), pixel ``[v, u]`` with
``v`` down and ``u`` right, the camera's optical frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

__all__ = [
    "MU_LIMIT",
    "MaterialAnswer",
    "MaterialGuess",
    "MaterialRecognizer",
    "SegmentationOutput",
    "Segmenter",
    "check_prompts",
    "check_rgb",
]

MU_LIMIT = 10.0
"""Largest friction coefficient a :class:`MaterialGuess` accepts.

A sanity bound, not the map's ``mu_max`` (1.5): a backend rejects or a caller
clips against its own configured ``mu_max``; this only keeps absurd values out.
"""


def check_rgb(rgb: object, *, what: str = "rgb") -> npt.NDArray[np.uint8]:
    """Return ``rgb`` if it is an ``(H, W, 3) uint8`` array, else raise ValueError."""
    if not isinstance(rgb, np.ndarray):
        msg = f"{what} must be a numpy array, got {type(rgb).__name__}"
        raise TypeError(msg)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        msg = f"{what} must be an (H, W, 3) uint8 RGB image, got shape {rgb.shape} {rgb.dtype}"
        raise ValueError(msg)
    if rgb.shape[0] == 0 or rgb.shape[1] == 0:
        msg = f"{what} is empty: shape {rgb.shape}"
        raise ValueError(msg)
    return rgb  # type: ignore[return-value]


def check_prompts(prompts: Sequence[object]) -> None:
    """Raise TypeError unless every prompt is a string (a segmenter's text queries)."""
    for p in prompts:
        if not isinstance(p, str):
            msg = f"prompts must be strings, got {p!r}"
            raise TypeError(msg)


@dataclass(frozen=True, kw_only=True, slots=True)
class MaterialGuess:
    """One ground material named by a recognizer.

    Attributes:
        name: free-text material name as the model gave it ("light brown wood");
            surrounding whitespace is stripped.
        mu: static friction coefficient of a rubber wheel on it, dimensionless,
            ``0 <= mu <= MU_LIMIT``.
        confidence: the model's confidence in ``[0, 1]``, or None if it gave none.
    """

    name: str
    mu: float
    confidence: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            msg = f"material name must be a non-empty string, got {self.name!r}"
            raise ValueError(msg)
        # Frozen: strip through object.__setattr__ so equal names compare equal.
        object.__setattr__(self, "name", self.name.strip())
        if isinstance(self.mu, bool) or not isinstance(self.mu, int | float):
            msg = f"mu of {self.name!r} must be a number, got {self.mu!r}"
            raise TypeError(msg)
        if not (math.isfinite(self.mu) and 0.0 <= self.mu <= MU_LIMIT):
            msg = f"mu of {self.name!r} must be in [0, {MU_LIMIT}], got {self.mu!r}"
            raise ValueError(msg)
        object.__setattr__(self, "mu", float(self.mu))
        if self.confidence is not None:
            c = self.confidence
            if isinstance(c, bool) or not isinstance(c, int | float):
                msg = f"confidence of {self.name!r} must be a number or None, got {c!r}"
                raise TypeError(msg)
            if not (math.isfinite(c) and 0.0 <= c <= 1.0):
                msg = f"confidence of {self.name!r} must be in [0, 1], got {c!r}"
                raise ValueError(msg)
            object.__setattr__(self, "confidence", float(c))


@dataclass(frozen=True, kw_only=True, slots=True)
class MaterialAnswer:
    """A recognizer's answer for one image.

    Attributes:
        materials: the guesses, most dominant first (at least one).
        latency_s: wall time from the call to the answer, seconds, retries included.
        model: the model that answered, as the backend reports it.
    """

    materials: tuple[MaterialGuess, ...]
    latency_s: float
    model: str

    def __post_init__(self) -> None:
        if not isinstance(self.materials, tuple) or not all(
            isinstance(m, MaterialGuess) for m in self.materials
        ):
            msg = f"materials must be a tuple of MaterialGuess, got {self.materials!r}"
            raise TypeError(msg)
        if not (math.isfinite(self.latency_s) and self.latency_s >= 0.0):
            msg = f"latency_s must be finite and >= 0, got {self.latency_s!r}"
            raise ValueError(msg)


@runtime_checkable
class MaterialRecognizer(Protocol):
    """Names the dominant ground materials of an image, with a friction each."""

    async def recognize(
        self, rgb: npt.NDArray[np.uint8], *, hints: Sequence[MaterialGuess] = ()
    ) -> MaterialAnswer:
        """Recognise the ground materials of ``rgb``.

        Args:
            rgb: ``(H, W, 3) uint8`` RGB image.
            hints: materials already known (the paper's continuity, III-F):
                their names and mu go into the prompt so the model reuses them
                for the same materials.

        Raises:
            PerceptionError: a subclass saying why there is no answer.
        """
        ...

    async def aclose(self) -> None:
        """Release connections; the recognizer is unusable afterwards."""
        ...


@dataclass(frozen=True, kw_only=True, slots=True, eq=False)
class SegmentationOutput:
    """Masks for text prompts on one image.

    Attributes:
        prompts: the prompts, in the order of ``masks``.
        masks: ``(K, H, W)`` bool, one mask per prompt (all False: not found).
        confidences: ``(K,)`` float32 in ``[0, 1]`` (0 for an empty mask).
        latency_s: wall time of the call, seconds.
    """

    prompts: tuple[str, ...]
    masks: npt.NDArray[np.bool_]
    confidences: npt.NDArray[np.float32]
    latency_s: float

    def __post_init__(self) -> None:
        k = len(self.prompts)
        if self.masks.dtype != np.bool_ or self.masks.ndim != 3 or self.masks.shape[0] != k:
            msg = (
                f"masks must be ({k}, H, W) bool for {k} prompts, "
                f"got shape {self.masks.shape} {self.masks.dtype}"
            )
            raise ValueError(msg)
        if self.confidences.dtype != np.float32 or self.confidences.shape != (k,):
            msg = (
                f"confidences must be ({k},) float32, "
                f"got shape {self.confidences.shape} {self.confidences.dtype}"
            )
            raise ValueError(msg)
        if k and not bool(np.all((self.confidences >= 0.0) & (self.confidences <= 1.0))):
            msg = f"confidences must be in [0, 1], got {self.confidences.tolist()}"
            raise ValueError(msg)
        if not (math.isfinite(self.latency_s) and self.latency_s >= 0.0):
            msg = f"latency_s must be finite and >= 0, got {self.latency_s!r}"
            raise ValueError(msg)


@runtime_checkable
class Segmenter(Protocol):
    """Segments an image by text prompts (SAM3-like)."""

    async def segment(
        self, rgb: npt.NDArray[np.uint8], prompts: Sequence[str], *, stamp_ns: int = 0
    ) -> SegmentationOutput:
        """Return one mask and confidence per prompt for ``rgb``.

        Args:
            rgb: ``(H, W, 3) uint8`` RGB image.
            prompts: material names, one mask each.
            stamp_ns: the frame's stamp, int64 nanoseconds (backends that key
                state by frame use it; others ignore it).

        Raises:
            SegmenterError: the frame could not be segmented.
        """
        ...

    async def aclose(self) -> None:
        """Release resources; the segmenter is unusable afterwards."""
        ...
