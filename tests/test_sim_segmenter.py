"""SimSegmenter (workers/sim/segmenter.py), SegmentationOutput and the segmenter double."""

from __future__ import annotations

import time

import numpy as np
import numpy.typing as npt
import pytest

from workers.perception import SegmentationOutput, Segmenter, SegmenterError
from workers.perception.fake import ScriptedSegmenter
from workers.sim.frames import NO_MATERIAL, FrameRegistry, MaterialTable
from workers.sim.segmenter import SimSegmenter, registry_label_source

H, W = 240, 320
TABLE = MaterialTable(
    names=("snow", "osb", "rubber", "concrete"),
    friction=(0.2, 0.5, 0.8, 0.75),
    aliases=(("white snow",), ("wood", "oriented strand board"), ("rubber mat",), ()),
)


def scene() -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.int16]]:
    """Concrete ground, a 100x100 OSB blob, a snow strip, sky on top."""
    labels = np.full((H, W), 3, np.int16)
    labels[:40] = NO_MATERIAL
    labels[100:200, 150:250] = 1
    labels[60:90, 20:300] = 0
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    return rgb, labels


def iou(a: npt.NDArray[np.bool_], b: npt.NDArray[np.bool_]) -> float:
    return float((a & b).sum() / (a | b).sum())


def fixed(labels: npt.NDArray[np.int16]) -> SimSegmenter:
    return SimSegmenter(lambda _s, _rgb: labels, TABLE, latency_s=0.0, seed=0)


async def test_masks_match_the_labels_up_to_boundary_noise() -> None:
    rgb, labels = scene()
    seg = SimSegmenter(lambda _s, _rgb: labels, TABLE, latency_s=0.0, boundary_px=2, seed=7)
    truth = labels == 1
    ious, exact = [], 0
    for _ in range(20):
        out = await seg.segment(rgb, ["osb"])
        ious.append(iou(out.masks[0], truth))
        exact += bool(np.array_equal(out.masks[0], truth))
        # Boundary noise only: nothing far from the blob, its core always kept.
        assert not out.masks[0][:95].any()
        assert out.masks[0][103:197, 153:247].all()
    assert min(ious) > 0.8
    assert exact < 20  # the boundary really moves
    assert max(ious) == pytest.approx(1.0)  # ... by 0 px at times


async def test_boundary_zero_gives_exact_masks_and_confidences() -> None:
    rgb, labels = scene()
    seg = SimSegmenter(
        lambda _s, _rgb: labels, TABLE, latency_s=0.0, boundary_px=0, base_confidence=0.9, seed=1
    )
    assert isinstance(seg, Segmenter)
    out = await seg.segment(rgb, ["osb", "snow", "concrete"])
    assert out.prompts == ("osb", "snow", "concrete")
    assert out.masks.shape == (3, H, W)
    assert out.masks.dtype == np.bool_
    for k, mid in enumerate((1, 0, 3)):
        np.testing.assert_array_equal(out.masks[k], labels == mid)
    assert out.confidences.dtype == np.float32
    assert np.all(np.abs(out.confidences - 0.9) <= 0.05 + 1e-6)


async def test_prompts_match_by_alias_and_shared_word() -> None:
    rgb, labels = scene()
    seg = SimSegmenter(lambda _s, _rgb: labels, TABLE, latency_s=0.0, boundary_px=0, seed=2)
    out = await seg.segment(rgb, ["brown wood", "White Snow", "grey concrete", "osb board"])
    np.testing.assert_array_equal(out.masks[0], labels == 1)
    np.testing.assert_array_equal(out.masks[1], labels == 0)
    np.testing.assert_array_equal(out.masks[2], labels == 3)
    np.testing.assert_array_equal(out.masks[3], labels == 1)
    assert np.all(out.confidences > 0.5)


async def test_unknown_or_absent_material_gives_empty_mask_and_zero_confidence() -> None:
    rgb, labels = scene()
    seg = fixed(labels)
    out = await seg.segment(rgb, ["lava", "black rubber mat", "white", "osb"])
    assert not out.masks[0].any()  # names no material
    assert not out.masks[1].any()  # a material, but not in this frame
    assert not out.masks[2].any()  # a colour alone names nothing
    assert out.masks[3].any()
    assert out.confidences[:3].tolist() == [0.0, 0.0, 0.0]
    assert out.confidences[3] > 0.0
    empty = await seg.segment(rgb, [])
    assert empty.masks.shape == (0, H, W)
    assert empty.confidences.shape == (0,)


async def test_latency_is_honoured() -> None:
    rgb, labels = scene()
    seg = SimSegmenter(lambda _s, _rgb: labels, TABLE, latency_s=(0.1, 0.12), seed=3)
    t0 = time.monotonic()
    out = await seg.segment(rgb, ["osb", "snow"])
    elapsed = time.monotonic() - t0
    assert 0.1 <= elapsed < 0.5
    assert out.latency_s >= 0.1
    assert seg.calls == 1


async def test_labels_come_from_the_registry_by_stamp_or_by_image() -> None:
    rgb, labels = scene()
    other = np.full((H, W), 2, np.int16)
    other_rgb = np.zeros((H, W, 3), np.uint8)
    reg = FrameRegistry()
    reg.register(10, rgb, labels)
    reg.register(20, other_rgb, other)
    seg = SimSegmenter(registry_label_source(reg), TABLE, latency_s=0.0, boundary_px=0)
    by_stamp = await seg.segment(other_rgb, ["rubber"], stamp_ns=10)
    assert not by_stamp.masks[0].any()  # frame 10 has no rubber: the stamp decides
    by_image = await seg.segment(other_rgb, ["rubber"], stamp_ns=999)
    assert by_image.masks[0].all()  # unknown stamp: the image match finds frame 20
    with pytest.raises(SegmenterError, match="stamped 5 ns"):
        await SimSegmenter(lambda _s, _rgb: None, TABLE, latency_s=0.0).segment(
            rgb, ["osb"], stamp_ns=5
        )


async def test_bad_input_and_closed() -> None:
    rgb, labels = scene()
    seg = fixed(labels)
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        await seg.segment(rgb[:, :, 0], ["osb"])
    with pytest.raises(TypeError, match="prompts must be strings"):
        await seg.segment(rgb, [1])  # type: ignore[list-item]
    with pytest.raises(SegmenterError, match="shape"):
        await fixed(labels[:10]).segment(rgb, ["osb"])
    with pytest.raises(ValueError, match="boundary_px"):
        SimSegmenter(lambda _s, _rgb: labels, TABLE, boundary_px=-1)
    with pytest.raises(ValueError, match="latency_s"):
        SimSegmenter(lambda _s, _rgb: labels, TABLE, latency_s=(0.2, 0.1))
    await seg.aclose()
    with pytest.raises(SegmenterError, match="closed"):
        await seg.segment(rgb, ["osb"])


def test_segmentation_output_validation() -> None:
    masks = np.zeros((2, 4, 5), np.bool_)
    conf = np.array([0.5, 0.0], np.float32)
    SegmentationOutput(prompts=("a", "b"), masks=masks, confidences=conf, latency_s=0.0)
    with pytest.raises(ValueError, match=r"masks must be \(3, H, W\) bool"):
        SegmentationOutput(prompts=("a", "b", "c"), masks=masks, confidences=conf, latency_s=0.0)
    with pytest.raises(ValueError, match="float32"):
        SegmentationOutput(
            prompts=("a", "b"), masks=masks, confidences=conf.astype(np.float64), latency_s=0.0
        )
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        SegmentationOutput(prompts=("a", "b"), masks=masks, confidences=conf + 0.8, latency_s=0.0)


async def test_scripted_segmenter_double() -> None:
    rgb, labels = scene()
    fake = ScriptedSegmenter(
        {"OSB": (labels == 1, 0.9), "ice": (np.zeros((H, W), np.bool_), 0.8)},
        errors=[SegmenterError("scripted"), None],
    )
    assert isinstance(fake, Segmenter)
    with pytest.raises(SegmenterError, match="scripted"):
        await fake.segment(rgb, ["osb"])
    out = await fake.segment(rgb, [" osb ", "ice", "lava"], stamp_ns=7)
    np.testing.assert_array_equal(out.masks[0], labels == 1)
    assert out.confidences.tolist() == pytest.approx([0.9, 0.0, 0.0])
    assert fake.calls[1].stamp_ns == 7
    with pytest.raises(SegmenterError, match="shape"):
        await fake.segment(rgb[:10], ["osb"])
