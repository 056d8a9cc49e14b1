"""``travmap worker segment --vocab PATH``: the CLIP vocabulary the SAM3 backends tokenize with.

Through the service's factory (the one the worker calls) on a tiny ONNX model
folder that holds no vocabulary, and through the real command, whose missing
``--vocab`` file must be named in its error rather than quietly replaced by
another copy.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from service.perception.backends import make_segmenter
from tests.conftest import free_tcp_port
from workers.perception.clip_tokenizer import MERGES_FILE
from workers.perception.errors import ModelFilesError
from workers.perception.sam3_onnx import Sam3OnnxSegmenter
from workers.perception.sam3_tiny import TINY_MERGES, TinySam3, write_merges, write_tiny_sam3

ROWS = 524  # the tiny vocabulary's size: the decoder's row is the prompt's first token


def tiny_model(folder: Path) -> Path:
    logits = np.full((ROWS, 2), -5.0, np.float32)
    logits[515, 0] = 4.0  # "grass" in the tiny vocabulary (CLIP's real one gives 5922)
    masks = np.full((ROWS, 2, 8, 8), 2.0, np.float32)
    spec = TinySam3(logits=logits, masks=masks, presence=np.full(ROWS, 5.0, np.float32))
    return write_tiny_sam3(folder, spec, merges=None)  # no vocabulary in the model folder


async def test_vocab_names_the_tokenizer(tmp_path: Path) -> None:
    model = tiny_model(tmp_path / "model")
    (tmp_path / "elsewhere").mkdir()
    vocab = write_merges(tmp_path / "elsewhere" / MERGES_FILE, TINY_MERGES)
    seg = make_segmenter("sam3-onnx", model=str(model), vocab=str(vocab))
    assert isinstance(seg, Sam3OnnxSegmenter)
    assert seg.tokenizer.source == str(vocab)
    out = await seg.segment(np.zeros((10, 16, 3), np.uint8), ["grass"])
    assert out.masks[0].all()  # the tiny vocabulary's id 515 reached the decoder
    await seg.aclose()


def test_missing_vocab_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(ModelFilesError, match="configured path"):
        make_segmenter("sam3-onnx", model=str(tiny_model(tmp_path)), vocab=str(tmp_path / "no"))


def test_worker_command_names_the_missing_vocab(tmp_path: Path) -> None:
    model = tiny_model(tmp_path / "model")
    missing = tmp_path / "absent.txt.gz"
    cmd = [
        sys.executable, "-m", "service", "worker", "segment", "--backend", "sam3-onnx",
        "--model", str(model), "--vocab", str(missing),
        "--zenoh-listen", f"tcp/127.0.0.1:{free_tcp_port()}",
    ]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=env, check=False)
    assert done.returncode == 2, done.stderr
    assert str(missing) in done.stderr
    assert "configured path" in done.stderr


def test_help_says_where_the_vocabulary_comes_from(capsys: pytest.CaptureFixture[str]) -> None:
    from service.cli import build_parser

    parser = build_parser("service.cli.worker")
    args = parser.parse_args(
        ["worker", "segment", "--backend", "sam3-onnx", "--model", "m", "--vocab", "v.txt.gz"]
    )
    assert args.vocab == "v.txt.gz"
    with pytest.raises(SystemExit):
        parser.parse_args(["worker", "segment", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--vocab PATH" in text
    assert "travmap's own copy" in text
