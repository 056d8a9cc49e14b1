"""In-process test doubles of the perception Protocols.

For orchestrator unit tests that need exact, instant answers. They add to,
never replace, the tests against the real client and the loopback simulator.
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from workers.perception.errors import SegmenterError, VLMError
from workers.perception.protocols import (
    MaterialAnswer,
    MaterialGuess,
    SegmentationOutput,
    check_rgb,
)

__all__ = ["RecognizeCall", "ScriptedRecognizer", "ScriptedSegmenter", "SegmentCall"]

ScriptItem = MaterialAnswer | Sequence[MaterialGuess] | BaseException


@dataclass(frozen=True, kw_only=True, slots=True)
class RecognizeCall:
    """What one ``recognize`` call received."""

    shape: tuple[int, ...]
    hints: tuple[MaterialGuess, ...]


@dataclass(frozen=True, kw_only=True, slots=True)
class SegmentCall:
    """What one ``segment`` call received."""

    shape: tuple[int, ...]
    prompts: tuple[str, ...]
    stamp_ns: int


class ScriptedRecognizer:
    """Answers ``recognize`` calls from a script, one item per call.

    Args:
        script: per call, a :class:`MaterialAnswer`, a sequence of guesses
            (wrapped with ``latency_s`` and ``model``), or an exception to raise.
        latency_s: simulated latency per call, seconds (``asyncio.sleep``).
        model: model name of wrapped answers.
        repeat_last: keep answering with the last item once the script is
            spent; otherwise a spent script raises VLMError.
    """

    def __init__(
        self,
        script: Iterable[ScriptItem],
        *,
        latency_s: float = 0.0,
        model: str = "scripted",
        repeat_last: bool = False,
    ) -> None:
        self._script: deque[ScriptItem] = deque(script)
        self.latency_s = float(latency_s)
        self.model = model
        self.repeat_last = repeat_last
        self.calls: list[RecognizeCall] = []
        self.closed = False

    async def recognize(
        self, rgb: npt.NDArray[np.uint8], *, hints: Sequence[MaterialGuess] = ()
    ) -> MaterialAnswer:
        """The next scripted answer (or raise the next scripted exception)."""
        check_rgb(rgb)
        if self.closed:
            msg = "ScriptedRecognizer is closed"
            raise VLMError(msg)
        self.calls.append(RecognizeCall(shape=rgb.shape, hints=tuple(hints)))
        if not self._script:
            msg = f"ScriptedRecognizer script spent after {len(self.calls) - 1} calls"
            raise VLMError(msg)
        item = self._script[0] if self.repeat_last and len(self._script) == 1 else None
        if item is None:
            item = self._script.popleft()
        if self.latency_s > 0.0:
            await asyncio.sleep(self.latency_s)
        if isinstance(item, BaseException):
            raise item
        if isinstance(item, MaterialAnswer):
            return item
        return MaterialAnswer(materials=tuple(item), latency_s=self.latency_s, model=self.model)

    async def aclose(self) -> None:
        """Mark closed."""
        self.closed = True


class ScriptedSegmenter:
    """Answers ``segment`` with fixed masks per prompt.

    Args:
        masks: ``{prompt: (mask (H, W) bool, confidence)}``; prompts compare
            case-insensitively and stripped. Other prompts get an empty mask
            and confidence 0. A mask whose shape differs from the frame's is a
            SegmenterError at call time.
        latency_s: simulated latency per call, seconds.
        errors: exceptions to raise on the first calls, in order (None: answer).
    """

    def __init__(
        self,
        masks: Mapping[str, tuple[npt.NDArray[np.bool_], float]],
        *,
        latency_s: float = 0.0,
        errors: Iterable[BaseException | None] = (),
    ) -> None:
        self._masks = {
            k.strip().lower(): (np.asarray(m, dtype=np.bool_), float(c))
            for k, (m, c) in masks.items()
        }
        self.latency_s = float(latency_s)
        self._errors: deque[BaseException | None] = deque(errors)
        self.calls: list[SegmentCall] = []
        self.closed = False

    async def segment(
        self, rgb: npt.NDArray[np.uint8], prompts: Sequence[str], *, stamp_ns: int = 0
    ) -> SegmentationOutput:
        """The scripted masks for ``prompts``."""
        check_rgb(rgb)
        if self.closed:
            msg = "ScriptedSegmenter is closed"
            raise SegmenterError(msg)
        t0 = time.monotonic()
        self.calls.append(SegmentCall(shape=rgb.shape, prompts=tuple(prompts), stamp_ns=stamp_ns))
        if self.latency_s > 0.0:
            await asyncio.sleep(self.latency_s)
        if self._errors and (error := self._errors.popleft()) is not None:
            raise error
        h, w = rgb.shape[:2]
        out = np.zeros((len(prompts), h, w), dtype=np.bool_)
        conf = np.zeros(len(prompts), dtype=np.float32)
        for k, prompt in enumerate(prompts):
            found = self._masks.get(prompt.strip().lower())
            if found is None:
                continue
            mask, c = found
            if mask.shape != (h, w):
                msg = f"scripted mask for {prompt!r} has shape {mask.shape}, the frame {(h, w)}"
                raise SegmenterError(msg)
            out[k] = mask
            conf[k] = c if mask.any() else 0.0
        return SegmentationOutput(
            prompts=tuple(prompts), masks=out, confidences=conf, latency_s=time.monotonic() - t0
        )

    async def aclose(self) -> None:
        """Mark closed."""
        self.closed = True
