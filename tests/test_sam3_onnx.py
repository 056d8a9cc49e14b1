"""SAM3 on onnxruntime (workers/perception/sam3_onnx.py), through real tiny graphs.

The graphs (workers/perception/sam3_tiny.py) carry samexporter 0.5.0's
names, dtypes and ranks at a 28x28 image and 4 queries of 16x16 masks, and
answer from tables chosen here, indexed by the prompt's first token:
"grass" (id 515), "snow" (518), "rock" (521), "mud" (byte symbol 'm', 76).
No weights, no network.
"""

from __future__ import annotations

import asyncio
import math
import shutil
from pathlib import Path

import numpy as np
import numpy.typing as npt
import onnxruntime as ort
import pytest

from workers.perception import clip_tokenizer as ct
from workers.perception.errors import (
    BackendUnavailableError,
    ModelFilesError,
    PerceptionError,
    SegmenterError,
)
from workers.perception.protocols import Segmenter
from workers.perception.sam3_onnx import (
    DECODER_FILE,
    IMAGE_ENCODER_FILE,
    LANGUAGE_ENCODER_FILE,
    Sam3OnnxSegmenter,
    bilinear_resize_reference,
    decoder_format,
    parse_device,
    preprocess_image,
    preprocess_image_reference,
    raw_to_material,
    raw_to_material_reference,
    thresholded_to_material,
)
from workers.perception.sam3_tiny import TinySam3, write_tiny_sam3

ROWS, Q, M = 524, 4, 16  # rows = the tiny vocabulary's size: row = token id
GRASS, SNOW, ROCK, MUD = 515, 518, 521, ord("m") - ord("!")
HI, LO = 2.9, -1.3  # mask logits in / out (no bilinear sample lands on 0 at the sizes here)


def sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def tables() -> tuple[
    npt.NDArray[np.float32],
    npt.NDArray[np.float32],
    npt.NDArray[np.float32],
    npt.NDArray[np.float32],
]:
    logits = np.full((ROWS, Q), -6.0, np.float32)
    masks = np.full((ROWS, Q, M, M), LO, np.float32)
    presence = np.full(ROWS, 5.0, np.float32)
    gain = np.zeros(ROWS, np.float32)
    # grass: q0 left half, q1 bottom quarter, q2 below threshold (all in), q3 kept but empty.
    logits[GRASS] = (3.0, 2.0, -1.0, 2.5)
    masks[GRASS, 0, :, : M // 2] = HI
    masks[GRASS, 1, 3 * M // 4 :, :] = HI
    masks[GRASS, 2] = HI
    presence[GRASS] = 4.0
    # snow: confident queries, but the presence head says "not in the image".
    logits[SNOW] = 3.0
    masks[SNOW] = HI
    presence[SNOW] = -3.0
    # rock: one query just above 0.5 (0.525 * 0.993 = 0.522), a centre block.
    logits[ROCK, 0] = 0.1
    masks[ROCK, 0, 6:10, 6:10] = HI
    # mud: one query whose mask is the image's brightness (through the encoder).
    logits[MUD, 0] = 3.0
    masks[MUD, 0] = 0.0
    gain[MUD] = 10.0
    return logits, masks, presence, gain


def spec(**kw: object) -> TinySam3:
    logits, masks, presence, gain = tables()
    return TinySam3(logits=logits, masks=masks, presence=presence, image_gain=gain, **kw)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_sam3(tmp_path_factory.mktemp("sam3"), spec())


@pytest.fixture(scope="module")
def seg(model_dir: Path) -> Sam3OnnxSegmenter:
    return Sam3OnnxSegmenter(model_dir)


def frame(h: int = 30, w: int = 50, value: int | None = None) -> npt.NDArray[np.uint8]:
    if value is not None:
        return np.full((h, w, 3), value, np.uint8)
    return np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)


def expected(row: int, hw: tuple[int, int], threshold: float = 0.5) -> tuple[np.ndarray, float]:
    logits, masks, presence, _ = tables()
    return raw_to_material_reference(
        logits[row][None, :, None], masks[row][None], presence[row], hw, score_threshold=threshold
    )


# --- the backend through onnxruntime ---------------------------------------------------


async def test_masks_scores_and_union_per_material(seg: Sam3OnnxSegmenter) -> None:
    assert isinstance(seg, Segmenter)
    assert seg.decoder_format == "raw"
    assert seg.image_size == (28, 28)
    out = await seg.segment(frame(), ["grass", "snow", "rock"], stamp_ns=7)
    assert out.prompts == ("grass", "snow", "rock")
    assert out.masks.shape == (3, 30, 50)
    grass = out.masks[0]
    # The union of q0 (left half) and q1 (bottom quarter); q2 is under the
    # threshold (it would fill everything), q3 is kept but empty.
    assert grass[:, :24].all()
    assert not grass[:20, 27:].any()
    assert grass[24:, :].all()
    assert not grass.all()
    want, conf = expected(GRASS, (30, 50))
    assert (grass == want).all()
    assert out.confidences[0] == pytest.approx(sigmoid(3.0) * sigmoid(4.0), rel=1e-6)
    assert conf == pytest.approx(float(out.confidences[0]), rel=1e-6)
    # snow: gated out by the presence head
    assert not out.masks[1].any()
    assert out.confidences[1] == 0.0
    # rock: a centre block, kept just above 0.5
    assert out.confidences[2] == pytest.approx(sigmoid(0.1) * sigmoid(5.0), rel=1e-6)
    assert out.masks[2, 15, 25]
    assert not out.masks[2, :5].any()
    assert (out.masks[2] == expected(ROCK, (30, 50))[0]).all()
    assert out.confidences.dtype == np.float32


async def test_score_threshold_is_configurable(model_dir: Path) -> None:
    strict = Sam3OnnxSegmenter(model_dir, score_threshold=0.6)
    out = await strict.segment(frame(), ["rock", "grass"])
    assert not out.masks[0].any()
    assert out.confidences[0] == 0.0
    assert out.masks[1].any()


def test_presence_gates_scores() -> None:
    logits, masks, presence, _ = tables()
    gated = raw_to_material(logits[SNOW][None, :, None], masks[SNOW][None], presence[SNOW], (9, 9))
    ungated = raw_to_material(logits[SNOW][None, :, None], masks[SNOW][None], None, (9, 9))
    assert not gated[0].any()
    assert gated[1] == 0.0
    assert ungated[0].all()
    assert ungated[1] == pytest.approx(sigmoid(3.0), rel=1e-6)


@pytest.mark.parametrize("hw", [(480, 848), (7, 5), (1, 1), (100, 30)])
async def test_masks_resized_to_the_frame(seg: Sam3OnnxSegmenter, hw: tuple[int, int]) -> None:
    out = await seg.segment(frame(*hw), ["grass", "rock"])
    assert out.masks.shape == (2, *hw)
    assert (out.masks[0] == expected(GRASS, hw)[0]).all()
    assert (out.masks[1] == expected(ROCK, hw)[0]).all()
    if hw == (480, 848):
        left = out.masks[0][:300].mean(axis=0)  # above q1's bottom quarter
        # q0's edge: between mask columns 7 and 8 (centres at x = 397.5 and
        # 450.5), where the bilinear mix of 2.9 and -1.3 crosses 0 (x ~ 434).
        assert left[:430].all()
        assert not left[438:].any()


async def test_the_image_reaches_the_decoder(seg: Sam3OnnxSegmenter) -> None:
    bright = await seg.segment(frame(value=250), ["mud"])
    dark = await seg.segment(frame(value=5), ["mud"])
    assert bright.masks.all()
    assert not dark.masks.any()
    # Kept in both: the query's score does not depend on the image.
    assert bright.confidences[0] == dark.confidences[0] > 0.5


async def test_language_encoder_runs_once_per_prompt(model_dir: Path) -> None:
    seg = Sam3OnnxSegmenter(model_dir, text_cache_size=2)
    await seg.segment(frame(), ["grass", "snow"])
    assert seg.last_timings is not None
    assert seg.last_timings.prompts_encoded == 2
    await seg.segment(frame(), ["snow", "  GRASS "])  # same tokens: cached
    assert seg.last_timings.prompts_encoded == 0
    assert seg.text_cache_hits == 2
    await seg.segment(frame(), ["rock"])  # evicts the least recent: snow
    await seg.segment(frame(), ["grass"])
    assert seg.last_timings.prompts_encoded == 0
    await seg.segment(frame(), ["snow"])
    assert seg.last_timings.prompts_encoded == 1
    assert seg.calls == 5


async def test_repeated_prompt_decoded_once_answered_twice(seg: Sam3OnnxSegmenter) -> None:
    out = await seg.segment(frame(), ["grass", "rock", "grass"])
    assert (out.masks[0] == out.masks[2]).all()
    assert out.confidences[0] == out.confidences[2]


async def test_no_prompts_and_blank_prompts(seg: Sam3OnnxSegmenter) -> None:
    out = await seg.segment(frame(), [])
    assert out.masks.shape == (0, 30, 50)
    blank = await seg.segment(frame(), ["", "  ", "grass"])
    assert not blank.masks[:2].any()
    assert blank.confidences[:2].tolist() == [0.0, 0.0]
    assert blank.masks[2].any()


async def test_concurrent_calls_agree_with_sequential(seg: Sam3OnnxSegmenter) -> None:
    frames = [frame(value=v) for v in (5, 250, 128)] + [frame()]
    prompts = [["mud", "grass"], ["mud", "rock"], ["grass"], ["snow", "mud", "rock"]]
    together = await asyncio.gather(
        *(seg.segment(f, p) for f, p in zip(frames, prompts, strict=True))
    )
    for f, p, got in zip(frames, prompts, together, strict=True):
        alone = await seg.segment(f, p)
        assert (got.masks == alone.masks).all()
        assert (got.confidences == alone.confidences).all()


async def test_timings_split_model_from_processing(seg: Sam3OnnxSegmenter) -> None:
    await seg.segment(frame(480, 848), ["grass", "rock", "snow"])
    t = seg.last_timings
    assert t is not None
    assert t.preprocess_s > 0
    assert t.postprocess_s > 0
    assert t.image_encoder_s > 0
    assert t.decoder_s > 0
    assert t.model_s == pytest.approx(t.image_encoder_s + t.language_encoder_s + t.decoder_s)


@pytest.mark.parametrize(
    ("variant", "size"),
    [
        ({"image_size": None}, (1008, 1008)),  # symbolic dims: SAM3's default
        ({"batched_image": True}, (28, 28)),
        ({"image_dtype": "float32"}, (28, 28)),  # normalisation outside the graph
        ({"image_size": 40}, (40, 40)),
    ],
)
async def test_image_input_read_from_the_graph(
    tmp_path: Path, variant: dict[str, object], size: tuple[int, int]
) -> None:
    seg = Sam3OnnxSegmenter(write_tiny_sam3(tmp_path, spec(**variant)))
    assert seg.image_size == size
    bright = await seg.segment(frame(value=250), ["mud", "grass"])
    dark = await seg.segment(frame(value=5), ["mud"])
    assert bright.masks[0].all()
    assert not dark.masks[0].any()
    assert (bright.masks[1] == expected(GRASS, (30, 50))[0]).all()


async def test_feeds_only_the_inputs_the_decoder_lists(
    tmp_path: Path, seg: Sam3OnnxSegmenter
) -> None:
    dropped = (
        "vision_pos_enc_0",
        "vision_pos_enc_1",
        "vision_pos_enc_2",
        "language_embeds",
        "language_mask",
        "original_height",
        "original_width",
        "box_coords",
        "box_labels",
    )
    slim = Sam3OnnxSegmenter(write_tiny_sam3(tmp_path, spec(drop_inputs=dropped)))
    names = {i.name for i in slim._decoder.get_inputs()}
    assert names.isdisjoint(dropped)
    a = await slim.segment(frame(), ["grass", "snow", "rock"])
    b = await seg.segment(frame(), ["grass", "snow", "rock"])
    assert (a.masks == b.masks).all()
    assert (a.confidences == b.confidences).all()


async def test_geometric_prompt_slots_follow_the_graph(tmp_path: Path) -> None:
    # A decoder traced with 3 box slots; all are fed padded (text only), else
    # the tiny decoder's presence collapses and nothing would be found.
    seg = Sam3OnnxSegmenter(write_tiny_sam3(tmp_path, spec(box_slots=3)))
    out = await seg.segment(frame(), ["grass"])
    assert out.masks[0].any()


async def test_export_without_a_presence_head(tmp_path: Path) -> None:
    seg = Sam3OnnxSegmenter(write_tiny_sam3(tmp_path, spec(drop_outputs=("presence_logit_dec",))))
    out = await seg.segment(frame(), ["snow", "grass"])
    # Nothing gates snow now: its queries alone decide (sigmoid(3) = 0.95).
    assert out.masks[0].all()
    assert out.confidences[0] == pytest.approx(sigmoid(3.0), rel=1e-6)
    assert out.confidences[1] == pytest.approx(sigmoid(3.0), rel=1e-6)


def test_decoder_with_unknown_outputs_is_rejected(tmp_path: Path) -> None:
    d = write_tiny_sam3(tmp_path, spec(drop_outputs=("pred_masks",)))
    with pytest.raises(ModelFilesError, match="neither") as info:
        Sam3OnnxSegmenter(d)
    assert info.value.path == str(d / DECODER_FILE)


def test_unknown_decoder_input_is_rejected(tmp_path: Path) -> None:
    d = write_tiny_sam3(tmp_path, spec(extra_inputs=("point_coords",)))
    with pytest.raises(ModelFilesError, match="point_coords") as info:
        Sam3OnnxSegmenter(d)
    assert info.value.path.endswith(DECODER_FILE)


# --- the older thresholded format ----------------------------------------------------


async def test_older_thresholded_export(tmp_path: Path) -> None:
    seg = Sam3OnnxSegmenter(write_tiny_sam3(tmp_path, spec(decoder_format="thresholded")))
    assert seg.decoder_format == "thresholded"
    # 32x48 is 2x3 times the 16x16 masks: nearest resizing gives exact blocks.
    out = await seg.segment(frame(32, 48), ["grass", "snow", "rock"])
    grass = out.masks[0]
    want = np.zeros((32, 48), bool)
    want[:, :24] = True  # q0
    want[24:, :] = True  # q1
    assert (grass == want).all()
    assert out.confidences[0] == pytest.approx(sigmoid(3.0) * sigmoid(4.0), rel=1e-6)
    assert not out.masks[1].any()
    assert out.confidences[1] == 0.0
    rock = np.zeros((32, 48), bool)
    rock[12:20, 18:30] = True
    assert (out.masks[2] == rock).all()


def test_thresholded_masks_of_any_type_and_size() -> None:
    scores = np.array([0.9, 0.7, 0.3], np.float32)
    m = np.zeros((3, 1, 4, 4), np.float32)
    m[0, 0, :2] = 0.8  # probabilities: top half
    m[1, 0, :, 3] = 0.6  # right column
    m[2] = 1.0  # dropped: score 0.3
    union, conf = thresholded_to_material(scores, m, (8, 8))
    # Probabilities resized bilinearly, then thresholded: output row 3 samples source row
    # 1.25 (0.75 * 0.8 = 0.6, in), column 6 samples 2.75 (0.75 * 0.6 = 0.45, out).
    want = np.zeros((8, 8), bool)
    want[:4] = True
    want[:, 7:] = True
    assert (union == want).all()
    assert conf == pytest.approx(0.9)
    ints, _ = thresholded_to_material(scores[:1], (m[:1, 0] > 0.5).astype(np.uint8), (4, 4))
    assert ints[:2].all()
    assert not ints[2:].any()
    none, conf0 = thresholded_to_material(np.zeros(0), np.zeros((0, 4, 4), bool), (4, 4))
    assert not none.any()
    assert conf0 == 0.0
    with pytest.raises(ValueError, match="does not match"):
        thresholded_to_material(scores, m[:2], (4, 4))


def probability_decoder(folder: Path, masks: npt.NDArray[np.float32]) -> Path:
    """The tiny thresholded-format folder with its decoder's ``masks`` output changed to
    wkentaro/sam3-onnx's: float probabilities ``[Q, 1, m, m]`` at the mask grid (the sigmoid
    of the row's mask logits), not resized to ``original_height x original_width``."""
    import onnx
    from onnx import TensorProto, helper

    logits, _, presence, gain = tables()
    d = write_tiny_sam3(
        folder,
        TinySam3(
            logits=logits,
            masks=masks,
            presence=presence,
            image_gain=gain,
            decoder_format="thresholded",
        ),
    )
    model = onnx.load(str(d / DECODER_FILE))
    graph = model.graph
    kept = [n for n in graph.node if n.op_type not in ("Resize", "Greater", "Concat")]
    kept = [n for n in kept if not set(n.output) & {"oh", "ow"}]
    del graph.node[:]
    graph.node.extend([*kept, helper.make_node("Sigmoid", ["m4"], ["masks"])])
    q, m = masks.shape[1], masks.shape[2]
    outputs = [o for o in graph.output if o.name != "masks"]
    outputs.append(helper.make_tensor_value_info("masks", TensorProto.FLOAT, [q, 1, m, m]))
    del graph.output[:]
    graph.output.extend(outputs)
    onnx.checker.check_model(model)
    onnx.save(model, str(d / DECODER_FILE))
    return d


async def test_probability_masks_resized_before_the_threshold(tmp_path: Path) -> None:
    # A disc of logits (SAM3's masks are smooth) on the 16x16 grid, for "grass" (q0 only).
    logits = np.full((ROWS, Q, M, M), LO, np.float32)
    yy, xx = np.mgrid[0:M, 0:M]
    logits[GRASS, 0] = 1.5 * (5.3 - np.hypot(yy - 7.2, xx - 8.1))
    d = probability_decoder(tmp_path, logits)
    seg = Sam3OnnxSegmenter(d)
    assert seg.decoder_format == "thresholded"
    hw = (61, 83)  # 3.8 and 5.2 frame pixels per mask cell, as a 288 grid on 1080p
    out = await seg.segment(frame(*hw), ["grass"])
    got = out.masks[0]
    prob = 1.0 / (1.0 + np.exp(-logits[GRASS, 0].astype(np.float64)))
    # What the export's probabilities give: bilinear (half-pixel centres) first, then > 0.5.
    want = bilinear_resize_reference(prob, hw) > 0.5
    assert (got == want).all()
    # Not what thresholding on the grid and nearest upscaling gives (the blocky masks).
    blocky = thresholded_to_material(np.ones(1), prob[None] > 0.5, hw)[0]
    assert (blocky != got).sum() > 100
    # And within a few edge pixels of SAM3 itself, which resizes the logits
    # (sam3_image_processor.py _forward_grounding: interpolate, then sigmoid > 0.5).
    sam3 = bilinear_resize_reference(logits[GRASS, 0].astype(np.float64), hw) > 0.0
    iou = (sam3 & got).sum() / (sam3 | got).sum()
    assert iou > 0.99
    assert ((blocky & sam3).sum() / (blocky | sam3).sum()) < iou


def test_decoder_format_by_output_names() -> None:
    raw = ["pred_boxes", "pred_logits", "pred_masks", "presence_logit_dec"]
    assert decoder_format(raw) == "raw"
    assert decoder_format(["boxes", "scores", "masks"]) == "thresholded"
    with pytest.raises(ModelFilesError, match="neither"):
        decoder_format(["logits", "masks"])


# --- missing or broken model folders ---------------------------------------------------


def test_missing_folder(tmp_path: Path) -> None:
    with pytest.raises(ModelFilesError, match="not found") as info:
        Sam3OnnxSegmenter(tmp_path / "nowhere")
    assert info.value.path == str(tmp_path / "nowhere")
    assert isinstance(info.value, PerceptionError)


@pytest.mark.parametrize("gone", [IMAGE_ENCODER_FILE, LANGUAGE_ENCODER_FILE, DECODER_FILE])
def test_incomplete_folder_names_the_missing_file(
    tmp_path: Path, model_dir: Path, gone: str
) -> None:
    d = tmp_path / "partial"
    shutil.copytree(model_dir, d)
    (d / gone).unlink()
    with pytest.raises(ModelFilesError, match=gone) as info:
        Sam3OnnxSegmenter(d)
    assert info.value.path == str(d / gone)
    assert "incomplete" in str(info.value)


def test_unloadable_model_names_the_file(tmp_path: Path, model_dir: Path) -> None:
    d = tmp_path / "broken"
    shutil.copytree(model_dir, d)
    (d / DECODER_FILE).write_bytes(b"not an onnx graph")
    with pytest.raises(ModelFilesError, match=r"cannot load .*sam3_decoder\.onnx") as info:
        Sam3OnnxSegmenter(d)
    assert info.value.path == str(d / DECODER_FILE)
    assert "sam3_decoder.onnx.data" in str(info.value)  # the hint about external weights


def test_missing_vocabulary(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(ct, "_PACKAGE_COPIES", ())  # an installed sam3/open_clip would serve
    d = write_tiny_sam3(tmp_path, spec(), merges=None)
    with pytest.raises(ModelFilesError, match="bpe_simple_vocab_16e6"):
        Sam3OnnxSegmenter(d)
    with pytest.raises(ModelFilesError, match="configured path") as info:
        Sam3OnnxSegmenter(d, vocab_path=tmp_path / "absent.txt.gz")
    assert info.value.path == str(tmp_path / "absent.txt.gz")


@pytest.mark.skipif(
    "CUDAExecutionProvider" in ort.get_available_providers(),
    reason="this onnxruntime has CUDA; the error path needs a CPU-only build",
)
def test_cuda_without_the_cuda_provider(model_dir: Path) -> None:
    with pytest.raises(BackendUnavailableError, match="onnxruntime-gpu"):
        Sam3OnnxSegmenter(model_dir, device="cuda")


def test_device_strings() -> None:
    assert parse_device("cpu") == ("cpu", 0)
    assert parse_device("CUDA") == ("cuda", 0)
    assert parse_device("cuda:1") == ("cuda", 1)
    for bad in ("gpu", "cuda:x", ""):
        with pytest.raises(ValueError, match="device"):
            parse_device(bad)


def test_bad_settings(model_dir: Path) -> None:
    with pytest.raises(ValueError, match="score_threshold"):
        Sam3OnnxSegmenter(model_dir, score_threshold=1.0)
    with pytest.raises(ValueError, match="text_cache_size"):
        Sam3OnnxSegmenter(model_dir, text_cache_size=0)


async def test_runtime_failure_becomes_segmenter_error(tmp_path: Path, model_dir: Path) -> None:
    # The decoder of a graph set with wider text features: its input shape
    # no longer matches the language encoder's output.
    other = write_tiny_sam3(tmp_path / "wide", spec(features=(6, 8)))
    d = tmp_path / "mixed"
    shutil.copytree(model_dir, d)
    shutil.copy(other / DECODER_FILE, d / DECODER_FILE)
    seg = Sam3OnnxSegmenter(d)
    with pytest.raises(SegmenterError, match=r"sam3_decoder\.onnx failed"):
        await seg.segment(frame(), ["grass"])


async def test_bad_input_and_closed(model_dir: Path) -> None:
    seg = Sam3OnnxSegmenter(model_dir)
    with pytest.raises(ValueError, match="RGB"):
        await seg.segment(np.zeros((4, 4), np.uint8), ["grass"])
    with pytest.raises(TypeError, match="strings"):
        await seg.segment(frame(), ["grass", 3])  # type: ignore[list-item]
    await seg.aclose()
    with pytest.raises(SegmenterError, match="closed"):
        await seg.segment(frame(), ["grass"])


# --- pre- and post-processing against the slow references --------------------------------


@pytest.mark.parametrize("hw", [(480, 848), (31, 17), (1008, 1008)])
def test_preprocess_matches_the_reference(hw: tuple[int, int]) -> None:
    rgb = np.random.default_rng(1).integers(0, 256, (*hw, 3), dtype=np.uint8)
    fast = preprocess_image(rgb, (56, 64))
    slow = preprocess_image_reference(rgb, (56, 64))
    assert fast.shape == (3, 56, 64)
    assert fast.dtype == np.uint8
    assert np.abs(fast.astype(int) - slow.astype(int)).max() <= 1  # OpenCV's fixed point


def test_preprocess_keeps_rgb_order() -> None:
    rgb = np.zeros((10, 12, 3), np.uint8)
    rgb[..., 0] = 200  # red
    chw = preprocess_image(rgb, (8, 8))
    assert (chw[0] == 200).all()
    assert not chw[1:].any()


@pytest.mark.parametrize("seed", range(5))
def test_postprocess_matches_the_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    q = 20
    logits = rng.normal(0.0, 2.0, (1, q, 1)).astype(np.float32)
    # Smooth mask logits (upsampled noise) keep bilinear samples away from 0.
    coarse = rng.normal(0.0, 3.0, (q, 6, 6))
    masks = np.stack([np.kron(c, np.ones((6, 6))) for c in coarse])[None].astype(np.float32)
    presence = np.array([[rng.normal(1.0, 1.0)]], np.float32)
    hw = (int(rng.integers(20, 90)), int(rng.integers(20, 90)))
    fast, cf = raw_to_material(logits, masks, presence, hw)
    slow, cs = raw_to_material_reference(logits, masks, presence, hw)
    assert cf == pytest.approx(cs, rel=1e-6)
    assert (fast != slow).mean() < 1e-3  # float32 vs float64 on the rare near-zero sample
