"""Material identity across VLM answers (METHOD.md §6, the paper's III-F, and beyond).

The VLM names the same ground differently from frame to frame (Table II:
"light brown wood", "beige ply wood", "brown wood", "tan wood"). Two rules:

* The paper's: two names are one material when they share at least one word
  (:func:`shares_word`; stopwords like "the", "of" do not count). It is
  loose: "brown wood" and "brown rubber" share "brown".
* Ours, canonical identity (:class:`MaterialRegistry`): a name reduces to a
  *material key*, its head noun plus the surface conditions it names
  (:func:`material_key`). Colour and shade words, other modifiers and carrier
  nouns ("floor", "board", "road") are dropped, so all four names of Table II
  are "wood", and "white snow" and "packed snow" are "snow". Conditions that
  change friction by a lot (wet, icy, loose, muddy, ...) keep materials apart:
  "wet concrete" (mu ~0.60) is not "dry concrete" (~0.75). "Dry" is the
  default the friction tables assume, so "dry concrete" is "concrete".

Pure: no files, no clocks. Persistence is ``to_dict`` / ``from_dict``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

__all__ = [
    "MaterialRegistry",
    "head_noun",
    "material_key",
    "name_words",
    "normalise_name",
    "shares_word",
]

STOPWORDS = frozenset({"the", "a", "an", "of", "and", "or", "with", "on", "in", "at", "to", "some"})
"""Words that never make two names one material."""

MODIFIERS = frozenset(
    {
        # colours and shades
        "white", "grey", "gray", "brown", "tan", "beige", "light", "dark", "black", "red",
        "green", "blue", "yellow", "orange", "pink", "purple", "cream", "ivory", "golden",
        "silver", "pale", "bright", "dull", "colored", "coloured", "reddish", "brownish",
        "grayish", "greyish", "whitish", "darker", "lighter",
        # appearance and state that do not change friction much
        "packed", "fresh", "old", "new", "smooth", "rough", "textured", "flat", "natural",
        "painted", "worn", "clean", "dirty", "fine", "coarse", "solid", "thin", "thick",
        "dry",  # the tables' default condition
    }
)  # fmt: skip
"""Words dropped before finding the head noun."""

CONDITIONS = frozenset(
    {
        "wet", "damp", "moist", "icy", "frozen", "frosty", "muddy", "loose", "oily", "greasy",
        "flooded", "slippery", "snowy", "sandy", "polished", "glazed",
    }
)  # fmt: skip
"""Surface conditions that change friction: names that differ in these stay apart."""

CARRIERS = frozenset(
    {
        "floor", "flooring", "ground", "surface", "road", "path", "pathway", "board", "panel",
        "sheet", "ramp", "slab", "terrain", "area", "patch", "mat", "plate", "layer", "cover",
        "covering", "texture", "material",
    }
)  # fmt: skip
"""Nouns that name where a material lies, not the material ("rubber mat" is rubber)."""

# Adjectives of a material, and compounds whose head is the material.
_WORD_FORMS: Mapping[str, str] = {
    "wooden": "wood",
    "rubbery": "rubber",
    "metallic": "metal",
    "grassy": "grass",
    "rocky": "rock",
    "stony": "stone",
    "plywood": "ply wood",
    "hardwood": "hard wood",
    "softwood": "soft wood",
}
_PHRASES: Mapping[str, str] = {
    "oriented strand board": "osb",
}
# Plural nouns that singularisation must leave alone.
_INVARIANT = frozenset({"gas", "canvas", "grass", "glass", "moss", "lens", "asbestos", "series"})

_PUNCT = re.compile(r"[^\w\s]|_")
_SPACE = re.compile(r"\s+")


def _singular(word: str) -> str:
    """Simple English singularisation: enough for material names, not a lemmatiser."""
    if len(word) <= 3 or word in _INVARIANT or word.endswith(("ss", "us", "is")):
        return word
    if word.endswith("ies") and len(word) > 4:
        return word[:-3] + "y"
    if word.endswith(("sses", "shes", "ches", "xes", "zes")):
        return word[:-2]
    if word.endswith("s"):
        return word[:-1]
    return word


def normalise_name(s: str) -> str:
    """Lower case, punctuation to spaces, whitespace collapsed, words singularised.

    ``normalise_name("  Beige, Ply-Wood boards ")`` is ``"beige ply wood board"``.
    """
    text = _SPACE.sub(" ", _PUNCT.sub(" ", s.lower())).strip()
    return " ".join(_singular(w) for w in text.split(" ") if w)


def name_words(s: str) -> frozenset[str]:
    """The normalised words of a name, stopwords removed."""
    return frozenset(w for w in normalise_name(s).split() if w not in STOPWORDS)


def shares_word(a: str, b: str) -> bool:
    """The paper's continuity rule: the names share at least one (non-stop) word."""
    return bool(name_words(a) & name_words(b))


def _core_words(s: str) -> tuple[list[str], list[str]]:
    """(words after phrase and word-form expansion, the same without stop/modifier words)."""
    text = normalise_name(s)
    for phrase, repl in _PHRASES.items():
        text = re.sub(rf"\b{phrase}\b", repl, text)
    words = " ".join(_WORD_FORMS.get(w, w) for w in text.split()).split()
    core = [w for w in words if w not in STOPWORDS and w not in MODIFIERS]
    return words, core


def head_noun(s: str) -> str:
    """The material noun of a name: the last word left after dropping modifiers.

    Colour, shade and appearance words, conditions and carrier nouns are
    dropped ("beige ply wood" -> "wood", "wet concrete floor" -> "concrete").
    When nothing is left, the last carrier or, failing that, the last word
    stands in ("icy road" -> "road"). ``""`` for an empty name.
    """
    words, core = _core_words(s)
    nouns = [w for w in core if w not in CONDITIONS]
    for candidates in ([w for w in nouns if w not in CARRIERS], nouns, core, words):
        if candidates:
            return candidates[-1]
    return ""


def material_key(s: str) -> tuple[str, frozenset[str]]:
    """The canonical identity of a name: ``(head noun, conditions named)``."""
    _, core = _core_words(s)
    return head_noun(s), frozenset(w for w in core if w in CONDITIONS)


@dataclass
class MaterialRegistry:
    """Canonical materials with stable small integer ids (0, 1, 2, ...).

    A name resolves, in order, by its exact normalised form, by a registered
    alias, or by its :func:`material_key` (the first material added with that
    key wins). Ids never change and are never reused, so they can live in a
    map layer (``material``, int16).
    """

    VERSION: ClassVar[int] = 1
    """The ``to_dict`` format version."""

    _names: list[str] = field(default_factory=list, init=False)
    _aliases: list[list[str]] = field(default_factory=list, init=False)
    _by_name: dict[str, int] = field(default_factory=dict, init=False)
    _by_key: dict[tuple[str, frozenset[str]], int] = field(default_factory=dict, init=False)

    def __len__(self) -> int:
        return len(self._names)

    def _check_id(self, material_id: int) -> None:
        if not (0 <= material_id < len(self._names)):
            msg = f"unknown material id {material_id!r} (known: 0..{len(self._names) - 1})"
            raise ValueError(msg)

    @staticmethod
    def _norm(name: str, what: str) -> str:
        n = normalise_name(name)
        if not n:
            msg = f"material {what} {name!r} is empty after normalisation"
            raise ValueError(msg)
        return n

    def resolve(self, name: str) -> int | None:
        """The id of the material ``name`` denotes, or None when it is new."""
        n = normalise_name(name)
        if not n:
            return None
        if n in self._by_name:
            return self._by_name[n]
        return self._by_key.get(material_key(n))

    def add(self, name: str, *, aliases: Iterable[str] = ()) -> int:
        """Register a new material; returns its id.

        Raises ``ValueError`` when the name or an alias is already an exact
        name or alias of a material. A name that merely shares a material key
        with an existing one is added as a distinct material (an explicit add
        wins), but ``resolve`` of other names with that key keeps returning
        the first.
        """
        n = self._norm(name, "name")
        alias_list = [self._norm(a, "alias") for a in aliases]
        for x in (n, *alias_list):
            if x in self._by_name:
                msg = f"material name {x!r} is already registered as id {self._by_name[x]}"
                raise ValueError(msg)
        mid = len(self._names)
        self._names.append(n)
        self._aliases.append([])
        self._by_name[n] = mid
        self._by_key.setdefault(material_key(n), mid)
        for a in alias_list:
            self.register_alias(mid, a)
        return mid

    def resolve_or_add(self, name: str) -> tuple[int, bool]:
        """``(id, created)``: resolve ``name``, else add it.

        A name that resolved by its key (not exactly) is recorded as an alias,
        so the variants the VLM used stay visible and persist.
        """
        mid = self.resolve(name)
        if mid is None:
            return self.add(name), True
        n = normalise_name(name)
        if n not in self._by_name:
            self.register_alias(mid, n)
        return mid, False

    def register_alias(self, material_id: int, alias: str) -> None:
        """Make ``alias`` resolve to ``material_id``; a no-op if it already does."""
        self._check_id(material_id)
        a = self._norm(alias, "alias")
        owner = self._by_name.get(a)
        if owner == material_id:
            return
        if owner is not None:
            msg = f"alias {a!r} already names material {owner} ({self._names[owner]!r})"
            raise ValueError(msg)
        self._by_name[a] = material_id
        self._aliases[material_id].append(a)

    def name_of(self, material_id: int) -> str:
        """The canonical (normalised) name of a material."""
        self._check_id(material_id)
        return self._names[material_id]

    def aliases_of(self, material_id: int) -> tuple[str, ...]:
        """The aliases of a material, in the order registered."""
        self._check_id(material_id)
        return tuple(self._aliases[material_id])

    def names(self) -> dict[int, str]:
        """Id -> canonical name for every material (e.g. for ``explain_cell``)."""
        return dict(enumerate(self._names))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: ``{"version": 1, "materials": [{"id", "name", "aliases"}]}``."""
        return {
            "version": self.VERSION,
            "materials": [
                {"id": i, "name": n, "aliases": list(self._aliases[i])}
                for i, n in enumerate(self._names)
            ],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> MaterialRegistry:
        """Inverse of :meth:`to_dict`; a newer version or inconsistent ids raise ``ValueError``."""
        version = d.get("version")
        if version != cls.VERSION:
            msg = f"material registry version {version!r} is not supported (expected {cls.VERSION})"
            raise ValueError(msg)
        items = d.get("materials")
        if not isinstance(items, Sequence) or isinstance(items, str):
            msg = "material registry needs a 'materials' list"
            raise ValueError(msg)
        reg = cls()
        for pos, item in enumerate(items):
            try:
                mid, name, aliases = item["id"], item["name"], item.get("aliases", [])
            except (KeyError, TypeError):
                msg = f"material entry {pos} needs 'id' and 'name', got {item!r}"
                raise ValueError(msg) from None
            if mid != pos:
                msg = f"material ids must be 0, 1, 2, ... in order; entry {pos} has id {mid!r}"
                raise ValueError(msg)
            if not isinstance(name, str) or not all(isinstance(a, str) for a in aliases):
                msg = f"material entry {pos}: name and aliases must be strings"
                raise ValueError(msg)
            reg.add(name, aliases=aliases)
        return reg
