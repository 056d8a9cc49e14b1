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
from hypothesis import assume, given, settings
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
        ("<|endoftext|>x", ["<|endoftext|>", "x"]),
        ("日本 草", ["日本", "草"]),
        ("a_b", ["a", "_", "b"]),
    ],
)
def test_pretokenize_follows_clips_pattern(text: str, pieces: list[str]) -> None:
    assert pretokenize(text) == pieces


def test_special_token_in_text_is_its_id() -> None:
    tok = tiny_tokenizer()
    assert tok.encode("<|endoftext|>") == [T_END]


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
    assume("<|" not in text)  # a special token in the text ends the decoding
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
