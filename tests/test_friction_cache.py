"""The friction cache: identity across answers, mu smoothing, paper rule, persistence."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.friction_cache import FrictionCache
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
