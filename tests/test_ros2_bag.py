"""service.ros2.bag: topics by type, depth vs colour by encoding, counts, broken files."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from schemas.messages import Transform
from service.cli.bench import bag as bench_bag
from service.ros2.bag import Bag
from service.ros2.convert import pointcloud2_to_ros, transforms_to_ros
from service.ros2.errors import BagError
from service.ros2.mcap_recover import RecoveredMcap, TruncatedMcapError
from service.ros2.synthetic import OUSTER_DTYPE, TOPIC_POINTS
from tests.ros2_bags import ros2_store, write_bag

STORE = ros2_store()


def _header(stamp: int, frame: str) -> Any:
    t = STORE.types
    return t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9),
        frame_id=frame,
    )


def _write(path: Path, items: list[tuple[str, str, int, Any]]) -> None:
    """A rosbag2 MCAP folder with ``(topic, type, log time, message)`` in order."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns: dict[str, Any] = {}
        for topic, mt, t, msg in items:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, mt, typestore=STORE)
            w.write(conns[topic], t, STORE.serialize_cdr(msg, mt))


def _compressed(fmt: str, data: bytes, stamp: int) -> Any:
    return STORE.types["sensor_msgs/msg/CompressedImage"](
        header=_header(stamp, "cam"), format=fmt, data=np.frombuffer(data, np.uint8)
    )


def test_compressed_colour_and_compressed_depth_are_told_apart(tmp_path: Path) -> None:
    ok, png16 = cv2.imencode(".png", np.full((4, 4), 1000, np.uint16))
    ok2, jpg = cv2.imencode(".jpg", np.zeros((4, 4, 3), np.uint8))
    assert ok
    assert ok2
    rec = np.zeros((2, 3), OUSTER_DTYPE)
    items = [
        # depth first, so the choice cannot be by order
        ("/cam/depth/compressedDepth", "sensor_msgs/msg/CompressedImage", 1,
         _compressed("16UC1; compressedDepth png", bytes(12) + png16.tobytes(), 1)),
        ("/cam/color/compressed", "sensor_msgs/msg/CompressedImage", 2,
         _compressed("bgr8; jpeg compressed bgr8", jpg.tobytes(), 2)),
        ("/points", "sensor_msgs/msg/PointCloud2", 3,
         pointcloud2_to_ros(STORE, rec, stamp_ns=3, frame="lidar")),
    ]  # fmt: skip
    _write(tmp_path / "b", items)
    with Bag(tmp_path / "b") as bag:
        choice = bag.choose()
        assert choice.color == "/cam/color/compressed"
        assert choice.depth == "/cam/depth/compressedDepth"
        assert choice.lidar == "/points"
        assert choice.info is None
        kinds = [ev.kind for ev in bag.events(choice)]
        assert kinds == ["depth", "color", "lidar"]
        assert bag.counts.read == {t: 1 for t, _, _, _ in items}


def test_camera_info_beside_the_colour_topic_is_preferred(tmp_path: Path) -> None:
    bag = write_bag(tmp_path, "mcap", extra_topics=False)
    with Bag(bag.path) as b:
        assert b.choose().info == "/camera/color/camera_info"
        assert b.format == "rosbag2 mcap"
        assert abs(b.duration_s - 2.0) < 0.2
        assert b.topics[TOPIC_POINTS] == ("sensor_msgs/msg/PointCloud2", 20)


def test_undecodable_messages_are_counted_and_skipped(tmp_path: Path) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer

    tf = transforms_to_ros(
        STORE, [Transform(stamp_ns=5, parent="map", child="base_link", matrix=np.eye(4))]
    )
    path = tmp_path / "b"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=STORE)
        w.write(c, 1, STORE.serialize_cdr(tf, "tf2_msgs/msg/TFMessage"))
        w.write(c, 2, b"\x00\x01\x00\x00garbage")  # a CDR header, then junk
        w.write(c, 3, STORE.serialize_cdr(tf, "tf2_msgs/msg/TFMessage"))
    with Bag(path) as bag:
        events = list(bag.events(bag.choose()))
    assert [ev.log_ns for ev in events] == [1, 3]
    assert bag.counts.undecodable == {"/tf": 1}
    assert bag.counts.read == {"/tf": 2}


def test_truncated_mcap_recovery_reads_complete_messages(tmp_path: Path) -> None:
    bag = write_bag(tmp_path, "mcap", camera=False, compress=True)
    data = bag.path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    rec = RecoveredMcap(cut)
    assert rec.truncation is not None
    assert "ends inside a record" in rec.truncation
    counts = {c.topic: c.msgcount for c in rec.connections}
    assert 0 < counts[TOPIC_POINTS] < 20
    with Bag(cut) as b:
        assert b.notes
        assert "has no summary" in b.notes[0]
        events = []
        with pytest.raises(BagError, match="truncated"):
            events.extend(b.events(b.choose()))
    scans = [ev for ev in events if ev.kind == "lidar"]
    assert len(scans) == counts[TOPIC_POINTS]
    assert scans[0].msg.point_step == 48  # zstd chunks decompressed, CDR decoded


def test_a_file_that_is_not_a_bag(tmp_path: Path) -> None:
    junk = tmp_path / "x.mcap"
    junk.write_bytes(b"hello, not an mcap" * 10)
    with pytest.raises(BagError, match=r"x\.mcap: cannot open"):
        Bag(junk).open()


def test_bench_bag_runs_small() -> None:
    parser = argparse.ArgumentParser()
    bench_bag.add_arguments(parser)
    args = parser.parse_args(["--duration", "1", "--beams", "16", "--columns", "128"])
    out = bench_bag.run(args)
    assert out["scans"] == 10
    assert out["points_per_scan"] == 16 * 128
    assert out["no_pose"] == 0
    assert out["speed_x_real_time"] > 0
    assert out["cpu_ms_per_scan"] > 0
    assert "wall clock" in bench_bag.format_table(out)
    json.dumps(out)


def _small_mcap(path: Path, layout: str) -> None:
    """30 std_msgs/String messages on two topics, written by the official mcap Writer."""
    from mcap.writer import CompressionType, Writer

    compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}.get(
        layout, CompressionType.NONE
    )
    with path.open("wb") as f:
        w = Writer(f, chunk_size=400, compression=compression, use_chunking=layout != "records")
        w.start(profile="ros2", library="test")
        sid = w.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
        chans = [w.register_channel(t, "cdr", sid) for t in ("/a", "/b")]
        for i in range(30):
            raw = STORE.serialize_cdr(
                STORE.types["std_msgs/msg/String"](data=f"message {i} " + "x" * i),
                "std_msgs/msg/String",
            )
            w.add_message(chans[i % 2], log_time=1000 + i, data=raw, publish_time=1000 + i)
        w.finish()


def _until_cut(rec: RecoveredMcap) -> list[tuple[str, int, bytes]]:
    """The messages read before the cut (reading on raises it)."""
    out: list[tuple[str, int, bytes]] = []
    error = None
    try:
        out.extend((c.topic, t, bytes(raw)) for c, t, raw in rec.messages())
    except TruncatedMcapError as exc:
        error = str(exc)
    assert rec.truncation == error
    return out


@pytest.mark.parametrize("layout", ["zstd", "lz4", "records"])
def test_truncated_mcap_at_many_bytes(tmp_path: Path, layout: str) -> None:
    import re
    import struct

    path = tmp_path / "whole.mcap"
    _small_mcap(path, layout)
    data = path.read_bytes()
    whole = RecoveredMcap(path)
    assert whole.truncation is None
    full = [(c.topic, t, bytes(raw)) for c, t, raw in whole.messages()]
    assert len(full) == 30
    assert [t for _, t, _ in full] == list(range(1000, 1030))
    cut_path = tmp_path / "cut.mcap"
    truncated = 0
    for cut in range(9, len(data), max(1, len(data) // 35)):
        cut_path.write_bytes(data[:cut])
        rec = RecoveredMcap(cut_path)
        got = _until_cut(rec)
        assert got == full[: len(got)]  # whole messages only, in file order
        assert rec.messages_before_cut == len(got)
        if rec.truncation is None:
            continue
        truncated += 1
        found = re.search(r"at byte (\d+)", rec.truncation)
        assert found, rec.truncation
        start = int(found.group(1))
        # The MCAP framing (opcode u8, length u64): a record starts there and spans the cut.
        (length,) = struct.unpack_from("<Q", data, start + 1)
        assert 8 <= start < cut < start + 9 + length
        # Cut at that record's start instead: the same messages, and a clean end.
        cut_path.write_bytes(data[:start])
        again = RecoveredMcap(cut_path)
        assert again.truncation is None
        assert [(c.topic, t, bytes(raw)) for c, t, raw in again.messages()] == got
    assert truncated > 25
