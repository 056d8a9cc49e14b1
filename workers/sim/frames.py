"""The bridge between the renderer's truth and the simulated perception.

The renderer registers every camera frame it produces (RGB and the per-pixel
material-id image) in a :class:`FrameRegistry`. The simulated segmenter looks
the label image up by stamp; the simulated VLM server receives only a JPEG
over HTTP, as a real VLM would, and finds the frame by image similarity
(:meth:`FrameRegistry.match`).

Material ids index a :class:`MaterialTable`; ``-1`` in a label image means
no material (sky, a ray that hit nothing).
"""

from __future__ import annotations

import math
import re
import threading
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from workers.perception.protocols import check_rgb

__all__ = [
    "NO_MATERIAL",
    "FrameRegistry",
    "MaterialTable",
    "material_fractions",
    "name_words",
]

NO_MATERIAL = -1
"""Label value of a pixel that shows no material."""

# Words that never identify a material on their own: colours and their
# modifiers (the paper's Table II: "light brown wood", "tan wood") and generic
# nouns any ground name may carry. A tiny local rule on purpose: the
# canonical material identity lives in workers/materials.py.
_NON_IDENTIFYING = frozenset(
    {
        "white", "black", "grey", "gray", "brown", "tan", "beige", "red", "green", "blue",
        "yellow", "orange", "pink", "purple", "dark", "light", "pale", "bright", "dull",
        "the", "a", "an", "of", "and", "with", "on",
        "ground", "surface", "floor", "material", "terrain", "covered",
    }
)  # fmt: skip
_WORD = re.compile(r"[a-z0-9]+")


def name_words(text: str) -> frozenset[str]:
    """The identifying words of a material name: lower-cased, colours dropped."""
    return frozenset(w for w in _WORD.findall(text.lower()) if w not in _NON_IDENTIFYING)


@dataclass(frozen=True, kw_only=True, slots=True)
class MaterialTable:
    """The simulated world's materials, indexed by material id.

    Attributes:
        names: canonical name of each material ("osb").
        friction: true static friction coefficient of a rubber wheel on each,
            dimensionless.
        aliases: other names a VLM may use for each material ("brown wood");
            empty tuple for none. Defaults to no aliases at all.
    """

    names: tuple[str, ...]
    friction: tuple[float, ...]
    aliases: tuple[tuple[str, ...], ...] = ()

    def __post_init__(self) -> None:
        n = len(self.names)
        if n == 0:
            msg = "MaterialTable needs at least one material"
            raise ValueError(msg)
        if len(self.friction) != n:
            msg = f"MaterialTable has {n} names but {len(self.friction)} friction values"
            raise ValueError(msg)
        if not self.aliases:
            object.__setattr__(self, "aliases", ((),) * n)
        elif len(self.aliases) != n:
            msg = f"MaterialTable has {n} names but {len(self.aliases)} alias tuples"
            raise ValueError(msg)
        for i, name in enumerate(self.names):
            if not name.strip() or not name_words(name):
                msg = f"material {i} has no identifying word in its name {name!r}"
                raise ValueError(msg)
            mu = self.friction[i]
            if not (math.isfinite(mu) and 0.0 <= mu <= 10.0):
                msg = f"friction of material {i} ({name!r}) must be in [0, 10], got {mu!r}"
                raise ValueError(msg)
            for alias in self.aliases[i]:
                if not name_words(alias):
                    msg = f"alias {alias!r} of material {name!r} has no identifying word"
                    raise ValueError(msg)

    def __len__(self) -> int:
        return len(self.names)

    def names_for(self, material_id: int) -> tuple[str, ...]:
        """The canonical name then the aliases of ``material_id``."""
        return (self.names[material_id], *self.aliases[material_id])

    def lookup(self, text: str) -> int | None:
        """The material a free-text name refers to, or None.

        A name refers to a material when it shares an identifying (non-colour)
        word with the material's name or one of its aliases: "brown wood"
        refers to "osb" if "wood" is one of its alias words. With several
        candidates the one sharing the most words wins, ties to the lower id.
        """
        words = name_words(text)
        best, best_score = None, 0
        for i in range(len(self.names)):
            score = max(len(words & name_words(n)) for n in self.names_for(i))
            if score > best_score:
                best, best_score = i, score
        return best


def material_fractions(
    labels: npt.NDArray[np.integer], ignore: tuple[int, ...] = (NO_MATERIAL,)
) -> dict[int, float]:
    """Share of the image's pixels showing each material.

    Args:
        labels: ``(H, W)`` integer material ids.
        ignore: ids that are not materials (default: ``NO_MATERIAL``).

    Returns:
        ``{material_id: count / (H * W)}`` for every id present and not
        ignored, largest first. Fractions are of the whole image, so they sum
        to less than one when ignored pixels (sky) are present.
    """
    if labels.ndim != 2 or not np.issubdtype(labels.dtype, np.integer):
        msg = f"labels must be an (H, W) integer array, got shape {labels.shape} {labels.dtype}"
        raise ValueError(msg)
    if labels.size == 0:
        return {}
    ids, counts = np.unique(labels, return_counts=True)
    total = float(labels.size)
    pairs = [(int(i), int(c) / total) for i, c in zip(ids, counts, strict=True) if i not in ignore]
    pairs.sort(key=lambda p: (-p[1], p[0]))
    return dict(pairs)


@dataclass(frozen=True, slots=True)
class _Frame:
    thumb: npt.NDArray[np.float32]
    labels: npt.NDArray[np.int16]


class FrameRegistry:
    """A thread-safe ring of recently rendered frames.

    The renderer thread registers; HTTP handler threads and the event loop
    look up. Each frame keeps its label image (copied, read-only) and a small
    area-averaged thumbnail of its RGB for :meth:`match`.

    Args:
        maxlen: frames kept; registering one more evicts the oldest.
        thumb_size: ``(width, height)`` of the thumbnail, pixels.
        max_match_rms: a match further than this RMS distance (8-bit grey
            levels per thumbnail element) is no match. JPEG at quality 50 and
            above moves an area-averaged thumbnail by about one level.
    """

    def __init__(
        self,
        maxlen: int = 64,
        *,
        thumb_size: tuple[int, int] = (32, 18),
        max_match_rms: float = 12.0,
    ) -> None:
        if maxlen < 1:
            msg = f"maxlen must be >= 1, got {maxlen}"
            raise ValueError(msg)
        if len(thumb_size) != 2 or min(thumb_size) < 1:
            msg = f"thumb_size must be (width, height) >= 1, got {thumb_size}"
            raise ValueError(msg)
        if not max_match_rms > 0.0:
            msg = f"max_match_rms must be > 0, got {max_match_rms}"
            raise ValueError(msg)
        self.maxlen = maxlen
        self.thumb_size = (int(thumb_size[0]), int(thumb_size[1]))
        self.max_match_rms = float(max_match_rms)
        self._frames: OrderedDict[int, _Frame] = OrderedDict()
        self._lock = threading.Lock()
        self._evicted = 0

    def _thumb(self, rgb: npt.NDArray[np.uint8]) -> npt.NDArray[np.float32]:
        # INTER_AREA averages whole blocks: JPEG's 8x8 block noise averages out.
        small = cv2.resize(rgb, self.thumb_size, interpolation=cv2.INTER_AREA)
        return np.asarray(small, dtype=np.float32)

    def register(
        self, stamp_ns: int, rgb: npt.NDArray[np.uint8], labels: npt.NDArray[np.integer]
    ) -> None:
        """Store a rendered frame.

        Args:
            stamp_ns: the frame's stamp, int64 nanoseconds; registering a
                stamp again replaces that frame.
            rgb: ``(H, W, 3) uint8`` RGB as rendered.
            labels: ``(H, W)`` integer material ids (``NO_MATERIAL`` for none);
                stored as an int16 copy.
        """
        check_rgb(rgb)
        if labels.shape != rgb.shape[:2] or not np.issubdtype(labels.dtype, np.integer):
            msg = (
                f"labels must be an integer array of shape {rgb.shape[:2]} like rgb, "
                f"got {labels.shape} {labels.dtype}"
            )
            raise ValueError(msg)
        stored = labels.astype(np.int16, copy=True)
        stored.flags.writeable = False
        frame = _Frame(self._thumb(rgb), stored)
        with self._lock:
            self._frames[int(stamp_ns)] = frame
            self._frames.move_to_end(int(stamp_ns))
            while len(self._frames) > self.maxlen:
                self._frames.popitem(last=False)
                self._evicted += 1

    def labels_for(self, stamp_ns: int) -> npt.NDArray[np.int16] | None:
        """The (read-only) label image registered under ``stamp_ns``, or None."""
        with self._lock:
            frame = self._frames.get(int(stamp_ns))
        return None if frame is None else frame.labels

    def latest(self) -> tuple[int, npt.NDArray[np.int16]] | None:
        """The most recently registered ``(stamp_ns, labels)``, or None if empty."""
        with self._lock:
            if not self._frames:
                return None
            stamp = next(reversed(self._frames))
            return stamp, self._frames[stamp].labels

    def match(self, rgb: npt.NDArray[np.uint8]) -> tuple[int, npt.NDArray[np.int16]] | None:
        """The registered frame that looks most like ``rgb``.

        ``rgb`` may be a JPEG-decoded or rescaled copy of a registered frame:
        thumbnails compare at a fixed size. Equal distances go to the newest
        frame.

        Returns:
            ``(stamp_ns, labels)``, or None when the registry is empty or the
            nearest frame is further than ``max_match_rms``.
        """
        thumb = self._thumb(check_rgb(rgb))
        with self._lock:
            items = list(self._frames.items())
        if not items:
            return None
        stack = np.stack([f.thumb for _, f in items])
        rms = np.sqrt(np.mean((stack - thumb) ** 2, axis=(1, 2, 3)))
        # Reverse so argmin's first-minimum rule prefers the newest frame.
        best = len(items) - 1 - int(np.argmin(rms[::-1]))
        if rms[best] > self.max_match_rms:
            return None
        stamp, frame = items[best]
        return stamp, frame.labels

    def stamps(self) -> tuple[int, ...]:
        """Registered stamps, oldest first."""
        with self._lock:
            return tuple(self._frames)

    @property
    def evicted(self) -> int:
        """Frames dropped from the ring so far."""
        with self._lock:
            return self._evicted

    def __len__(self) -> int:
        with self._lock:
            return len(self._frames)
