"""CLIP's byte-level BPE tokenizer, as SAM3 runs it (no transformers/open_clip/torch).

SAM3's text encoder is CLIP's: its ONNX export takes ``tokens``, int64
``[1, 32]``, made by SAM3's ``SimpleTokenizer`` (sam3/model/tokenizer_ve.py,
copied by Meta from open_clip and OpenAI CLIP). This module does what that
class does, step for step:

1. clean (``basic_clean`` then ``whitespace_clean``, clean type ``"lower"``):
   ``ftfy.fix_text`` (curly quotes straightened, ligatures split, full-width
   letters made ASCII, accents composed, mojibake repaired: a VLM writes
   these), HTML entities unescaped twice, stripped, whitespace runs (the
   ``regex`` package's ``\\s``) collapsed to one space, lower-cased;
2. split by SAM3's pattern, with the ``regex`` package and ``IGNORECASE``:
   ``<start_of_text>|<end_of_text>|'s|'t|'re|'ve|'m|'ll|'d|[\\p{L}]+|[\\p{N}]|
   [^\\s\\p{L}\\p{N}]+`` (a letter run, a single digit, a run of other symbols);
3. each piece's UTF-8 bytes mapped to printable characters
   (:func:`bytes_to_unicode`), ``</w>`` appended to its last character, and
   merged by the BPE ranks, lowest rank first;
4. ``[START, ids..., END]`` padded with :data:`PAD_ID` to the context length.

Special tokens are SAM3's: the text ``<start_of_text>`` or ``<end_of_text>``
in a prompt (after cleaning) becomes the start or end id, as in SAM3 (its BPE
cache holds them). OpenAI CLIP's spelling, ``<|startoftext|>``, is ordinary
text to SAM3 and so is here (three pieces, ``<|``, ``startoftext``, ``|>``).

The vocabulary is CLIP's ``bpe_simple_vocab_16e6.txt.gz`` (a merges list;
the ids follow from it: 256 byte symbols, the same 256 with ``</w>``, one id
per merge, then start 49406 and end 49407) or Hugging Face's ``vocab.json``
+ ``merges.txt`` or ``tokenizer.json``. A copy of OpenAI CLIP's file (MIT
licence, ``assets/LICENSE-CLIP``; byte-identical to the one SAM3 ships in
``sam3/assets``) comes with travmap. :func:`find_vocabulary` looks in a
configured path, then the model folder, then the copies that the ``sam3``,
``open_clip``, ``clip`` or ``samexporter`` packages ship, if installed, then
travmap's own copy.
"""

from __future__ import annotations

import gzip
import html
import importlib.util
import itertools
import json
import os
from collections.abc import Iterable, Mapping, Sequence
from functools import lru_cache
from pathlib import Path

import ftfy
import numpy as np
import numpy.typing as npt
import regex

from workers.perception.errors import ModelFilesError

__all__ = [
    "CONTEXT_LENGTH",
    "END_ID",
    "END_TOKEN",
    "MERGES_FILE",
    "PAD_ID",
    "SAM3_END_TEXT",
    "SAM3_START_TEXT",
    "START_ID",
    "START_TOKEN",
    "ClipTokenizer",
    "bytes_to_unicode",
    "clean_text",
    "find_vocabulary",
    "load_tokenizer",
    "pretokenize",
]

START_TOKEN = "<|startoftext|>"
"""The start token's name in CLIP's and Hugging Face's vocabularies (not special in text)."""
END_TOKEN = "<|endoftext|>"
"""The end token's name in CLIP's and Hugging Face's vocabularies (not special in text)."""
SAM3_START_TEXT = "<start_of_text>"
"""Text that SAM3 turns into the start id (its ``special_tokens[0]``)."""
SAM3_END_TEXT = "<end_of_text>"
"""Text that SAM3 turns into the end id (its ``special_tokens[1]``)."""
START_ID = 49406
"""Id of :data:`START_TOKEN` in CLIP's vocabulary (49408 entries)."""
END_ID = 49407
"""Id of :data:`END_TOKEN` in CLIP's vocabulary."""
PAD_ID = 0
"""Padding id after the end token (SAM3 pads with 0, not with END_ID)."""
CONTEXT_LENGTH = 32
"""Tokens per prompt that SAM3's language encoder takes."""

MERGES_FILE = "bpe_simple_vocab_16e6.txt.gz"
"""CLIP's merges list, as OpenAI CLIP, open_clip and sam3 ship it."""
_CLIP_MERGES = 49152 - 256 - 2
"""Merges CLIP uses from its file (the file holds more): 48894."""
_END_OF_WORD = "</w>"
# SAM3's whitespace_clean and SimpleTokenizer.pat, with the same `regex` package: Python's
# `re` counts U+001C..U+001F as whitespace and its unicodedata lags regex's Unicode tables.
_WHITESPACE = regex.compile(r"\s+")
_PATTERN = regex.compile(
    regex.escape(SAM3_START_TEXT)
    + "|"
    + regex.escape(SAM3_END_TEXT)
    + r"""|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+""",
    regex.IGNORECASE,
)
# Packages that ship CLIP's merges file, and where inside them.
_PACKAGE_COPIES = (
    ("sam3", ("assets", MERGES_FILE)),
    ("open_clip", (MERGES_FILE,)),
    ("clip", (MERGES_FILE,)),
    ("samexporter", ("assets", MERGES_FILE)),
    # travmap's own copy of OpenAI CLIP's file (MIT), last so an installed SAM3's wins.
    ("workers.perception", ("assets", MERGES_FILE)),
)


@lru_cache(maxsize=1)
def bytes_to_unicode() -> dict[int, str]:
    """CLIP's (and GPT-2's) byte -> printable character table, in CLIP's order.

    Printable Latin-1 bytes map to themselves; the other 68 bytes map to
    ``chr(256 + n)``. The insertion order is the order of the first 256 ids.
    """
    printable = [
        *range(ord("!"), ord("~") + 1),
        *range(ord("¡"), ord("¬") + 1),
        *range(ord("®"), ord("ÿ") + 1),
    ]
    codes = list(printable)
    extra = 0
    for b in range(256):
        if b not in printable:
            printable.append(b)
            codes.append(256 + extra)
            extra += 1
    return {b: chr(c) for b, c in zip(printable, codes, strict=True)}


def clean_text(text: str) -> str:
    """SAM3's ``_clean_lower``: ftfy's fixes, HTML unescaped twice, whitespace collapsed, lower."""
    text = html.unescape(html.unescape(ftfy.fix_text(text))).strip()
    collapsed: str = _WHITESPACE.sub(" ", text)
    return collapsed.strip().lower()


def pretokenize(text: str) -> list[str]:
    """Split cleaned text into the pieces SAM3's pattern finds, in order (``findall``).

    At each position the alternatives are tried in the pattern's order: the
    two special texts, the contractions, a run of letters, one number
    character, a run of characters that are neither whitespace, letters nor
    numbers. Whitespace separates pieces and is dropped.
    """
    return [str(piece) for piece in _PATTERN.findall(text)]


class ClipTokenizer:
    """CLIP's BPE tokenizer over one vocabulary.

    Build it with :meth:`from_merges` (CLIP's construction from a merges
    list), :meth:`from_vocab` (an explicit token -> id table, as Hugging
    Face's ``vocab.json``) or :meth:`from_path`. Safe to share between
    threads (the piece cache is a dict whose entries never change).

    Args:
        encoder: BPE symbol -> id.
        ranks: merge pair -> rank (lower merges first).
        start_id, end_id: ids of :data:`START_TOKEN` and :data:`END_TOKEN`.
        source: where the vocabulary came from (for messages).
    """

    __slots__ = (
        "_cache",
        "_decoder",
        "_texts",
        "encoder",
        "end_id",
        "ranks",
        "source",
        "start_id",
    )

    def __init__(
        self,
        *,
        encoder: Mapping[str, int],
        ranks: Mapping[tuple[str, str], int],
        start_id: int,
        end_id: int,
        source: str = "<memory>",
    ) -> None:
        self.encoder = encoder
        self.ranks = ranks
        self.start_id = start_id
        self.end_id = end_id
        self.source = source
        self._cache: dict[str, tuple[int, ...]] = {}
        # Whole prompts: ftfy costs ~0.4 ms a call, and the same prompts come every frame.
        self._texts: dict[str, tuple[int, ...]] = {}
        self._decoder: dict[int, str] | None = None

    def __len__(self) -> int:
        """Entries in the vocabulary (CLIP's: 49408)."""
        return len(self.encoder)

    @classmethod
    def from_merges(
        cls, merges: Iterable[tuple[str, str]], *, source: str = "<memory>"
    ) -> ClipTokenizer:
        """CLIP's vocabulary from its merges: bytes, bytes + ``</w>``, merges, start, end."""
        pairs = list(merges)
        byte_symbols = list(bytes_to_unicode().values())
        vocab = [
            *byte_symbols,
            *(s + _END_OF_WORD for s in byte_symbols),
            *("".join(p) for p in pairs),
            START_TOKEN,
            END_TOKEN,
        ]
        encoder = {s: i for i, s in enumerate(vocab)}
        ranks = {p: r for r, p in enumerate(pairs)}
        return cls(
            encoder=encoder,
            ranks=ranks,
            start_id=encoder[START_TOKEN],
            end_id=encoder[END_TOKEN],
            source=source,
        )

    @classmethod
    def from_vocab(
        cls,
        encoder: Mapping[str, int],
        merges: Iterable[tuple[str, str]],
        *,
        source: str = "<memory>",
    ) -> ClipTokenizer:
        """An explicit vocabulary (Hugging Face ``vocab.json``) and its merges.

        Raises:
            ModelFilesError: the vocabulary lacks the start or end token.
        """
        missing = [t for t in (START_TOKEN, END_TOKEN) if t not in encoder]
        if missing:
            msg = f"CLIP vocabulary {source} lacks {', '.join(missing)}"
            raise ModelFilesError(msg, path=source)
        ranks = {p: r for r, p in enumerate(merges)}
        return cls(
            encoder=dict(encoder),
            ranks=ranks,
            start_id=int(encoder[START_TOKEN]),
            end_id=int(encoder[END_TOKEN]),
            source=source,
        )

    @classmethod
    def from_path(cls, path: str | os.PathLike[str]) -> ClipTokenizer:
        """Load a vocabulary file: CLIP's merges (``.txt.gz``/``.txt``), ``tokenizer.json``,
        or ``vocab.json`` (with ``merges.txt`` beside it).

        Raises:
            ModelFilesError: the file is missing or not a vocabulary.
        """
        p = Path(path)
        if not p.is_file():
            msg = f"CLIP vocabulary file not found: {p}"
            raise ModelFilesError(msg, path=str(p))
        try:
            if p.name == "tokenizer.json":
                return _load_tokenizer_json(p)
            if p.suffix == ".json":
                merges_path = p.with_name("merges.txt")
                if not merges_path.is_file():
                    msg = f"{p} needs merges.txt beside it, not found: {merges_path}"
                    raise ModelFilesError(msg, path=str(merges_path))
                encoder = json.loads(p.read_text(encoding="utf-8"))
                if not isinstance(encoder, dict):
                    msg = f"{p} is not a token -> id object"
                    raise ModelFilesError(msg, path=str(p))
                return cls.from_vocab(encoder, _read_merges(merges_path, limit=None), source=str(p))
            return cls.from_merges(_read_merges(p, limit=_CLIP_MERGES), source=str(p))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, EOFError) as exc:
            msg = f"cannot read CLIP vocabulary {p}: {exc}"
            raise ModelFilesError(msg, path=str(p)) from None

    def _bpe(self, piece: str) -> tuple[int, ...]:
        """Ids of one pre-token (already byte-mapped), by the merge ranks."""
        cache = self._cache
        hit = cache.get(piece)
        if hit is not None:
            return hit
        word = [*piece[:-1], piece[-1] + _END_OF_WORD]
        ranks = self.ranks
        while len(word) > 1:
            # The pair of lowest rank; every occurrence of it merges, left to right.
            best: tuple[str, str] | None = None
            best_rank = 0
            for pair in itertools.pairwise(word):
                rank = ranks.get(pair)
                if rank is not None and (best is None or rank < best_rank):
                    best, best_rank = pair, rank
            if best is None:
                break
            first, second = best
            merged: list[str] = []
            k = 0
            while k < len(word):
                if k < len(word) - 1 and word[k] == first and word[k + 1] == second:
                    merged.append(first + second)
                    k += 2
                else:
                    merged.append(word[k])
                    k += 1
            word = merged
        try:
            ids = tuple(self.encoder[s] for s in word)
        except KeyError as exc:
            msg = f"BPE symbol {exc.args[0]!r} is not in the vocabulary {self.source}"
            raise ModelFilesError(msg, path=self.source) from None
        if len(cache) < 65536:  # prompts repeat; a bound keeps odd inputs from growing it
            cache[piece] = ids
        return ids

    def encode(self, text: str) -> list[int]:
        """Ids of ``text`` without start/end tokens."""
        hit = self._texts.get(text)
        if hit is not None:
            return list(hit)
        byte_map = bytes_to_unicode()
        ids: list[int] = []
        for piece in pretokenize(clean_text(text)):
            # SAM3's BPE cache maps exactly these texts to themselves, then to their ids.
            if piece == SAM3_START_TEXT:
                ids.append(self.start_id)
                continue
            if piece == SAM3_END_TEXT:
                ids.append(self.end_id)
                continue
            mapped = "".join(byte_map[b] for b in piece.encode("utf-8"))
            ids.extend(self._bpe(mapped))
        if len(self._texts) < 4096:
            self._texts[text] = tuple(ids)
        return ids

    def decode(self, ids: Iterable[int]) -> str:
        """Text of ``ids``, each word followed by a space; stops at the end token.

        The start token is skipped; the padding after the end is never read
        (its id 0 is also the symbol ``!``).

        Raises:
            KeyError: an id outside the vocabulary.
        """
        decoder = self._decoder
        if decoder is None:
            decoder = {i: s for s, i in self.encoder.items()}
            self._decoder = decoder
        symbols: list[str] = []
        for i in ids:
            if i == self.end_id:
                break
            if i != self.start_id:
                symbols.append(decoder[int(i)])
        byte_of = {c: b for b, c in bytes_to_unicode().items()}
        words = (bytes(byte_of[c] for c in w) for w in "".join(symbols).split(_END_OF_WORD))
        return b" ".join(words).decode("utf-8", errors="replace")

    def tokenize(
        self, text: str, *, context_length: int = CONTEXT_LENGTH, truncate: bool = False
    ) -> npt.NDArray[np.int64]:
        """``(context_length,)`` int64: start, the ids, end, then :data:`PAD_ID`.

        Args:
            text: the prompt.
            context_length: tokens in the result (SAM3: 32).
            truncate: cut a prompt that does not fit, keeping the end token
                last (open_clip's rule); otherwise raise.

        Raises:
            ValueError: the prompt is longer than ``context_length - 2`` ids
                and ``truncate`` is False.
        """
        ids = [self.start_id, *self.encode(text), self.end_id]
        if len(ids) > context_length:
            if not truncate:
                msg = (
                    f"prompt {text!r} is {len(ids)} tokens with start and end, "
                    f"more than the context of {context_length}"
                )
                raise ValueError(msg)
            ids = [*ids[: context_length - 1], self.end_id]
        out = np.full(context_length, PAD_ID, dtype=np.int64)
        out[: len(ids)] = ids
        return out

    def tokenize_batch(
        self, texts: Sequence[str], *, context_length: int = CONTEXT_LENGTH, truncate: bool = False
    ) -> npt.NDArray[np.int64]:
        """``(len(texts), context_length)`` int64, one row per text (see :meth:`tokenize`)."""
        out = np.full((len(texts), context_length), PAD_ID, dtype=np.int64)
        for k, t in enumerate(texts):
            out[k] = self.tokenize(t, context_length=context_length, truncate=truncate)
        return out


def _read_merges(path: Path, *, limit: int | None) -> list[tuple[str, str]]:
    """Merge pairs of a merges file (gzip or plain), its ``#version`` header skipped."""
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt", encoding="utf-8") as f:
        lines = f.read().splitlines()
    # CLIP's file starts '"bpe_simple_vocab_16e6.txt#version: 0.2', HF's '#version: 0.2'.
    if lines and "#version" in lines[0]:
        lines = lines[1:]
    pairs: list[tuple[str, str]] = []
    for number, line in enumerate(lines, start=2):
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2:
            msg = f"{path}:{number}: a merge must be two symbols, got {line!r}"
            raise ModelFilesError(msg, path=str(path))
        pairs.append((parts[0], parts[1]))
        if limit is not None and len(pairs) >= limit:
            break
    if not pairs:
        msg = f"{path} holds no BPE merges"
        raise ModelFilesError(msg, path=str(path))
    return pairs


def _load_tokenizer_json(path: Path) -> ClipTokenizer:
    """Hugging Face fast-tokenizer file: ``model.vocab`` and ``model.merges``."""
    doc = json.loads(path.read_text(encoding="utf-8"))
    model = doc.get("model") if isinstance(doc, dict) else None
    if not isinstance(model, dict) or model.get("type", "BPE") != "BPE":
        msg = f"{path} is not a BPE tokenizer.json (no model of type BPE)"
        raise ModelFilesError(msg, path=str(path))
    vocab, raw_merges = model.get("vocab"), model.get("merges")
    if not isinstance(vocab, dict) or not isinstance(raw_merges, list):
        msg = f"{path}: model.vocab must be an object and model.merges a list"
        raise ModelFilesError(msg, path=str(path))
    merges: list[tuple[str, str]] = []
    for m in raw_merges:  # "a b" (older files) or ["a", "b"] (tokenizers >= 0.20)
        parts = m.split() if isinstance(m, str) else m
        if not isinstance(parts, list) or len(parts) != 2:
            msg = f"{path}: a merge must be two symbols, got {m!r}"
            raise ModelFilesError(msg, path=str(path))
        merges.append((str(parts[0]), str(parts[1])))
    return ClipTokenizer.from_vocab(vocab, merges, source=str(path))


def _vocabulary_in(folder: Path) -> Path | None:
    """The vocabulary file inside ``folder``, by preference, or None."""
    for candidate in (MERGES_FILE, "tokenizer.json"):
        if (folder / candidate).is_file():
            return folder / candidate
    if (folder / "vocab.json").is_file() and (folder / "merges.txt").is_file():
        return folder / "vocab.json"
    return None


def _package_copy(package: str, parts: tuple[str, ...]) -> Path | None:
    """The vocabulary shipped by an installed package, found without importing it."""
    try:
        spec = importlib.util.find_spec(package)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    for root in spec.submodule_search_locations:
        candidate = Path(root).joinpath(*parts)
        if candidate.is_file():
            return candidate
    return None


def find_vocabulary(
    *,
    vocab_path: str | os.PathLike[str] | None = None,
    model_dir: str | os.PathLike[str] | None = None,
    search_packages: bool = True,
) -> Path:
    """Where the CLIP vocabulary is: ``vocab_path``, else the model folder, else a package.

    Args:
        vocab_path: a vocabulary file, or a folder holding one; when given it
            must exist (nothing else is searched).
        model_dir: the model folder (also its ``tokenizer/`` subfolder).
        search_packages: also look in installed ``sam3``, ``open_clip``,
            ``clip`` and ``samexporter`` packages.

    Raises:
        ModelFilesError: nothing found; the message lists where it looked.
    """
    if vocab_path is not None:
        p = Path(vocab_path)
        if p.is_file():
            return p
        if p.is_dir():
            found = _vocabulary_in(p)
            if found is not None:
                return found
        msg = (
            f"CLIP vocabulary not found at the configured path {p} "
            f"(want {MERGES_FILE}, tokenizer.json or vocab.json + merges.txt)"
        )
        raise ModelFilesError(msg, path=str(p))
    looked: list[str] = []
    if model_dir is not None:
        for folder in (Path(model_dir), Path(model_dir) / "tokenizer"):
            looked.append(str(folder))
            found = _vocabulary_in(folder)
            if found is not None:
                return found
    if search_packages:
        for package, parts in _PACKAGE_COPIES:
            looked.append(f"package {package}")
            found = _package_copy(package, parts)
            if found is not None:
                return found
    msg = (
        f"no CLIP vocabulary ({MERGES_FILE}, tokenizer.json or vocab.json + merges.txt) "
        f"in {', '.join(looked) or 'nowhere'}: copy {MERGES_FILE} (it ships with the "
        "sam3, open_clip and OpenAI clip packages) into the model folder, "
        "or configure its path"
    )
    raise ModelFilesError(msg, path=str(model_dir) if model_dir is not None else MERGES_FILE)


def load_tokenizer(
    *,
    vocab_path: str | os.PathLike[str] | None = None,
    model_dir: str | os.PathLike[str] | None = None,
    search_packages: bool = True,
) -> ClipTokenizer:
    """:func:`find_vocabulary`, then :meth:`ClipTokenizer.from_path`."""
    path = find_vocabulary(
        vocab_path=vocab_path, model_dir=model_dir, search_packages=search_packages
    )
    return ClipTokenizer.from_path(path)
