"""Material identity: the paper's shared-word rule and canonical identity."""

from __future__ import annotations

import json

import pytest

from workers.materials import (
    MaterialRegistry,
    head_noun,
    material_key,
    name_words,
    normalise_name,
    shares_word,
)

TABLE_II = ["light brown wood", "beige ply wood", "brown wood", "tan wood"]


@pytest.mark.parametrize(
    ("raw", "norm"),
    [
        ("  Light-Brown   WOOD. ", "light brown wood"),
        ("Rubber mats", "rubber mat"),
        ("grass", "grass"),
        ("glasses", "glass"),
        ("berries", "berry"),
        ("boxes", "box"),
        ("gas", "gas"),
        ("", ""),
        ("!!!", ""),
    ],
)
def test_normalise_name(raw: str, norm: str) -> None:
    assert normalise_name(raw) == norm


def test_paper_rule_shares_a_word() -> None:
    for a in TABLE_II:
        for b in TABLE_II:
            assert shares_word(a, b), (a, b)
    assert not shares_word("snow", "concrete")
    # Stopwords do not count...
    assert not shares_word("pile of sand", "sheet of metal")
    assert name_words("The wood of a ramp") == {"wood", "ramp"}
    # ...but colours do: the paper's rule is loose.
    assert shares_word("brown wood", "brown rubber")


@pytest.mark.parametrize(
    ("name", "head"),
    [
        ("light brown wood", "wood"),
        ("beige ply wood", "wood"),
        ("Tan wooden boards", "wood"),
        ("plywood", "wood"),
        ("white snow", "snow"),
        ("wet concrete floor", "concrete"),
        ("black rubber mat", "rubber"),
        ("OSB board", "osb"),
        ("oriented strand board", "osb"),
        ("icy road", "road"),
        ("white", "white"),
        ("", ""),
    ],
)
def test_head_noun(name: str, head: str) -> None:
    assert head_noun(name) == head


def test_conditions_that_change_friction_keep_materials_apart() -> None:
    assert material_key("wet concrete") == ("concrete", frozenset({"wet"}))
    assert material_key("dry concrete") == material_key("concrete")
    assert material_key("wet concrete") != material_key("dry concrete")
    assert material_key("loose gravel") != material_key("gravel")
    assert material_key("white snow") == material_key("packed snow")


def test_registry_table_ii_is_one_material() -> None:
    reg = MaterialRegistry()
    wood = reg.add(TABLE_II[0])
    assert wood == 0
    assert [reg.resolve(n) for n in TABLE_II] == [0, 0, 0, 0]
    snow = reg.add("white snow")
    assert snow == 1
    assert reg.resolve("packed snow") == snow
    assert reg.resolve("snow") == snow
    assert reg.resolve("concrete") is None
    concrete = reg.add("dry concrete")
    assert reg.resolve("Concrete") == concrete
    assert reg.resolve("wet concrete") is None
    assert reg.resolve("") is None
    assert reg.names() == {0: "light brown wood", 1: "white snow", 2: "dry concrete"}


def test_registry_aliases_and_resolve_or_add() -> None:
    reg = MaterialRegistry()
    osb = reg.add("osb", aliases=["chipboard"])
    assert reg.resolve("Chipboard") == osb
    assert reg.aliases_of(osb) == ("chipboard",)
    assert reg.resolve_or_add("tan wood") == (1, True)
    # Resolved by key: recorded as an alias of the first name.
    assert reg.resolve_or_add("Beige ply wood") == (1, False)
    assert reg.aliases_of(1) == ("beige ply wood",)
    assert reg.resolve_or_add("tan wood") == (1, False)
    assert reg.aliases_of(1) == ("beige ply wood",)
    reg.register_alias(1, "beige ply wood")  # same owner: a no-op
    assert reg.aliases_of(1) == ("beige ply wood",)
    assert reg.name_of(1) == "tan wood"
    assert len(reg) == 2


def test_registry_errors() -> None:
    reg = MaterialRegistry()
    reg.add("snow")
    with pytest.raises(ValueError, match="empty"):
        reg.add("  ")
    with pytest.raises(ValueError, match="already registered as id 0"):
        reg.add("Snow")
    with pytest.raises(ValueError, match="'snow' is already registered as id 0"):
        reg.add("ice", aliases=["snow"])
    assert len(reg) == 1  # the failed add left nothing behind
    ice = reg.add("ice")
    with pytest.raises(ValueError, match="already names material 0"):
        reg.register_alias(ice, "snows")
    with pytest.raises(ValueError, match="unknown material id 3"):
        reg.name_of(3)
    with pytest.raises(ValueError, match="unknown material id -1"):
        reg.register_alias(-1, "x")


def test_registry_explicit_add_with_a_taken_key() -> None:
    reg = MaterialRegistry()
    reg.add("brown wood")
    # An explicit add may keep two woods apart; resolution by key stays with the first.
    oak = reg.add("oak wood")
    assert reg.resolve("oak wood") == oak
    assert reg.resolve("tan wood") == 0


def test_registry_round_trips_through_json() -> None:
    reg = MaterialRegistry()
    reg.add("light brown wood", aliases=["plywood sheet"])
    reg.add("white snow")
    reg.resolve_or_add("packed snow")
    d = json.loads(json.dumps(reg.to_dict()))
    again = MaterialRegistry.from_dict(d)
    assert again.to_dict() == reg.to_dict()
    assert again.resolve("packed snow") == 1
    assert again.resolve("plywood sheet") == 0


@pytest.mark.parametrize(
    ("d", "match"),
    [
        ({"version": 2, "materials": []}, "version 2 is not supported"),
        ({"version": 1}, "'materials' list"),
        ({"version": 1, "materials": [{"id": 1, "name": "x"}]}, "entry 0 has id 1"),
        ({"version": 1, "materials": [{"name": "x"}]}, "needs 'id' and 'name'"),
        ({"version": 1, "materials": [{"id": 0, "name": 3}]}, "must be strings"),
    ],
)
def test_registry_from_dict_rejects(d: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        MaterialRegistry.from_dict(d)
