"""FrameRegistry, MaterialTable and material_fractions (workers/sim/frames.py)."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from workers.sim.frames import (
    NO_MATERIAL,
    FrameRegistry,
    MaterialTable,
    material_fractions,
    name_words,
)

H, W = 120, 212


def arena_table() -> MaterialTable:
    return MaterialTable(
        names=("snow", "osb", "rubber", "concrete"),
        friction=(0.2, 0.5, 0.8, 0.75),
        aliases=(
            ("white snow", "packed snow"),
            ("wood", "oriented strand board", "plywood"),
            ("rubber mat",),
            ("cement",),
        ),
    )


def textured_frame(seed: int) -> npt.NDArray[np.uint8]:
    """A smooth random image (like a render: large structures, not pixel noise)."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, size=(6, 10, 3), dtype=np.uint8)
    return np.asarray(cv2.resize(coarse, (W, H), interpolation=cv2.INTER_LINEAR), np.uint8)


def jpeg_round_trip(rgb: npt.NDArray[np.uint8], quality: int) -> npt.NDArray[np.uint8]:
    ok, buf = cv2.imencode(".jpg", rgb[:, :, ::-1], [int(cv2.IMWRITE_JPEG_QUALITY), quality])
    assert ok
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    assert bgr is not None
    return np.ascontiguousarray(bgr[:, :, ::-1])


def labels_of(seed: int) -> npt.NDArray[np.int16]:
    return np.full((H, W), seed % 4, dtype=np.int16)


# -- MaterialTable -------------------------------------------------------------


def test_table_lookup_by_name_alias_and_shared_word() -> None:
    t = arena_table()
    assert t.lookup("snow") == 0
    assert t.lookup("White Snow") == 0
    assert t.lookup("light brown wood") == 1  # Table II's names all find the OSB
    assert t.lookup("beige ply wood") == 1
    assert t.lookup("OSB board") == 1
    assert t.lookup("black rubber") == 2
    assert t.lookup("grey cement") == 3


def test_table_lookup_ignores_colours_and_unknown_words() -> None:
    t = arena_table()
    assert t.lookup("white") is None  # a colour alone names nothing
    assert t.lookup("blue sky") is None
    assert t.lookup("") is None
    assert name_words("Light-Brown WOOD floor") == frozenset({"wood"})


def test_table_prefers_the_material_sharing_most_words() -> None:
    t = MaterialTable(
        names=("wet concrete", "dry rough concrete"), friction=(0.6, 0.75), aliases=()
    )
    assert t.lookup("rough dry concrete") == 1
    assert t.lookup("wet concrete") == 0
    assert t.lookup("concrete") == 0  # a tie goes to the lower id


def test_table_validation_names_the_problem() -> None:
    with pytest.raises(ValueError, match="2 friction values"):
        MaterialTable(names=("a1", "b1", "c1"), friction=(0.1, 0.2))
    with pytest.raises(ValueError, match="alias tuples"):
        MaterialTable(names=("a1",), friction=(0.1,), aliases=((), ()))
    with pytest.raises(ValueError, match="friction of material 0"):
        MaterialTable(names=("ice",), friction=(-0.1,))
    with pytest.raises(ValueError, match="no identifying word"):
        MaterialTable(names=("white",), friction=(0.3,))
    assert MaterialTable(names=("ice",), friction=(0.1,)).names_for(0) == ("ice",)


# -- material_fractions -----------------------------------------------------------


def test_material_fractions_counts_whole_image_and_ignores_no_material() -> None:
    labels = np.full((10, 10), NO_MATERIAL, dtype=np.int16)
    labels[:5] = 2  # 50 %
    labels[5:8] = 0  # 30 %
    labels[8, :5] = 1  # 5 %
    fr = material_fractions(labels)
    assert fr == pytest.approx({2: 0.5, 0: 0.3, 1: 0.05})
    assert list(fr) == [2, 0, 1]  # largest first
    assert material_fractions(labels, ignore=(NO_MATERIAL, 2)) == pytest.approx({0: 0.3, 1: 0.05})
    with pytest.raises(ValueError, match="integer"):
        material_fractions(labels.astype(np.float32))


# -- FrameRegistry ------------------------------------------------------------------


def test_exact_lookup_and_copies() -> None:
    reg = FrameRegistry(maxlen=8)
    rgb = textured_frame(1)
    labels = labels_of(1).astype(np.int32)
    reg.register(1_000, rgb, labels)
    got = reg.labels_for(1_000)
    assert got is not None
    assert got.dtype == np.int16
    np.testing.assert_array_equal(got, labels)
    labels[:] = 3  # the renderer reusing its buffer must not change what was stored
    assert int(got[0, 0]) == 1
    assert not got.flags.writeable
    assert reg.labels_for(999) is None
    assert reg.latest() is not None
    assert reg.latest()[0] == 1_000  # type: ignore[index]


@pytest.mark.parametrize("quality", [50, 75, 95])
def test_match_is_robust_to_jpeg(quality: int) -> None:
    reg = FrameRegistry(maxlen=16)
    frames = {seed: textured_frame(seed) for seed in range(10)}
    for seed, rgb in frames.items():
        reg.register(seed * 100, rgb, labels_of(seed))
    for seed, rgb in frames.items():
        found = reg.match(jpeg_round_trip(rgb, quality))
        assert found is not None
        assert found[0] == seed * 100


def test_match_after_rescale_and_reject_unrelated_image() -> None:
    reg = FrameRegistry()
    assert reg.match(textured_frame(0)) is None  # empty registry
    for seed in range(4):
        reg.register(seed, textured_frame(seed), labels_of(seed))
    half = cv2.resize(textured_frame(2), (W // 2, H // 2), interpolation=cv2.INTER_AREA)
    found = reg.match(np.asarray(half, np.uint8))
    assert found is not None
    assert found[0] == 2
    black = np.zeros((H, W, 3), np.uint8)
    assert reg.match(black) is None  # nothing registered looks like it


def test_ring_evicts_oldest_and_reregister_refreshes() -> None:
    reg = FrameRegistry(maxlen=3)
    for stamp in range(5):
        reg.register(stamp, textured_frame(stamp), labels_of(stamp))
    assert reg.stamps() == (2, 3, 4)
    assert reg.labels_for(0) is None
    assert reg.labels_for(1) is None
    assert reg.evicted == 2
    reg.register(2, textured_frame(2), labels_of(2))  # 2 is now the newest
    reg.register(5, textured_frame(5), labels_of(5))
    assert reg.stamps() == (4, 2, 5)
    assert len(reg) == 3


def test_register_validates_shapes() -> None:
    reg = FrameRegistry()
    with pytest.raises(ValueError, match="labels must be an integer array of shape"):
        reg.register(0, textured_frame(0), np.zeros((H, W + 1), np.int16))
    with pytest.raises(ValueError, match="integer"):
        reg.register(0, textured_frame(0), np.zeros((H, W), np.float32))
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        reg.register(0, np.zeros((H, W), np.uint8), np.zeros((H, W), np.int16))
    with pytest.raises(ValueError, match="maxlen"):
        FrameRegistry(maxlen=0)


def test_thread_safety_smoke() -> None:
    reg = FrameRegistry(maxlen=8)
    frames = [textured_frame(s) for s in range(6)]
    errors: list[BaseException] = []

    def writer(offset: int) -> None:
        try:
            for k in range(60):
                reg.register(offset * 1000 + k, frames[k % 6], labels_of(k))
        except BaseException as exc:  # collected, asserted below
            errors.append(exc)

    def reader() -> None:
        try:
            for k in range(60):
                found = reg.match(frames[k % 6])
                # The ring may hold no copy of this frame just now; when it
                # does, stamp and labels must come from the same register call.
                if found is not None and found[0] >= 0:
                    assert int(found[1][0, 0]) == (found[0] % 1000) % 4
                latest = reg.latest()
                assert latest is not None
                assert latest[1].shape == (H, W)
        except BaseException as exc:  # collected, asserted below
            errors.append(exc)

    reg.register(-1, frames[0], labels_of(0))
    threads = [threading.Thread(target=writer, args=(i,)) for i in range(3)]
    threads += [threading.Thread(target=reader) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert not errors, errors
    assert len(reg) == 8
    assert reg.evicted == 3 * 60 + 1 - 8
