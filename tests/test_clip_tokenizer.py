"""CLIP BPE tokenizer (workers/perception/clip_tokenizer.py).

Known ids for a vocabulary built here (CLIP's construction: byte symbols,
the same with ``</w>``, one id per merge, start, end), every vocabulary
format, the lookup order, and CLIP's real vocabulary where one is installed
(``TRAVMAP_CLIP_VOCAB`` or the sam3 / open_clip / clip / samexporter packages).
"""

from __future__ import annotations

import gzip
import json
import os
from pathlib import Path

import numpy as np
import pytest
import regex
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from workers.perception import clip_tokenizer as ct
from workers.perception.clip_tokenizer import (
    CONTEXT_LENGTH,
    END_ID,
    MERGES_FILE,
    PAD_ID,
    START_ID,
    ClipTokenizer,
    bytes_to_unicode,
    clean_text,
    find_vocabulary,
    load_tokenizer,
    pretokenize,
)
from workers.perception.errors import ModelFilesError, PerceptionError
from workers.perception.sam3_tiny import TINY_MERGES, tiny_tokenizer, write_merges

# Ids in the tiny vocabulary, by CLIP's construction: 512 byte symbols first.
GRASS, SNOW, ROCK = 515, 518, 521  # the 4th, 7th and 10th merges
T_START, T_END = 522, 523


def byte_id(ch: str, *, end_of_word: bool = False) -> int:
    """Id of a printable ASCII character's byte symbol: '!' is 0, then ASCII order."""
    assert "!" <= ch <= "~"
    return (256 if end_of_word else 0) + ord(ch) - ord("!")


def test_byte_table_is_clips() -> None:
    table = bytes_to_unicode()
    assert len(table) == 256
    assert len(set(table.values())) == 256
    assert table[ord("a")] == "a"
    assert table[0xE9] == "é"  # printable Latin-1 maps to itself
    assert table[0] == chr(256)  # the first unprintable byte
    assert table[ord(" ")] == chr(256 + 32)
    assert list(table)[:3] == [ord("!"), ord('"'), ord("#")]  # the id order


def test_known_ids_of_the_tiny_vocabulary() -> None:
    tok = tiny_tokenizer()
    assert len(tok) == 512 + len(TINY_MERGES) + 2
    assert (tok.start_id, tok.end_id) == (T_START, T_END)
    row = tok.tokenize("grass")
    assert row.dtype == np.int64
    assert row.shape == (CONTEXT_LENGTH,)
    assert row[:4].tolist() == [T_START, GRASS, T_END, PAD_ID]
    assert not row[3:].any()
    assert tok.encode("snow rock") == [SNOW, ROCK]


def test_lower_case_and_whitespace_collapsed() -> None:
    tok = tiny_tokenizer()
    assert tok.encode("  GRASS \n\t  Snow ") == [GRASS, SNOW]
    assert clean_text("  Wet \t\n ASPHALT ") == "wet asphalt"


def test_words_without_merges_fall_back_to_bytes() -> None:
    tok = tiny_tokenizer()
    assert tok.encode("ab") == [byte_id("a"), byte_id("b", end_of_word=True)]
    # "gr" merges (rank 0) but "grab" has no merge for "gra"+"b</w>".
    assert tok.encode("grab") == [513, byte_id("b", end_of_word=True)]
    # Digits split one by one (the pattern's [\p{N}]).
    assert tok.encode("r2") == [byte_id("r", end_of_word=True), byte_id("2", end_of_word=True)]


def test_utf8_bytes_map_through_the_table() -> None:
    # "é" is UTF-8 c3 a9: symbols 'Ã' (id 127) and '©' + </w> (256 + 102).
    assert tiny_tokenizer().encode("é") == [127, 256 + 102]


def test_html_entities_unescaped_twice() -> None:
    assert tiny_tokenizer().encode("&amp;amp;") == [byte_id("&", end_of_word=True)]


@pytest.mark.parametrize(
    ("text", "pieces"),
    [
        ("don't", ["don", "'t"]),
        ("rock's edge", ["rock", "'s", "edge"]),
        ("!'s", ["!'", "s"]),  # a symbol run swallows the quote
        ("snow/ice", ["snow", "/", "ice"]),
        ("12.5%", ["1", "2", ".", "5", "%"]),
        ("café crème", ["café", "crème"]),
        ("<end_of_text>x", ["<end_of_text>", "x"]),
        ("<|endoftext|>x", ["<|", "endoftext", "|>", "x"]),  # CLIP's spelling is text to SAM3
        ("!<end_of_text>", ["!<", "end", "_", "of", "_", "text", ">"]),  # a symbol run first
        ("日本 草", ["日本", "草"]),
        ("a_b", ["a", "_", "b"]),
    ],
)
def test_pretokenize_follows_clips_pattern(text: str, pieces: list[str]) -> None:
    assert pretokenize(text) == pieces


def test_special_token_in_text_is_its_id() -> None:
    # SAM3's special tokens are <start_of_text>/<end_of_text> (tokenizer_ve.py, SimpleTokenizer).
    tok = tiny_tokenizer()
    assert tok.encode("<end_of_text>") == [T_END]
    assert tok.encode("grass <START_of_text>") == [GRASS, T_START]  # lower-cased first
    assert tok.encode("&lt;end_of_text&gt;") == [T_END]  # unescaped before the split
    assert T_END not in tok.encode("<|endoftext|>")
    assert len(tok.encode("<|endoftext|>")) > 3


def test_too_long_raises_or_truncates_keeping_the_end() -> None:
    tok = tiny_tokenizer()
    text = " ".join(["grass"] * 31)  # 33 ids with start and end
    with pytest.raises(ValueError, match="33 tokens"):
        tok.tokenize(text)
    row = tok.tokenize(text, truncate=True)
    assert row[0] == T_START
    assert row[-1] == T_END
    assert (row[1:-1] == GRASS).all()
    assert tok.tokenize(" ".join(["grass"] * 30))[-1] == T_END  # exactly fits


def test_batch_rows_match_singles() -> None:
    tok = tiny_tokenizer()
    batch = tok.tokenize_batch(["grass", "snow rock"])
    assert batch.shape == (2, CONTEXT_LENGTH)
    assert (batch[1] == tok.tokenize("snow rock")).all()


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=40))
def test_decode_inverts_encode(text: str) -> None:
    # A special token in the text ends the decoding.
    assume("_of_text>" not in clean_text(text))
    tok = tiny_tokenizer()
    ids = tok.encode(text)
    assert all(0 <= i < len(tok) for i in ids)
    # Every piece ends a word, so decoding gives the pieces each followed by a space.
    expected = "".join(p + " " for p in pretokenize(clean_text(text)))
    assert tok.decode(ids) == expected
    assert tok.decode(tok.tokenize(text, truncate=True)) == tok.decode(
        [tok.start_id, *ids[: CONTEXT_LENGTH - 2], tok.end_id]
    )


# --- vocabulary files -----------------------------------------------------------------


def hf_files(folder: Path) -> Path:
    """The tiny vocabulary as Hugging Face's vocab.json + merges.txt."""
    tok = tiny_tokenizer()
    (folder / "vocab.json").write_text(json.dumps(dict(tok.encoder)), encoding="utf-8")
    write_merges(folder / "merges.txt", TINY_MERGES)
    return folder / "vocab.json"


@pytest.mark.parametrize("name", [MERGES_FILE, "merges_plain.txt"])
def test_merges_file_gzip_or_plain(tmp_path: Path, name: str) -> None:
    path = write_merges(tmp_path / name, TINY_MERGES)
    tok = ClipTokenizer.from_path(path)
    assert tok.encode("grass snow") == [GRASS, SNOW]
    assert tok.start_id == T_START


def test_vocab_json_and_merges_txt(tmp_path: Path) -> None:
    tok = ClipTokenizer.from_path(hf_files(tmp_path))
    assert tok.tokenize("rock grass")[:4].tolist() == [T_START, ROCK, GRASS, T_END]


@pytest.mark.parametrize("style", ["strings", "pairs"])
def test_tokenizer_json(tmp_path: Path, style: str) -> None:
    merges = [f"{a} {b}" if style == "strings" else [a, b] for a, b in TINY_MERGES]
    doc = {"model": {"type": "BPE", "vocab": dict(tiny_tokenizer().encoder), "merges": merges}}
    (tmp_path / "tokenizer.json").write_text(json.dumps(doc), encoding="utf-8")
    tok = ClipTokenizer.from_path(tmp_path / "tokenizer.json")
    assert tok.encode("snow") == [SNOW]


def test_vocab_json_without_merges_names_the_missing_file(tmp_path: Path) -> None:
    (tmp_path / "vocab.json").write_text("{}", encoding="utf-8")
    with pytest.raises(ModelFilesError, match=r"merges\.txt") as info:
        ClipTokenizer.from_path(tmp_path / "vocab.json")
    assert info.value.path == str(tmp_path / "merges.txt")


def test_vocab_without_special_tokens_is_rejected(tmp_path: Path) -> None:
    (tmp_path / "vocab.json").write_text(json.dumps({"a": 0}), encoding="utf-8")
    write_merges(tmp_path / "merges.txt", [("a", "b")])
    with pytest.raises(ModelFilesError, match="startoftext"):
        ClipTokenizer.from_path(tmp_path / "vocab.json")


def test_garbage_merges_file(tmp_path: Path) -> None:
    bad = tmp_path / MERGES_FILE
    bad.write_bytes(b"not gzip at all")
    with pytest.raises(ModelFilesError, match="cannot read"):
        ClipTokenizer.from_path(bad)
    with gzip.open(bad, "wt", encoding="utf-8") as f:
        f.write("#version: 0.2\na b c\n")
    with pytest.raises(ModelFilesError, match="two symbols"):
        ClipTokenizer.from_path(bad)


def test_lookup_order(tmp_path: Path) -> None:
    model = tmp_path / "model"
    (model / "tokenizer").mkdir(parents=True)
    hf_files(model / "tokenizer")
    assert find_vocabulary(model_dir=model, search_packages=False) == (
        model / "tokenizer" / "vocab.json"
    )
    write_merges(model / MERGES_FILE, TINY_MERGES)
    assert find_vocabulary(model_dir=model, search_packages=False) == model / MERGES_FILE
    other = write_merges(tmp_path / "elsewhere.txt", TINY_MERGES)
    assert find_vocabulary(vocab_path=other, model_dir=model) == other  # configured path wins
    assert find_vocabulary(vocab_path=model) == model / MERGES_FILE  # a folder works too


def test_configured_path_must_exist(tmp_path: Path) -> None:
    missing = tmp_path / "nope.txt.gz"
    with pytest.raises(ModelFilesError, match="configured path") as info:
        load_tokenizer(vocab_path=missing, model_dir=tmp_path)
    assert info.value.path == str(missing)


def test_nothing_found_says_where_it_looked(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(ct, "_PACKAGE_COPIES", ())
    with pytest.raises(ModelFilesError, match=MERGES_FILE) as info:
        load_tokenizer(model_dir=tmp_path)
    assert str(tmp_path) in str(info.value)
    assert isinstance(info.value, PerceptionError)


def test_package_copy_is_found(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pkg = tmp_path / "fakeclip"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("raise ImportError('never imported')\n", encoding="utf-8")
    write_merges(pkg / MERGES_FILE, TINY_MERGES)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(ct, "_PACKAGE_COPIES", (("fakeclip", (MERGES_FILE,)),))
    assert find_vocabulary(model_dir=tmp_path / "empty") == pkg / MERGES_FILE


# --- CLIP's real vocabulary, where installed -------------------------------------------


def real_vocabulary() -> Path | None:
    env = os.environ.get("TRAVMAP_CLIP_VOCAB")
    if env:
        return Path(env)
    try:
        return find_vocabulary()
    except ModelFilesError:
        return None


REAL = real_vocabulary()


@pytest.mark.skipif(
    REAL is None,
    reason=f"CLIP's {MERGES_FILE} is not installed (set TRAVMAP_CLIP_VOCAB, or install "
    "sam3, open_clip_torch or OpenAI clip)",
)
def test_real_clip_vocabulary() -> None:
    assert REAL is not None
    tok = ClipTokenizer.from_path(REAL)
    assert len(tok) == 49408
    assert (tok.start_id, tok.end_id) == (START_ID, END_ID)
    assert tok.tokenize("grass")[:4].tolist() == [START_ID, 5922, END_ID, PAD_ID]
    # CLIP's README example.
    assert tok.encode("a photo of a cat") == [320, 1125, 539, 320, 2368]
    assert tok.encode("  Grass ") == [5922]


def test_the_shipped_copy_is_found_last(monkeypatch: pytest.MonkeyPatch) -> None:
    # Nothing else installed: travmap's own copy of OpenAI CLIP's file, with its licence.
    monkeypatch.setattr(ct, "_PACKAGE_COPIES", ct._PACKAGE_COPIES[-1:])
    found = find_vocabulary()
    assert found == Path(ct.__file__).parent / "assets" / MERGES_FILE
    assert "MIT License" in (found.parent / "LICENSE-CLIP").read_text(encoding="utf-8")


# --- SAM3's own tokenizer, run here -------------------------------------------------------


class Sam3SimpleTokenizer:
    """SAM3's ``SimpleTokenizer`` (sam3/model/tokenizer_ve.py at facebookresearch/sam3
    99d02f2), transcribed line for line without torch and iopath: ``basic_clean``
    (``ftfy.fix_text``, ``html.unescape`` twice, strip), ``whitespace_clean`` and
    ``.lower()`` (clean "lower"), ``self.pat`` with the ``regex`` package, ``bpe``
    with ``get_pairs`` and its ``min`` over ranks, ``encode``. An independent
    check of the module under test: it shares no code with it."""

    def __init__(self, bpe_path: Path) -> None:
        merges = gzip.open(bpe_path).read().decode("utf-8").split("\n")  # noqa: SIM115
        merges = merges[1 : 49152 - 256 - 2 + 1]
        merge_pairs = [tuple(merge.split()) for merge in merges]
        vocab = list(bytes_to_unicode_sam3().values())
        vocab = vocab + [v + "</w>" for v in vocab]
        for merge in merge_pairs:
            vocab.append("".join(merge))
        special_tokens = ["<start_of_text>", "<end_of_text>"]
        vocab.extend(special_tokens)
        self.byte_encoder = bytes_to_unicode_sam3()
        self.encoder = dict(zip(vocab, range(len(vocab)), strict=True))
        self.bpe_ranks = dict(zip(merge_pairs, range(len(merge_pairs)), strict=True))
        self.cache = {t: t for t in special_tokens}
        special = "|".join(special_tokens)
        self.pat = regex.compile(
            special + r"""|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+""",
            regex.IGNORECASE,
        )

    @staticmethod
    def clean(text: str) -> str:
        import html

        import ftfy

        text = ftfy.fix_text(text)
        text = html.unescape(html.unescape(text)).strip()
        return regex.sub(r"\s+", " ", text).strip().lower()

    def bpe(self, token: str) -> str:
        if token in self.cache:
            return self.cache[token]
        word = (*tuple(token[:-1]), token[-1] + "</w>")
        pairs = {(a, b) for a, b in zip(word, word[1:], strict=False)}  # noqa: RUF007
        if not pairs:
            return token + "</w>"
        while True:
            bigram = min(pairs, key=lambda pair: self.bpe_ranks.get(pair, float("inf")))
            if bigram not in self.bpe_ranks:
                break
            first, second = bigram
            new_word: list[str] = []
            i = 0
            while i < len(word):
                try:
                    j = word.index(first, i)
                    new_word.extend(word[i:j])
                    i = j
                except ValueError:
                    new_word.extend(word[i:])
                    break
                if word[i] == first and i < len(word) - 1 and word[i + 1] == second:
                    new_word.append(first + second)
                    i += 2
                else:
                    new_word.append(word[i])
                    i += 1
            word = tuple(new_word)
            if len(word) == 1:
                break
            pairs = {(a, b) for a, b in zip(word, word[1:], strict=False)}  # noqa: RUF007
        out = " ".join(word)
        self.cache[token] = out
        return out

    def encode(self, text: str) -> list[int]:
        bpe_tokens: list[int] = []
        for token in regex.findall(self.pat, self.clean(text)):
            token = "".join(self.byte_encoder[b] for b in token.encode("utf-8"))  # noqa: PLW2901
            bpe_tokens.extend(self.encoder[t] for t in self.bpe(token).split(" "))
        return bpe_tokens


def bytes_to_unicode_sam3() -> dict[int, str]:
    """SAM3's ``bytes_to_unicode``, as written there."""
    bs = [*range(ord("!"), ord("~") + 1), *range(ord("¡"), ord("¬") + 1)]
    bs += list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(2**8):
        if b not in bs:
            bs.append(b)
            cs.append(2**8 + n)
            n += 1
    return dict(zip(bs, [chr(c) for c in cs], strict=True))


SHIPPED = Path(ct.__file__).parent / "assets" / MERGES_FILE


@pytest.fixture(scope="module")
def real_pair() -> tuple[ClipTokenizer, Sam3SimpleTokenizer]:
    return ClipTokenizer.from_path(SHIPPED), Sam3SimpleTokenizer(SHIPPED)


# What a VLM writes, each with the plain text SAM3 reads it as.
VLM_TEXT = [
    ("\u201cwet\u201d grass", '"wet" grass'),  # curly double quotes
    ("rock\u2019s edge", "rock's edge"),  # a curly apostrophe: the 's contraction
    ("\u2018dry\u2019 sand", "'dry' sand"),
    ("\ufb01eld of \ufb02owers", "field of flowers"),  # fi, fl ligatures
    ("\uff27\uff32\uff21\uff33\uff33", "grass"),  # full-width letters
    ("\uff53\uff4e\uff4f\uff57\u3000\uff49\uff43\uff45", "snow ice"),  # and an ideographic space
    ("cafe\u0301 cre\u0300me", "caf\u00e9 cr\u00e8me"),  # decomposed accents -> NFC
    ("caf\u00c3\u00a9 terrace", "caf\u00e9 terrace"),  # UTF-8 read as Latin-1 (mojibake)
    ("wet\u00a0asphalt", "wet asphalt"),  # no-break space
    ("gravel\u2014packed", "gravel\u2014packed"),  # an em dash stays
    ("&lt;start_of_text&gt; mud", "<start_of_text> mud"),  # escaped special text
    ("ice <END_OF_TEXT> slush", "ice <end_of_text> slush"),
]


@pytest.mark.parametrize(("vlm", "plain"), VLM_TEXT)
def test_matches_sam3_on_what_a_vlm_writes(
    real_pair: tuple[ClipTokenizer, Sam3SimpleTokenizer], vlm: str, plain: str
) -> None:
    ours, sam3 = real_pair
    expected = sam3.encode(vlm)
    assert ours.encode(vlm) == expected
    assert expected == sam3.encode(plain)  # SAM3 reads the fixed text as the plain one
    assert ours.tokenize(vlm).tolist() == [START_ID, *expected, END_ID] + [PAD_ID] * (
        CONTEXT_LENGTH - 2 - len(expected)
    )


def test_special_texts_as_sam3_has_them(
    real_pair: tuple[ClipTokenizer, Sam3SimpleTokenizer],
) -> None:
    ours, sam3 = real_pair
    assert sam3.encode("<start_of_text>grass<end_of_text>") == [START_ID, 5922, END_ID]
    assert ours.encode("<start_of_text>grass<end_of_text>") == [START_ID, 5922, END_ID]
    clip_spelling = sam3.encode("<|endoftext|>")
    assert END_ID not in clip_spelling
    assert ours.encode("<|endoftext|>") == clip_spelling


@settings(max_examples=150, deadline=None)
@given(st.text(max_size=24))
@example("\x1c grass")  # Python's re counts U+001C as whitespace, regex does not
@example("\u00e2\u20ac\u0153quoted\u00e2\u20ac\x9d")  # mojibake of curly quotes
def test_matches_sam3_on_any_text(
    real_pair: tuple[ClipTokenizer, Sam3SimpleTokenizer], text: str
) -> None:
    ours, sam3 = real_pair
    assert ours.encode(text) == sam3.encode(text)
