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
``save``/``load``) so it persists across restarts:

* the write is durable: temporary file, ``fsync``, rename, ``fsync`` of the
  directory (a power cut leaves the old file or the new one, never none);
* the *configuration* decides continuity, ``mu_window``, ``max_prompts`` and
  staleness; the file only brings the materials and their names;
* a corrupt file (not JSON, wrong shapes, ``null``, a NaN mu) is renamed
  ``<file>.corrupt-<UTC time>`` with a warning and the service starts empty
  (:meth:`FrictionCache.restore`), it never stops start-up;
* what the wheels felt (:mod:`workers.traction`) is kept beside the VLM's
  answers, per canonical material name and per robot (``evidence``): this
  robot's own, and what the fleet reported for the others, each robot's
  sufficient statistics replaced, never added twice. :meth:`posterior_of`
  combines them with the VLM's prior (mean: its answers' mean; spread: their
  standard deviation); :meth:`learned_mu` is the value the map uses;
* entries read from the file are prompted at once after a restart, for
  ``restored_stale_s`` counted from the load (their ``last_seen_s`` is on the
  previous run's clock, long stale): a rebooted robot segments with what it
  knew before the VLM has answered once.
"""

from __future__ import annotations

import json
import logging
import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from service.runtime.config import ServiceConfig
from service.store.container import set_aside, write_atomic
from workers.materials import MaterialRegistry, material_key, normalise_name, shares_word
from workers.perception.protocols import MaterialAnswer, MaterialGuess
from workers.traction import (
    Evidence,
    MaterialEvidence,
    Posterior,
    TractionParams,
    evidence_from_dict,
    evidence_to_dict,
    posterior,
)

__all__ = ["CachedMaterial", "FrictionCache", "cache_from_config", "cache_settings"]

log = logging.getLogger(__name__)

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
    # Service-clock time the entry was read from a file (None: learnt in this run).
    # Not persisted: it belongs to this run.
    restored_s: float | None = None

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
        max_hints: int = 5,
        restored_stale_s: float = 600.0,
        default_confidence: float = 0.7,
    ) -> None:
        """Args (times in seconds on the service clock):

        continuity: how names map to materials (module docstring).
        mu_window: VLM answers averaged per material (canonical).
        max_prompts: materials segmented per frame, most recently seen first.
        stale_s: a material unseen for this long is not prompted.
        max_hints: materials listed in the next VLM prompt, most relevant first.
        restored_stale_s: an entry read from a file is prompted for this long
            after the load even though the VLM has not seen it again.
        default_confidence: confidence of an answer that gives none, 0..1.
        """
        if continuity not in ("canonical", "paper", "off"):
            msg = f"continuity must be 'canonical', 'paper' or 'off', got {continuity!r}"
            raise ValueError(msg)
        if mu_window < 1 or max_prompts < 1 or max_hints < 1:
            msg = (
                "mu_window, max_prompts and max_hints must be >= 1, got "
                f"{mu_window}, {max_prompts}, {max_hints}"
            )
            raise ValueError(msg)
        if not (stale_s > 0 and restored_stale_s >= 0):
            msg = f"need stale_s > 0 and restored_stale_s >= 0, got {stale_s}, {restored_stale_s}"
            raise ValueError(msg)
        self.continuity: Continuity = continuity
        self.mu_window = mu_window
        self.max_prompts = max_prompts
        self.stale_s = stale_s
        self.max_hints = max_hints
        self.restored_stale_s = restored_stale_s
        self.default_confidence = default_confidence
        self.registry = MaterialRegistry()
        self.materials: dict[int, CachedMaterial] = {}
        self.updates = 0
        # canonical material name -> robot -> that robot's slip evidence.
        self.evidence: dict[str, dict[str, MaterialEvidence]] = {}
        self.robot = "local"
        # Set (cache_from_config) when the map learns mu from slip: mu_of is then
        # the posterior's used value wherever there is evidence.
        self.learning: TractionParams | None = None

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

    def _fresh(self, m: CachedMaterial, now_s: float) -> bool:
        if now_s - m.last_seen_s <= self.stale_s:
            return True
        # Read from a file: usable for a while after the load, so a restart does not
        # wait for the VLM (deploy/edge.toml: "a rebooted robot segments at once").
        return m.restored_s is not None and now_s - m.restored_s <= self.restored_stale_s

    def prompts(self, now_s: float) -> list[tuple[int, str]]:
        """(id, prompt) to segment, most recently seen first, stale ones left out.

        ``now_s``: service clock, s. Entries restored from a file count as fresh
        for ``restored_stale_s`` after the load.
        """
        fresh = [m for m in self.materials.values() if self._fresh(m, now_s)]
        fresh.sort(key=lambda m: m.last_seen_s, reverse=True)
        return [(m.id, m.prompt) for m in fresh[: self.max_prompts]]

    def hints(self, limit: int | None = None) -> list[MaterialGuess]:
        """The few most relevant known materials for the next VLM prompt (continuity).

        At most ``limit`` (default ``max_hints``): most recently seen first, then
        the most often named. Listing every material ever seen would grow the
        prompt without bound and invite the model to name materials not in view.
        None when continuity is off: the model names and prices every image afresh.
        """
        if self.continuity == "off":
            return []
        n = self.max_hints if limit is None else limit
        ranked = sorted(self.materials.values(), key=lambda m: (-m.last_seen_s, -m.answers, m.id))
        return [MaterialGuess(name=m.prompt, mu=m.mu, confidence=m.confidence) for m in ranked[:n]]

    # -- what the wheels felt --

    def fleet_name(self, material_id: int) -> str:
        """The material's name across robots: its canonical key ("packed snow" -> "snow",
        "wet concrete" -> "wet concrete"), so every robot's ids meet on one name."""
        head, conditions = material_key(self.materials[material_id].name)
        return " ".join([*sorted(conditions), head])

    def add_evidence(self, material_id: int, ev: Evidence, params: TractionParams) -> None:
        """This robot's evidence on ``material_id`` (an unknown id is ignored)."""
        if material_id not in self.materials:
            return
        name = self.fleet_name(material_id)
        own = self.evidence.setdefault(name, {}).setdefault(self.robot, MaterialEvidence())
        own.add(ev, params)

    def set_remote_evidence(self, robot: str, name: str, ev: MaterialEvidence) -> bool:
        """Another robot's whole evidence on material ``name``, replacing what it sent before.

        Returns False (and keeps nothing) for this robot's own name: an echo of
        its own report must not count twice.
        """
        if robot == self.robot:
            return False
        self.evidence.setdefault(name, {})[robot] = ev
        return True

    def own_evidence(self) -> dict[str, MaterialEvidence]:
        """This robot's evidence by material name (what it reports to the fleet)."""
        return {n: by[self.robot] for n, by in self.evidence.items() if self.robot in by}

    def merged_evidence(self, name: str) -> MaterialEvidence:
        total = MaterialEvidence()
        for ev in self.evidence.get(name, {}).values():
            total = total.merged(ev)
        return total

    def prior_of(self, material_id: int) -> tuple[float, float]:
        """The VLM's prior: (mean, std) of its answers for the material (std 0 for one)."""
        m = self.materials[material_id]
        xs = list(m.mu_samples) or [m.mu]
        mean = m.mu
        var = sum((x - mean) ** 2 for x in xs) / max(len(xs) - 1, 1)
        return mean, math.sqrt(var)

    def posterior_of(self, material_id: int, params: TractionParams) -> Posterior:
        """The VLM's prior and every robot's evidence on the material, combined."""
        mean, std = self.prior_of(material_id)
        return posterior(mean, std, self.merged_evidence(self.fleet_name(material_id)), params)

    def learned_mu(self, material_id: int, params: TractionParams) -> float:
        """The mu the map uses when learning is on (the safety rules applied)."""
        return self.posterior_of(material_id, params).used

    def mu_of(self, material_id: int) -> float:
        """The mu the map uses: the VLM's, or the learnt one where the wheels said more."""
        if self.learning is not None and self.fleet_name(material_id) in self.evidence:
            return self.learned_mu(material_id, self.learning)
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
            "evidence": {
                name: {robot: evidence_to_dict(ev) for robot, ev in by.items()}
                for name, by in self.evidence.items()
            },
        }

    @classmethod
    def from_dict(cls, d: Any, *, now_s: float | None = None, **kwargs: Any) -> FrictionCache:
        """Inverse of :meth:`to_dict`, checked field by field.

        ``kwargs`` are the constructor's (the configuration) and win over the
        file: ``continuity`` is taken from the file only when not given. With
        ``now_s`` (service clock, s) the entries count as restored then (see
        :meth:`prompts`). Raises ``ValueError`` naming what is wrong.
        """
        if not isinstance(d, dict):
            msg = f"friction cache must be a JSON object, got {type(d).__name__}"
            raise ValueError(msg)
        if d.get("format") != CACHE_FORMAT:
            msg = (
                f"friction cache format {d.get('format')!r} is not supported (want {CACHE_FORMAT})"
            )
            raise ValueError(msg)
        file_continuity = d.get("continuity", "canonical")
        kwargs.setdefault("continuity", file_continuity)
        if kwargs["continuity"] != file_continuity:
            log.info(
                "friction cache: written with continuity %r, the configuration's %r applies",
                file_continuity, kwargs["continuity"],
            )  # fmt: skip
        cache = cls(**kwargs)
        registry = d.get("registry")
        if not isinstance(registry, dict):
            msg = "friction cache needs a 'registry' object"
            raise ValueError(msg)
        cache.registry = MaterialRegistry.from_dict(registry)
        items = d.get("materials")
        if not isinstance(items, list):
            msg = "friction cache needs a 'materials' list"
            raise ValueError(msg)
        for pos, md in enumerate(items):
            m = _material_from_dict(md, pos, cache.mu_window, len(cache.registry))
            if m.id in cache.materials:
                msg = f"friction cache: material {pos} repeats id {m.id}"
                raise ValueError(msg)
            if cache.continuity == "canonical":
                if file_continuity == "canonical" and m.mu_samples:
                    # The configured window applies to what was averaged before.
                    m.mu = sum(m.mu_samples) / len(m.mu_samples)
                else:
                    # Other rules do not keep the samples: start the average from the mu.
                    m.mu_samples = deque([m.mu], maxlen=cache.mu_window)
            m.restored_s = now_s
            cache.materials[m.id] = m
        # Older files have no evidence: nothing was learnt then.
        evidence = d.get("evidence", {})
        if not isinstance(evidence, dict):
            msg = "friction cache: 'evidence' must be an object"
            raise ValueError(msg)
        for name, by in evidence.items():
            if not isinstance(by, dict):
                msg = f"friction cache: evidence[{name!r}] must be an object of robots"
                raise ValueError(msg)
            cache.evidence[name] = {
                str(robot): evidence_from_dict(e, f"evidence[{name!r}][{robot!r}]")
                for robot, e in by.items()
            }
        return cache

    def save(self, path: str | Path) -> None:
        """Atomic and durable write: temporary file, fsync, rename, fsync of the directory.

        A crash or power cut mid-save leaves the old file or the new one,
        never a torn or empty one.
        """
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps(self.to_dict(), indent=1, allow_nan=False)
        write_atomic(p, text.encode("utf-8"))

    @classmethod
    def load(cls, path: str | Path, *, now_s: float | None = None, **kwargs: Any) -> FrictionCache:
        """Read a file written by :meth:`save`; ``ValueError`` when it is not one."""
        try:
            with Path(path).open(encoding="utf-8") as f:
                data = json.load(f)
        except json.JSONDecodeError as exc:
            msg = f"friction cache {path} is not valid JSON: {exc}"
            raise ValueError(msg) from None
        except UnicodeDecodeError as exc:
            msg = f"friction cache {path} is not UTF-8 text: {exc}"
            raise ValueError(msg) from None
        try:
            return cls.from_dict(data, now_s=now_s, **kwargs)
        except ValueError as exc:
            msg = f"friction cache {path}: {exc}"
            raise ValueError(msg) from None

    @classmethod
    def restore(cls, path: str | Path, *, now_s: float, **kwargs: Any) -> FrictionCache:
        """The cache in ``path`` if there is a good one, else an empty cache; never raises
        for the file's content.

        A corrupt file is renamed ``<path>.corrupt-<UTC time>`` (kept for a
        post-mortem, and so the next save does not overwrite the evidence)
        with a warning. A missing file is a first start. An unreadable one
        (permissions) is left where it is, with a warning.
        """
        p = Path(path)
        try:
            cache = cls.load(p, now_s=now_s, **kwargs)
        except FileNotFoundError:
            return cls(**kwargs)
        except ValueError as exc:
            aside = set_aside(p)
            log.warning("%s; set aside as %s, starting with an empty cache", exc, aside)
            return cls(**kwargs)
        except OSError as exc:
            log.warning("cannot read the friction cache %s (%s); starting empty", p, exc)
            return cls(**kwargs)
        log.info("friction cache: %d materials from %s", len(cache), p)
        return cache


def cache_from_config(cfg: ServiceConfig, *, now_s: float) -> FrictionCache:
    """The service's cache: the configuration's rules, the file's materials (if any).

    ``service.mode = "paper"`` is the paper's continuity with the first mu
    kept, unless ``cache.continuity`` is ``"off"`` (the paper's runs without
    continuity, Table III). ``now_s`` (service clock, s) is when restored entries count from.
    """
    kwargs = cache_settings(cfg)
    if cfg.cache.path:
        cache = FrictionCache.restore(cfg.cache.path, now_s=now_s, **kwargs)
    else:
        cache = FrictionCache(**kwargs)
    cache.robot = cfg.bus.robot  # whose evidence is this robot's own
    if cfg.learning.enabled and cfg.service.mode != "paper":
        cache.learning = cfg.learning.traction_params()
    return cache


def cache_settings(cfg: ServiceConfig) -> dict[str, Any]:
    """The :class:`FrictionCache` constructor's arguments for ``cfg`` (the config's rules)."""
    c = cfg.cache
    paper = cfg.service.mode == "paper"
    return {
        "continuity": "paper" if paper and c.continuity != "off" else c.continuity,
        "mu_window": 1 if paper else c.mu_window,
        "max_prompts": c.max_prompts,
        "stale_s": c.stale_s,
        "max_hints": c.max_hints,
        "restored_stale_s": c.restored_stale_s,
    }


def _number(md: dict[str, Any], key: str, pos: int) -> float:
    v = md.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        msg = f"material {pos}: {key!r} must be a finite number, got {v!r}"
        raise ValueError(msg)
    return float(v)


def _material_from_dict(md: Any, pos: int, mu_window: int, n_registered: int) -> CachedMaterial:
    """One checked entry of the file's ``materials`` list."""
    if not isinstance(md, dict):
        msg = f"material {pos} must be an object, got {md!r:.60}"
        raise ValueError(msg)
    mid = md.get("id")
    if isinstance(mid, bool) or not isinstance(mid, int) or not 0 <= mid < n_registered:
        msg = f"material {pos}: id {mid!r} is not one of the registry's 0..{n_registered - 1}"
        raise ValueError(msg)
    for key in ("name", "prompt"):
        if not isinstance(md.get(key), str) or not md[key].strip():
            msg = f"material {pos}: {key!r} must be a non-empty string, got {md.get(key)!r}"
            raise ValueError(msg)
    mu = _number(md, "mu", pos)
    conf = _number(md, "confidence", pos)
    if mu < 0 or not 0 <= conf <= 1:
        msg = f"material {pos}: need mu >= 0 and confidence in [0, 1], got {mu}, {conf}"
        raise ValueError(msg)
    answers = md.get("answers", 1)
    if isinstance(answers, bool) or not isinstance(answers, int) or answers < 1:
        msg = f"material {pos}: 'answers' must be an integer >= 1, got {answers!r}"
        raise ValueError(msg)
    samples = md.get("mu_samples", [])
    names = md.get("names_seen", [])
    if not isinstance(samples, list) or not all(
        not isinstance(x, bool) and isinstance(x, int | float) and math.isfinite(x) and x >= 0
        for x in samples
    ):
        msg = f"material {pos}: 'mu_samples' must be a list of finite mu >= 0"
        raise ValueError(msg)
    if not isinstance(names, list) or not all(isinstance(x, str) for x in names):
        msg = f"material {pos}: 'names_seen' must be a list of strings"
        raise ValueError(msg)
    return CachedMaterial(
        id=mid,
        name=md["name"],
        prompt=md["prompt"],
        mu=mu,
        confidence=conf,
        first_seen_s=_number(md, "first_seen_s", pos),
        last_seen_s=_number(md, "last_seen_s", pos),
        answers=answers,
        mu_samples=deque((float(x) for x in samples), maxlen=mu_window),
        names_seen=set(names),
    )
