"""make_segmenter (workers/perception/backends.py): one factory, every backend."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from workers.perception.backends import BACKENDS, make_segmenter
from workers.perception.errors import BackendUnavailableError, ModelFilesError
from workers.perception.protocols import Segmenter
from workers.perception.sam3_onnx import Sam3OnnxSegmenter
from workers.perception.sam3_tiny import TinySam3, write_tiny_sam3
from workers.sim.frames import MaterialTable
from workers.sim.segmenter import SimSegmenter


def test_backend_names() -> None:
    assert BACKENDS == ("sam3-onnx", "sam3-torch", "sim")


async def test_sam3_onnx(tmp_path: Path) -> None:
    logits = np.full((524, 2), -5.0, np.float32)
    logits[515, 0] = 4.0  # "grass"
    masks = np.full((524, 2, 8, 8), 2.0, np.float32)
    d = write_tiny_sam3(
        tmp_path, TinySam3(logits=logits, masks=masks, presence=np.full(524, 5.0, np.float32))
    )
    seg = make_segmenter("sam3-onnx", model_dir=d, device="cpu", score_threshold=0.5)
    assert isinstance(seg, Sam3OnnxSegmenter)
    assert isinstance(seg, Segmenter)
    out = await seg.segment(np.zeros((10, 16, 3), np.uint8), ["grass", "snow"])
    assert out.masks[0].all()
    assert not out.masks[1].any()
    await seg.aclose()


def test_sam3_onnx_needs_a_folder(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="model_dir"):
        make_segmenter("sam3-onnx")
    with pytest.raises(ModelFilesError, match="not found"):
        make_segmenter("sam3-onnx", model_dir=tmp_path / "absent")


async def test_sim() -> None:
    table = MaterialTable(names=("snow", "concrete"), friction=(0.2, 0.75), aliases=((), ()))
    labels = np.zeros((6, 8), np.int16)
    labels[:, 4:] = 1
    seg = make_segmenter(
        "sim",
        label_source=lambda _stamp, _rgb: labels,
        table=table,
        sim_options={"latency_s": 0.0, "boundary_px": 0, "seed": 1},
    )
    assert isinstance(seg, SimSegmenter)
    out = await seg.segment(np.zeros((6, 8, 3), np.uint8), ["concrete", "snow"])
    assert (out.masks[0] == (labels == 1)).all()
    assert (out.masks[1] == (labels == 0)).all()


def test_sim_needs_its_sources() -> None:
    with pytest.raises(ValueError, match="label_source"):
        make_segmenter("sim")


@pytest.mark.skipif(importlib.util.find_spec("sam3") is not None, reason="sam3 is installed")
def test_sam3_torch_without_the_package(tmp_path: Path) -> None:
    with pytest.raises(BackendUnavailableError, match="sam3-torch"):
        make_segmenter("sam3-torch", model_dir=tmp_path)


def test_unknown_backend() -> None:
    with pytest.raises(ValueError, match="sam3-onnx, sam3-torch, sim"):
        make_segmenter("sam2")  # type: ignore[arg-type]
