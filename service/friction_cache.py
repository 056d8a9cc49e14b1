"""The friction cache: what keeps the VLM off the critical path.

Every camera frame is segmented with the prompts this cache holds, at the
segmenter's own rate; the VLM only refreshes the cache on the side. Each
entry is one material identity (METHOD.md §6 and "improved"):

* ``continuity="canonical"`` (default): names resolve through
  :class:`workers.materials.MaterialRegistry` (normalised words, aliases, head
  noun), and mu is the mean of the last ``mu_window`` answers for that
  material, so the VLM's noise (Table II: +-0.1) averages out.
* ``continuity="paper"``: the paper's rule. A new name sharing a word with a
  known material reuses it *and its earlier mu* (the earlier value is fed
  back into the next prompt).
* ``continuity="off"``: every distinct normalised name is its own material
  and takes the latest mu, and the VLM's prompt lists no known materials
  (the paper's runs "without friction continuity", Table III).

The cache is plain data plus a JSON round trip (``to_dict``/``from_dict``,
``save``/``load``) so it persists across restarts.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from workers.materials import MaterialRegistry, normalise_name, shares_word
from workers.perception.protocols import MaterialAnswer, MaterialGuess

__all__ = ["CachedMaterial", "FrictionCache"]

Continuity = Literal["canonical", "paper", "off"]
CACHE_FORMAT = 1


@dataclass(slots=True)
class CachedMaterial:
    """One material the VLM named. Times are seconds on the service clock."""

    id: int
    name: str
    prompt: str
    mu: float
    confidence: float
    first_seen_s: float
    last_seen_s: float
    answers: int = 1
    mu_samples: deque[float] = field(default_factory=deque)
    names_seen: set[str] = field(default_factory=set)

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "name": self.name,
            "prompt": self.prompt,
            "mu": self.mu,
            "confidence": self.confidence,
            "first_seen_s": self.first_seen_s,
            "last_seen_s": self.last_seen_s,
            "answers": self.answers,
            "mu_samples": list(self.mu_samples),
            "names_seen": sorted(self.names_seen),
        }


class FrictionCache:
    """Known materials with their friction, resolved by identity."""

    def __init__(
        self,
        *,
        continuity: Continuity = "canonical",
        mu_window: int = 8,
        max_prompts: int = 6,
        stale_s: float = 30.0,
        default_confidence: float = 0.7,
    ) -> None:
        if continuity not in ("canonical", "paper", "off"):
            msg = f"continuity must be 'canonical', 'paper' or 'off', got {continuity!r}"
            raise ValueError(msg)
        if mu_window < 1 or max_prompts < 1 or not stale_s > 0:
            msg = "mu_window and max_prompts must be >= 1 and stale_s > 0"
            raise ValueError(msg)
        self.continuity: Continuity = continuity
        self.mu_window = mu_window
        self.max_prompts = max_prompts
        self.stale_s = stale_s
        self.default_confidence = default_confidence
        self.registry = MaterialRegistry()
        self.materials: dict[int, CachedMaterial] = {}
        self.updates = 0

    def __len__(self) -> int:
        return len(self.materials)

    def _find(self, name: str) -> int | None:
        if self.continuity == "canonical":
            return self.registry.resolve(name)
        norm = normalise_name(name)
        for m in self.materials.values():
            if self.continuity == "off":
                if norm in m.names_seen:
                    return m.id
            elif any(shares_word(name, seen) for seen in m.names_seen):
                return m.id
        return None

    def update(self, answer: MaterialAnswer, now_s: float) -> list[int]:
        """Fold one VLM answer in; returns the material ids in answer order."""
        ids: list[int] = []
        for guess in answer.materials:
            conf = self.default_confidence if guess.confidence is None else guess.confidence
            mid = self._find(guess.name)
            if mid is None or mid not in self.materials:
                mid = self.registry.add(guess.name) if mid is None else mid
                self.materials[mid] = CachedMaterial(
                    id=mid,
                    name=self.registry.name_of(mid),
                    prompt=guess.name,
                    mu=guess.mu,
                    confidence=conf,
                    first_seen_s=now_s,
                    last_seen_s=now_s,
                    mu_samples=deque([guess.mu], maxlen=self.mu_window),
                    names_seen={normalise_name(guess.name)},
                )
            else:
                m = self.materials[mid]
                m.answers += 1
                m.last_seen_s = now_s
                m.prompt = guess.name
                m.names_seen.add(normalise_name(guess.name))
                if self.continuity == "canonical":
                    m.mu_samples.append(guess.mu)
                    m.mu = sum(m.mu_samples) / len(m.mu_samples)
                    m.confidence = max(m.confidence, conf)
                    if normalise_name(guess.name) != normalise_name(m.name):
                        self.registry.register_alias(mid, guess.name)
                elif self.continuity == "off":
                    m.mu = guess.mu
                    m.confidence = conf
                # paper: the earlier friction value is kept as it was.
            if mid not in ids:
                ids.append(mid)
        self.updates += 1
        return ids

    def prompts(self, now_s: float) -> list[tuple[int, str]]:
        """(id, prompt) to segment, most recently seen first, stale ones left out."""
        fresh = [m for m in self.materials.values() if now_s - m.last_seen_s <= self.stale_s]
        fresh.sort(key=lambda m: m.last_seen_s, reverse=True)
        return [(m.id, m.prompt) for m in fresh[: self.max_prompts]]

    def hints(self) -> list[MaterialGuess]:
        """Known materials for the next VLM prompt (the paper's continuity); none when
        continuity is off, so the model names and prices every image afresh."""
        if self.continuity == "off":
            return []
        return [
            MaterialGuess(name=m.prompt, mu=m.mu, confidence=m.confidence)
            for m in self.materials.values()
        ]

    def mu_of(self, material_id: int) -> float:
        return self.materials[material_id].mu

    def name_of(self, material_id: int) -> str:
        return self.materials[material_id].name

    def names(self) -> dict[int, str]:
        return {mid: m.name for mid, m in self.materials.items()}

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": CACHE_FORMAT,
            "continuity": self.continuity,
            "registry": self.registry.to_dict(),
            "materials": [m.to_dict() for m in self.materials.values()],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], **kwargs: Any) -> FrictionCache:
        if d.get("format") != CACHE_FORMAT:
            msg = (
                f"friction cache format {d.get('format')!r} is not supported (want {CACHE_FORMAT})"
            )
            raise ValueError(msg)
        cache = cls(continuity=d.get("continuity", "canonical"), **kwargs)
        cache.registry = MaterialRegistry.from_dict(d["registry"])
        for md in d["materials"]:
            m = CachedMaterial(
                id=int(md["id"]),
                name=str(md["name"]),
                prompt=str(md["prompt"]),
                mu=float(md["mu"]),
                confidence=float(md["confidence"]),
                first_seen_s=float(md["first_seen_s"]),
                last_seen_s=float(md["last_seen_s"]),
                answers=int(md["answers"]),
                mu_samples=deque(md["mu_samples"], maxlen=cache.mu_window),
                names_seen=set(md["names_seen"]),
            )
            cache.materials[m.id] = m
        return cache

    def save(self, path: str | Path) -> None:
        """Atomic write: a crash mid-save never leaves a torn file."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=p.name, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(self.to_dict(), f, indent=1)
        Path(tmp).replace(p)

    @classmethod
    def load(cls, path: str | Path, **kwargs: Any) -> FrictionCache:
        try:
            with Path(path).open() as f:
                data = json.load(f)
        except json.JSONDecodeError as exc:
            msg = f"friction cache {path} is not valid JSON: {exc}"
            raise ValueError(msg) from None
        return cls.from_dict(data, **kwargs)
