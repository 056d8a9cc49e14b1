"""SAM3 through the official sam3 package (workers/perception/sam3_torch.py).

The real package is optional (the ``sam3-torch`` extra: PyTorch, CUDA): its
tests skip with the reason where it is absent. A stand-in for the package's
two entry points checks, in addition, how the backend drives the processor.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from workers.perception.errors import BackendUnavailableError, ModelFilesError, SegmenterError
from workers.perception.protocols import Segmenter
from workers.perception.sam3_torch import CHECKPOINT_FILE, Sam3TorchSegmenter

HAVE_SAM3 = importlib.util.find_spec("sam3") is not None
needs_sam3 = pytest.mark.skipif(
    not HAVE_SAM3, reason="the official sam3 package is not installed (extra sam3-torch)"
)


class FakeProcessor:
    """Sam3Processor's interface: masks as the official one returns them, (N, 1, H, W) bool."""

    def __init__(self, model: object, confidence_threshold: float = 0.5) -> None:
        self.model = model
        self.threshold = confidence_threshold
        self.calls: list[tuple[str, Any]] = []

    def set_image(self, image: npt.NDArray[np.uint8]) -> dict[str, Any]:
        self.calls.append(("set_image", image.shape))
        return {"hw": image.shape[:2]}

    def reset_all_prompts(self, state: dict[str, Any]) -> None:
        self.calls.append(("reset", None))
        state.pop("masks", None)

    def set_text_prompt(self, prompt: str, state: dict[str, Any]) -> dict[str, Any]:
        self.calls.append(("text", prompt))
        assert "masks" not in state, "the previous prompt was not reset"
        h, w = state["hw"]
        masks = np.zeros((2, 1, h, w), bool)
        scores = np.zeros(0, np.float32)
        if prompt == "grass":
            masks[0, 0, :, : w // 2] = True
            masks[1, 0, -2:, :] = True
            scores = np.array([0.9, 0.7], np.float32)
        else:
            masks = masks[:0]
        state.update(masks=masks, scores=scores)
        return state


def fake_importer(built: dict[str, Any]) -> Any:
    def build_sam3_image_model(
        checkpoint_path: str, load_from_HF: bool = True, bpe_path: str | None = None
    ) -> object:  # an older builder: no device argument
        built.update(checkpoint_path=checkpoint_path, load_from_HF=load_from_HF, bpe_path=bpe_path)
        return "model"

    # An older processor too: no device argument (passing one would raise).
    def processor(model: object, confidence_threshold: float = 0.5) -> FakeProcessor:
        built["threshold"] = confidence_threshold
        p = FakeProcessor(model, confidence_threshold)
        built["processor"] = p
        return p

    modules = {
        "sam3.model_builder": SimpleNamespace(build_sam3_image_model=build_sam3_image_model),
        "sam3.model.sam3_image_processor": SimpleNamespace(Sam3Processor=processor),
        "PIL.Image": SimpleNamespace(fromarray=lambda a: a),
    }
    return modules.__getitem__


async def test_processor_driven_per_frame_and_prompt(tmp_path: Path) -> None:
    (tmp_path / CHECKPOINT_FILE).write_bytes(b"weights")
    built: dict[str, Any] = {}
    seg = Sam3TorchSegmenter(tmp_path, device="cpu", importer=fake_importer(built))
    assert isinstance(seg, Segmenter)
    assert built["checkpoint_path"] == str(tmp_path / CHECKPOINT_FILE)
    assert built["load_from_HF"] is False  # never a download
    assert built["threshold"] == 0.5
    rgb = np.zeros((12, 20, 3), np.uint8)
    out = await seg.segment(rgb, ["grass", "snow"])
    calls = built["processor"].calls
    assert [c[0] for c in calls] == ["set_image", "reset", "text", "reset", "text"]
    want = np.zeros((12, 20), bool)
    want[:, :10] = True
    want[-2:, :] = True
    assert (out.masks[0] == want).all()
    assert out.confidences[0] == pytest.approx(0.9)
    assert not out.masks[1].any()
    assert out.confidences[1] == 0.0


def test_missing_package_is_a_clear_error(tmp_path: Path) -> None:
    def no_sam3(name: str) -> Any:
        raise ModuleNotFoundError(f"No module named {name.split('.', maxsplit=1)[0]!r}")

    with pytest.raises(BackendUnavailableError, match=r"travmap\[sam3-torch\]"):
        Sam3TorchSegmenter(tmp_path, importer=no_sam3)


@pytest.mark.skipif(HAVE_SAM3, reason="sam3 is installed here")
def test_default_import_without_sam3(tmp_path: Path) -> None:
    with pytest.raises(BackendUnavailableError, match="sam3"):
        Sam3TorchSegmenter(tmp_path, device="cpu")


def test_missing_checkpoint(tmp_path: Path) -> None:
    with pytest.raises(ModelFilesError, match=CHECKPOINT_FILE) as info:
        Sam3TorchSegmenter(tmp_path, device="cpu", importer=fake_importer({}))
    assert info.value.path == str(tmp_path / CHECKPOINT_FILE)


async def test_model_failure_becomes_segmenter_error(tmp_path: Path) -> None:
    (tmp_path / CHECKPOINT_FILE).write_bytes(b"weights")
    built: dict[str, Any] = {}
    seg = Sam3TorchSegmenter(tmp_path, device="cpu", importer=fake_importer(built))

    def boom(prompt: str, state: dict[str, Any]) -> dict[str, Any]:
        raise RuntimeError("CUDA out of memory")

    built["processor"].set_text_prompt = boom
    with pytest.raises(SegmenterError, match="out of memory"):
        await seg.segment(np.zeros((4, 4, 3), np.uint8), ["grass"])
    await seg.aclose()
    with pytest.raises(SegmenterError, match="closed"):
        await seg.segment(np.zeros((4, 4, 3), np.uint8), ["grass"])


@needs_sam3
def test_real_package_imports_and_rejects_a_missing_checkpoint(tmp_path: Path) -> None:
    importlib.import_module("sam3.model.sam3_image_processor")
    with pytest.raises(ModelFilesError, match="not found"):
        Sam3TorchSegmenter(tmp_path, device="cpu")


@needs_sam3
@pytest.mark.skipif(
    not os.environ.get("TRAVMAP_SAM3_CHECKPOINT_DIR"),
    reason="set TRAVMAP_SAM3_CHECKPOINT_DIR to a folder with Meta's sam3.pt (gated weights)",
)
async def test_real_model_segments_a_frame() -> None:
    seg = Sam3TorchSegmenter(os.environ["TRAVMAP_SAM3_CHECKPOINT_DIR"], device="cuda")
    rgb = np.zeros((480, 848, 3), np.uint8)
    rgb[240:, :] = (60, 140, 50)  # a green lower half
    out = await seg.segment(rgb, ["grass", "snow"])
    assert out.masks.shape == (2, 480, 848)
    assert 0.0 <= float(out.confidences.min()) <= float(out.confidences.max()) <= 1.0
