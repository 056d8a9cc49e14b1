"""The friction cache: identity across answers, mu smoothing, paper rule, persistence."""

from __future__ import annotations

import json
import logging
import os
import stat
from pathlib import Path

import pytest

from service.friction_cache import FrictionCache, cache_from_config
from service.runtime.config import ServiceConfig
from workers.perception.protocols import MaterialAnswer, MaterialGuess


def _answer(*items: tuple[str, float]) -> MaterialAnswer:
    return MaterialAnswer(
        materials=tuple(MaterialGuess(name=n, mu=m, confidence=0.9) for n, m in items),
        latency_s=4.0,
        model="test",
    )


def test_canonical_identity_merges_table_ii_names_and_averages_mu() -> None:
    # Table II of the paper: four answers about one plywood ramp.
    cache = FrictionCache(continuity="canonical", mu_window=8)
    ids = [
        cache.update(_answer((name, mu), ("grey concrete", 0.75)), now_s=float(k))[0]
        for k, (name, mu) in enumerate(
            [
                ("light brown wood", 0.4),
                ("beige ply wood", 0.5),
                ("brown wood", 0.5),
                ("tan wood", 0.6),
            ]
        )
    ]
    assert len(set(ids)) == 1
    assert len(cache) == 2
    assert cache.mu_of(ids[0]) == pytest.approx(0.5)
    assert cache.materials[ids[0]].answers == 4


def test_paper_continuity_keeps_the_earlier_friction() -> None:
    cache = FrictionCache(continuity="paper")
    (first,) = cache.update(_answer(("light brown wood", 0.4)), now_s=0.0)
    (again,) = cache.update(_answer(("tan wood", 0.6)), now_s=1.0)
    assert again == first
    assert cache.mu_of(first) == pytest.approx(0.4)
    (snow,) = cache.update(_answer(("white snow", 0.2)), now_s=2.0)
    assert snow != first


def test_no_continuity_splits_names_and_takes_the_latest_mu() -> None:
    cache = FrictionCache(continuity="off")
    (a,) = cache.update(_answer(("brown wood", 0.5)), now_s=0.0)
    (b,) = cache.update(_answer(("tan wood", 0.6)), now_s=1.0)
    (c,) = cache.update(_answer(("Brown  wood", 0.3)), now_s=2.0)
    assert a != b
    assert c == a
    assert cache.mu_of(a) == pytest.approx(0.3)
    # Without continuity the VLM is not told what it said before.
    assert cache.hints() == []
    paper = FrictionCache(continuity="paper")
    paper.update(_answer(("brown wood", 0.5)), now_s=0.0)
    assert [(h.name, h.mu) for h in paper.hints()] == [("brown wood", 0.5)]


def test_prompts_are_recent_first_and_skip_stale_materials() -> None:
    cache = FrictionCache(max_prompts=2, stale_s=10.0)
    cache.update(_answer(("snow", 0.2)), now_s=0.0)
    cache.update(_answer(("rubber mat", 0.8)), now_s=5.0)
    cache.update(_answer(("concrete", 0.75)), now_s=8.0)
    prompts = cache.prompts(now_s=12.0)
    assert [p for _, p in prompts] == ["concrete", "rubber mat"]
    assert [p for _, p in cache.prompts(now_s=30.0)] == []
    hints = cache.hints()
    assert {h.name for h in hints} == {"snow", "rubber mat", "concrete"}


def test_persistence_round_trip(tmp_path: Path) -> None:
    cache = FrictionCache()
    cache.update(_answer(("brown wood", 0.5), ("snow", 0.2)), now_s=1.0)
    cache.update(_answer(("tan wood", 0.7)), now_s=2.0)
    path = tmp_path / "cache" / "friction.json"
    cache.save(path)
    back = FrictionCache.load(path)
    assert back.names() == cache.names()
    wood = back.registry.resolve("brown wood")
    assert wood is not None
    assert back.mu_of(wood) == pytest.approx(0.6)
    # The identity survives: a later alias still resolves to the same material.
    (again,) = back.update(_answer(("beige wood", 0.6)), now_s=3.0)
    assert again == wood


def test_bad_cache_file_is_a_clear_error(tmp_path: Path) -> None:
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        FrictionCache.load(p)
    p.write_text('{"format": 99}')
    with pytest.raises(ValueError, match="format 99"):
        FrictionCache.load(p)


# -- the file, as a robot in the field sees it -------------------------------------------


def _saved(tmp_path: Path, now_s: float = 1000.0, **kw: object) -> Path:
    cache = FrictionCache(**kw)  # type: ignore[arg-type]
    cache.update(_answer(("brown wood", 0.5), ("snow", 0.2)), now_s=now_s)
    path = tmp_path / "friction.json"
    cache.save(path)
    return path


def test_save_fsyncs_the_file_and_its_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    synced: list[str] = []
    real = os.fsync

    def spy(fd: int) -> None:
        synced.append("dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file")
        real(fd)

    monkeypatch.setattr(os, "fsync", spy)
    path = _saved(tmp_path)
    assert synced == ["file", "dir"]  # the data before the rename, the rename after
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary left


@pytest.mark.parametrize(
    "content",
    [
        "null",
        "[]",
        '{"format": 1, "registry": null, "materials": []}',
        '{"format": 1, "registry": {"version": 1, "materials": []}, "materials": {}}',
        '{"format": 1, "registry": {"version": 1, "materials": []}, "materials": [null]}',
        "{not json",
        "\udcff",  # not UTF-8 once written with surrogateescape
    ],
)
def test_a_corrupt_file_is_set_aside_and_start_up_goes_on(
    tmp_path: Path, content: str, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "friction.json"
    path.write_bytes(content.encode("utf-8", "surrogateescape"))
    with caplog.at_level(logging.WARNING):
        cache = FrictionCache.restore(path, now_s=0.0)
    assert len(cache) == 0
    assert not path.exists()
    (aside,) = tmp_path.glob("friction.json.corrupt-*")
    assert aside.read_bytes() == content.encode("utf-8", "surrogateescape")
    assert "set aside" in caplog.text
    # The next save writes a fresh file beside the evidence.
    cache.update(_answer(("snow", 0.2)), now_s=1.0)
    cache.save(path)
    assert len(FrictionCache.load(path)) == 1


@pytest.mark.parametrize(
    ("field", "value"),
    [("mu", float("nan")), ("mu", None), ("mu", -0.1), ("confidence", 1.5), ("id", 99),
     ("name", ""), ("answers", True), ("mu_samples", [0.5, float("inf")]),
     ("names_seen", "snow")],
)  # fmt: skip
def test_bad_entries_are_rejected_with_the_field_named(
    tmp_path: Path, field: str, value: object
) -> None:
    path = _saved(tmp_path)
    data = json.loads(path.read_text())
    data["materials"][0][field] = value
    path.write_text(json.dumps(data))  # json writes NaN and Infinity as Python reads them
    with pytest.raises(ValueError, match=f"material 0.*{field}"):
        FrictionCache.load(path)
    assert len(FrictionCache.restore(path, now_s=0.0)) == 0
    assert list(tmp_path.glob("friction.json.corrupt-*"))


def test_the_configuration_wins_over_the_file(tmp_path: Path) -> None:
    wood_mus = (0.3, 0.4, 0.5, 0.6, 0.7)
    cache = FrictionCache(continuity="off", mu_window=8)
    for k, mu in enumerate(wood_mus):
        cache.update(_answer(("brown wood", mu)), now_s=float(k))
    path = tmp_path / "friction.json"
    cache.save(path)
    back = FrictionCache.load(path, continuity="canonical", mu_window=2)
    assert back.continuity == "canonical"
    assert back.mu_window == 2
    (m,) = back.materials.values()
    assert m.mu_samples.maxlen == 2
    back.update(_answer(("brown wood", 0.9)), now_s=10.0)
    # The configured window of 2: the file's mu and the new answer.
    assert m.mu == pytest.approx((0.7 + 0.9) / 2)
    # A canonical file's samples are averaged over the configured window at load.
    canonical = FrictionCache(mu_window=8)
    for k, mu in enumerate(wood_mus):
        canonical.update(_answer(("brown wood", mu)), now_s=float(k))
    canonical.save(path)
    (m,) = FrictionCache.load(path, mu_window=2).materials.values()
    assert m.mu == pytest.approx((0.6 + 0.7) / 2)


def test_a_rebooted_robot_segments_at_once_with_what_it_knew(tmp_path: Path) -> None:
    # Learnt yesterday (service clock 1000 s), restarted today: every entry is far
    # older than stale_s, yet the prompts are there before the VLM answers once.
    path = _saved(tmp_path, now_s=1000.0)
    boot = 1000.0 + 86_400.0
    cfg = ServiceConfig().replace(cache={"path": str(path), "restored_stale_s": 300.0})
    cache = cache_from_config(cfg, now_s=boot)
    assert {p for _, p in cache.prompts(boot + 0.1)} == {"brown wood", "snow"}
    assert {p for _, p in cache.prompts(boot + 299.0)} == {"brown wood", "snow"}
    assert cache.prompts(boot + 301.0) == []  # never confirmed since: stale
    # A material the VLM sees again becomes an ordinary entry.
    cache.update(_answer(("snow", 0.2)), now_s=boot + 300.0)
    assert [p for _, p in cache.prompts(boot + 310.0)] == ["snow"]
    assert [p for _, p in cache.prompts(boot + 340.0)] == []
    # Without restoring, the old stamps are stale at once.
    assert FrictionCache.load(path).prompts(boot) == []


def test_hints_are_capped_to_the_most_relevant(tmp_path: Path) -> None:
    cache = FrictionCache(max_hints=3)
    names = ["snow", "ice", "gravel", "sand", "grass", "asphalt", "mud", "tile"]
    for k, name in enumerate(names):
        cache.update(_answer((name, 0.5)), now_s=float(k))
    cache.update(_answer(("snow", 0.2)), now_s=20.0)
    hints = cache.hints()
    assert [h.name for h in hints] == ["snow", "tile", "mud"]  # most recently seen first
    assert len(cache.hints(limit=5)) == 5
    assert len(cache) == len(names)
