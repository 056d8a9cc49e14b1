"""Key expressions: the documented layout, name validation, and Zenoh accepting every key."""

from __future__ import annotations

import re

import pytest
import zenoh

from service.runtime.keys import Keys


def test_default_layout_matches_the_documented_table() -> None:
    k = Keys()
    assert k.root == "travmap/robot"
    assert k.lidar == "travmap/robot/sensors/lidar"
    assert k.camera_color == "travmap/robot/sensors/camera/color"
    assert k.camera_depth == "travmap/robot/sensors/camera/depth"
    assert k.camera_info == "travmap/robot/sensors/camera/info"
    assert k.tf == "travmap/robot/tf"
    assert k.map_traversability == "travmap/robot/map/traversability"
    assert k.map_slope == "travmap/robot/map/slope"
    assert k.map_friction == "travmap/robot/map/friction"
    assert k.map_confidence == "travmap/robot/map/confidence"
    assert k.map_explain == "travmap/robot/map/explain"
    assert k.perception_segment == "travmap/robot/perception/segment"
    assert k.perception_materials == "travmap/robot/perception/materials"
    assert k.health("fusion") == "travmap/robot/health/fusion"
    assert k.worker("gpu0") == "travmap/robot/perception/workers/gpu0"


def test_docstring_table_lists_every_key() -> None:
    # The table is copied into the README: it must not drift from the code.
    import service.runtime.keys as mod

    doc = mod.__doc__ or ""
    rows = dict(re.findall(r"^\| (\S+)\s+\| (\S+)\s+\|", doc, flags=re.MULTILINE))
    k = Keys()
    for attr, key in k.all_keys().items():
        assert rows.get(key.removeprefix(k.root + "/")) == attr, attr
    assert rows["perception/workers/**"] == "workers"
    assert rows["perception/load/*"] == "worker_loads"
    assert rows["health/*"] == "health_all"


def test_robot_and_prefix_change_the_root() -> None:
    k = Keys(robot="husky-2", prefix="fleet/travmap")
    assert k.root == "fleet/travmap/husky-2"
    assert k.map_slope == "fleet/travmap/husky-2/map/slope"


@pytest.mark.parametrize("robot", ["", "a/b", "r*", "r$x", "r#", "what?", "@ros2_lv", " pad"])
def test_bad_robot_names_are_rejected_with_the_name(robot: str) -> None:
    with pytest.raises(ValueError, match=r"Keys\.robot") as err:
        Keys(robot=robot)
    assert repr(robot) in str(err.value)


@pytest.mark.parametrize("prefix", ["", "/travmap", "travmap/", "a//b", "t*"])
def test_bad_prefixes_are_rejected(prefix: str) -> None:
    with pytest.raises(ValueError, match=r"Keys\.prefix"):
        Keys(prefix=prefix)


def test_node_and_worker_names_are_validated() -> None:
    k = Keys()
    with pytest.raises(ValueError, match="node name"):
        k.health("a/b")
    with pytest.raises(ValueError, match="worker name"):
        k.worker("*")


def test_zenoh_accepts_every_key_and_the_wildcards_match() -> None:
    k = Keys(robot="r1")
    for key in k.all_keys().values():
        assert str(zenoh.KeyExpr(key)) == key
    assert zenoh.KeyExpr(k.workers).includes(zenoh.KeyExpr(k.worker("w1")))
    assert zenoh.KeyExpr(k.health_all).includes(zenoh.KeyExpr(k.health("fusion")))
    assert not zenoh.KeyExpr(k.workers).includes(zenoh.KeyExpr(Keys(robot="r2").worker("w1")))


def test_worker_tokens_carry_name_role_backend_and_capacity() -> None:
    from service.runtime.keys import parse_worker_token

    k = Keys()
    key = k.worker_token("gpu0", "segment", "sam3-onnx", 4)
    assert key == "travmap/robot/perception/workers/gpu0/segment/sam3-onnx/4"
    assert zenoh.KeyExpr(k.workers).includes(zenoh.KeyExpr(key))
    tok = parse_worker_token(k, key)
    assert tok is not None
    assert (tok.name, tok.role, tok.backend, tok.capacity) == ("gpu0", "segment", "sam3-onnx", 4)
    assert parse_worker_token(k, k.worker("gpu0")) is None  # a bare name: not a pool token
    assert parse_worker_token(Keys(robot="r2"), key) is None
    with pytest.raises(ValueError, match="role"):
        k.worker_token("gpu0", "paint", "sim", 1)
    with pytest.raises(ValueError, match="capacity"):
        k.worker_token("gpu0", "segment", "sim", 0)
    assert k.segment_worker("gpu0") == "travmap/robot/perception/segment/gpu0"
    # The per-worker queryable is not matched by a query on the shared key.
    assert not zenoh.KeyExpr(k.perception_segment).intersects(zenoh.KeyExpr(k.segment_worker("a")))
