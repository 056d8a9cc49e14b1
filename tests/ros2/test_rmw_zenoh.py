"""rmw_zenoh's wire details: keys, QoS strings, tokens, attachments, gids.

The expected strings are rmw_zenoh's own, as captured from a ROS 2 Jazzy
Nav2 simulation (map_server's ``/map`` publisher, the ``amcl`` node), and
type hashes are rosbags' ``hash_rihs01``.
"""

from __future__ import annotations

import asyncio
import struct
from typing import Any

import pytest
import xxhash
from rosbags.typesys import Stores, get_typestore

from service.ros2.msgdefs import OCCUPANCY_GRID, OCCUPANCY_GRID_UPDATE, type_hash
from service.ros2.rmw_zenoh import (
    MAP_QOS,
    SENSOR_QOS,
    TF_QOS,
    NodeInfo,
    QoS,
    Ros2TopicError,
    dds_type,
    decode_attachment,
    encode_attachment,
    entity_gid,
    liveliness_key,
    msgtype_of_dds,
    resolve_topic,
    topic_key,
)

# Published by ros2 topic info -v on a Jazzy machine for these types.
MAP_HASH = "RIHS01_8d348150c12913a31ee0ec170fbf25089e4745d17035792a1ba94d6f0bc0cfc7"
UPDATE_HASH = "RIHS01_c4095b0be2e4363f8978a1570e0293ee093436f1e1c61d99b48502ac317025e8"


def test_type_hashes_are_rosbags_and_the_published_ones() -> None:
    assert type_hash(OCCUPANCY_GRID) == MAP_HASH
    assert type_hash(OCCUPANCY_GRID) == get_typestore(Stores.ROS2_JAZZY).hash_rihs01(OCCUPANCY_GRID)
    # map_msgs is not in rosbags' store: registered from its .msg text, same hash as ROS.
    assert type_hash(OCCUPANCY_GRID_UPDATE) == UPDATE_HASH


def test_keys() -> None:
    assert dds_type(OCCUPANCY_GRID) == "nav_msgs::msg::dds_::OccupancyGrid_"
    assert msgtype_of_dds("nav_msgs::msg::dds_::OccupancyGrid_") == OCCUPANCY_GRID
    assert (
        topic_key(0, "/map", OCCUPANCY_GRID)
        == f"0/map/nav_msgs::msg::dds_::OccupancyGrid_/{MAP_HASH}"
    )
    assert topic_key(7, "/a/b", OCCUPANCY_GRID).startswith("7/a/b/nav_msgs::")
    assert topic_key(0, "/robot1/traversability", OCCUPANCY_GRID, style="ros2dds") == (
        "robot1/traversability"
    )
    assert resolve_topic("traversability", "robot1") == "/robot1/traversability"
    assert resolve_topic("traversability", "/") == "/traversability"
    assert resolve_topic("/tf", "/robot1") == "/tf"
    with pytest.raises(Ros2TopicError, match="not a valid ROS 2 name"):
        resolve_topic("bad topic")
    with pytest.raises(Ros2TopicError, match="pkg/msg/Name"):
        dds_type("OccupancyGrid")


def test_qos_strings_match_rmw_zenoh() -> None:
    assert MAP_QOS.keyexpr() == ":1:,1:,:,:,,"  # map_server's /map
    assert QoS(depth=10).keyexpr() == "::,10:,:,:,,"  # rclcpp default
    assert QoS(depth=42).keyexpr() == "::,:,:,:,,"  # rmw_zenoh's default depth is left empty
    assert SENSOR_QOS.keyexpr() == "2::,5:,:,:,,"
    assert TF_QOS.keyexpr() == "::,100:,:,:,,"
    assert QoS(history="keep_all").keyexpr() == "::2,10:,:,:,,"
    with pytest.raises(ValueError, match="durability"):
        QoS(durability="latched")  # type: ignore[arg-type]


def test_qos_for_republishing_a_bag() -> None:
    from service.ros2.rmw_zenoh import DEFAULT_QOS, TF_STATIC_QOS, qos_for

    assert qos_for("/tf_static", "tf2_msgs/msg/TFMessage") is TF_STATIC_QOS
    assert qos_for("/robot1/tf", "tf2_msgs/msg/TFMessage").depth == 100
    assert qos_for("/ouster/points", "sensor_msgs/msg/PointCloud2") is SENSOR_QOS
    assert qos_for("/map", OCCUPANCY_GRID) is MAP_QOS
    assert qos_for("/chatter", "std_msgs/msg/String") is DEFAULT_QOS


def test_tokens_match_rmw_zenoh() -> None:
    zid = "9af1aafc781a8c4dadfc184b7a33bf2c"
    node = NodeInfo(domain=0, namespace="/", name="map_server")
    pub = liveliness_key(
        zid=zid, node_id=43, entity_id=153, kind="MP", node=node,
        topic="/map", msgtype=OCCUPANCY_GRID, qos=MAP_QOS,
    )  # fmt: skip
    assert pub == (
        f"@ros2_lv/0/{zid}/43/153/MP/%/%/map_server/%map/"
        f"nav_msgs::msg::dds_::OccupancyGrid_/{MAP_HASH}/:1:,1:,:,:,,"
    )
    amcl = NodeInfo(domain=0, namespace="/", name="amcl")
    assert liveliness_key(zid=zid, node_id=61, entity_id=61, kind="NN", node=amcl) == (
        f"@ros2_lv/0/{zid}/61/61/NN/%/%/amcl"
    )
    ns = NodeInfo(domain=3, namespace="/robot1", name="travmap")
    key = liveliness_key(
        zid=zid, node_id=0, entity_id=1, kind="MS", node=ns,
        topic="/robot1/points", msgtype="sensor_msgs/msg/PointCloud2", qos=SENSOR_QOS,
    )  # fmt: skip
    assert key.startswith(f"@ros2_lv/3/{zid}/0/1/MS/%/%robot1/travmap/%robot1%points/")
    with pytest.raises(ValueError, match="needs a topic"):
        liveliness_key(zid=zid, node_id=0, entity_id=1, kind="MP", node=ns)


def test_attachment_is_33_bytes_zenoh_ext_serialised() -> None:
    gid = bytes(range(16))
    a = encode_attachment(9087, 1794462698332690994, gid)
    assert len(a) == 33
    assert a[:2] == b"\x7f\x23"  # 9087 LE
    assert a[16] == 16  # the gid array's LEB128 length
    assert struct.unpack("<q", a[8:16])[0] == 1794462698332690994
    back = decode_attachment(a)
    assert back is not None
    assert (back.sequence_number, back.source_timestamp_ns, back.gid) == (
        9087,
        1794462698332690994,
        gid,
    )
    assert decode_attachment(a[:-1]) is None
    assert decode_attachment(None) is None
    assert decode_attachment(a[:16] + b"\x0f" + a[17:]) is None
    with pytest.raises(ValueError, match="16 bytes"):
        encode_attachment(1, 1, b"short")


def test_gid_is_xxh3_128_of_the_token_low_half_first() -> None:
    key = "@ros2_lv/0/abc/0/1/MP/%/%/travmap/%x/std_msgs::msg::dds_::String_/RIHS01_00/::,10:,:,:,,"
    gid = entity_gid(key)
    h = xxhash.xxh3_128_intdigest(key.encode())
    assert gid[:8] == (h & (2**64 - 1)).to_bytes(8, "little")
    assert gid[8:] == (h >> 64).to_bytes(8, "little")
    assert entity_gid(key + "x") != gid


# --- the string-keyed attachment of older rmw_zenoh_cpp -------------------------------


def _zenoh_ext_str(s: str) -> bytes:
    """zenoh-ext's string serialisation: LEB128 length (one byte below 128), UTF-8."""
    raw = s.encode()
    assert len(raw) < 128
    return bytes([len(raw)]) + raw


def old_attachment(sequence_number: int, source_timestamp: int, gid: bytes) -> bytes:
    """The attachment as rmw_zenoh_cpp 0.2.3 (Jazzy) wrote it.

    ros2-gbp/rmw_zenoh-release, tag release/jazzy/rmw_zenoh_cpp/0.2.3-1,
    src/detail/attachment_helpers.cpp, ``AttachmentData::serialize_to_zbytes``:
    ``serialize(std::string("sequence_number")); serialize(sequence_number_);
    serialize(std::string("source_timestamp")); serialize(source_timestamp_);
    serialize(std::string("source_gid")); serialize(source_gid_)`` with a
    ``zenoh::ext::Serializer`` (int64 as 8 bytes LE; the std::array<uint8_t, 16>
    as its LEB128 length, then the bytes, as in today's 33-byte form).
    """
    return (
        _zenoh_ext_str("sequence_number") + struct.pack("<q", sequence_number)
        + _zenoh_ext_str("source_timestamp") + struct.pack("<q", source_timestamp)
        + _zenoh_ext_str("source_gid") + bytes([16]) + gid
    )  # fmt: skip


def test_the_string_keyed_attachment_of_old_rmw_zenoh_is_recognised() -> None:
    from service.ros2.rmw_zenoh import decode_string_keyed_attachment

    gid = bytes(range(16))
    old = old_attachment(9087, 1794462698332690994, gid)
    assert len(old) == 77
    got = decode_string_keyed_attachment(old)
    assert got is not None
    assert (got.sequence_number, got.source_timestamp_ns, got.gid) == (
        9087,
        1794462698332690994,
        gid,
    )
    assert decode_attachment(old) is None  # not today's 33 bytes
    # Today's attachment is not mistaken for it (0.2.3's reader would find no key in it).
    assert decode_string_keyed_attachment(encode_attachment(9087, 1, gid)) is None
    for broken in (old[:-1], old + b"x", old.replace(b"source_gid", b"source_gix")):
        assert decode_string_keyed_attachment(broken) is None
    assert decode_string_keyed_attachment(None) is None


async def test_a_subscription_logs_one_error_naming_the_floors_for_an_old_peer(
    bus: Any, peer_bus: Any, caplog: pytest.LogCaptureFixture
) -> None:
    """A peer on an old rmw_zenoh publishes to us: one error, every sample counted and used."""
    import logging

    from service.ros2.rmw_zenoh import LegacyAttachments, Ros2Node

    now = [0.0]
    node = Ros2Node(bus, name="travmap", legacy=LegacyAttachments(clock=lambda: now[0])).open()
    sub = node.subscription("/chatter", "std_msgs/msg/String", maxsize=64)
    pub = peer_bus.publisher(topic_key(0, "/chatter", "std_msgs/msg/String"), congestion="block")
    assert await pub.wait_matching()
    old_gid, new_gid = b"\x01" * 16, b"\x02" * 16
    cdr = b"\x00\x01\x00\x00" + struct.pack("<I", 3) + b"hi\x00"
    got = []
    with caplog.at_level(logging.ERROR, logger="service.ros2.rmw_zenoh"):
        for i in range(1, 41):
            pub.put(cdr, attachment=old_attachment(i, 1, old_gid))
        pub.put(cdr, attachment=encode_attachment(1, 1, new_gid))  # a current peer
        async with asyncio.timeout(5.0):
            async for s in sub:
                got.append(s)
                if len(got) == 41:
                    break
        errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
        assert len(errors) == 1, [r.getMessage() for r in errors]
        text = errors[0].getMessage()
        for fact in ("/chatter", old_gid.hex(), "0.2.4", "Jazzy", "0.6.0", "Kilted"):
            assert fact in text, (fact, text)
        assert all(s.payload == cdr for s in got)  # the data is used all the same
        assert sub.legacy_attachments == 40
        assert node.legacy.count == 40
        assert node.legacy.peers == {old_gid}
        # One more line per period at most, saying how many came in between.
        now[0] = 61.0
        pub.put(cdr, attachment=old_attachment(41, 1, old_gid))
        async with asyncio.timeout(5.0):
            await sub.__anext__()
        errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
        assert len(errors) == 2
        assert "39 more" in errors[1].getMessage()
    node.close()


def test_the_readme_starts_ros2_with_rmw_zenoh_and_its_floors() -> None:
    from pathlib import Path

    from service.ros2.rmw_zenoh import RMW_ZENOH_FLOORS

    text = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    section = text.split("\n## ROS 2 and Nav2\n", 1)[1].split("\n## ", 1)[0]
    first_code = section.split("```sh\n", 1)[1].split("```", 1)[0]
    assert first_code.startswith("export RMW_IMPLEMENTATION=rmw_zenoh_cpp")
    assert "Jazzy `rmw_zenoh_cpp` >= 0.2.4, Kilted >= 0.6.0" in section
    assert RMW_ZENOH_FLOORS == "rmw_zenoh_cpp >= 0.2.4 on Jazzy, >= 0.6.0 on Kilted"
