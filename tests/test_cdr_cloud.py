"""PointCloud2 read from its CDR bytes (service.ros2.cdr_cloud) against rosbags' deserialiser.

Every bag here is written by rosbags' own Writer (MCAP and sqlite3), with
messages serialised by rosbags' typestore: an organised Ouster-layout cloud
with NaN no-returns (the synthetic bag of ``travmap bench bag``), a driver
layout with padding inside the point and at the end of each row plus a
multi-count field, frame ids of every length modulo 4 (so every CDR
alignment after the string is met), and big-endian CDR. The hand parser must
give the same header, fields, sizes and data bytes as rosbags, with ``data``
a view of the stored bytes, and the same travmap cloud after conversion.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.ros2.bag import POINTCLOUD2, Bag
from service.ros2.cdr_cloud import pointcloud2_from_cdr
from service.ros2.convert import cloud_from_ros, pointcloud2_to_ros
from service.ros2.errors import ConversionError
from tests.ros2_bags import ros2_store, write_bag


def _same(ours: Any, ref: Any) -> None:
    """Every attribute cloud_from_ros reads, equal; data byte for byte."""
    assert ours.header.stamp.sec == ref.header.stamp.sec
    assert ours.header.stamp.nanosec == ref.header.stamp.nanosec
    assert ours.header.frame_id == ref.header.frame_id
    assert (ours.height, ours.width) == (ref.height, ref.width)
    assert [(f.name, f.offset, f.datatype, f.count) for f in ours.fields] == [
        (f.name, f.offset, f.datatype, f.count) for f in ref.fields
    ]
    assert ours.is_bigendian == bool(ref.is_bigendian)
    assert (ours.point_step, ours.row_step) == (ref.point_step, ref.row_step)
    assert ours.is_dense == bool(ref.is_dense)
    assert ours.data.dtype == np.uint8
    assert np.array_equal(ours.data, np.asarray(ref.data, dtype=np.uint8))


def _clouds(path: Path) -> list[tuple[Any, Any, bytes]]:
    """(ours, rosbags', raw) for every PointCloud2 message in the bag."""
    out = []
    with Bag(path) as bag:
        r = bag.reader
        conns = [c for c in r.connections if c.msgtype == POINTCLOUD2]
        for c, _t, raw in r.messages(connections=conns):
            out.append((pointcloud2_from_cdr(raw), r.deserialize(memoryview(raw), c.msgtype), raw))
    return out


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_an_organised_ouster_cloud_with_nan_reads_as_rosbags_reads_it(
    tmp_path: Path, storage: str
) -> None:
    write_bag(tmp_path, storage, duration_s=0.3, beams=16, columns=64, camera=False)  # type: ignore[arg-type]
    path = next(tmp_path.iterdir())
    clouds = _clouds(path)
    assert len(clouds) == 3
    for ours, ref, raw in clouds:
        _same(ours, ref)
        # a view of the stored bytes, not a copy
        assert np.shares_memory(ours.data, np.frombuffer(raw, dtype=np.uint8))
        assert (ours.height, ours.width, ours.point_step) == (16, 64, 48)
        xyz = ours.data.reshape(16, 64, 48)[..., :12].copy().view("<f4")
        assert np.isnan(xyz).any()  # no-returns are there
        assert np.isfinite(xyz).any()
        a, b = cloud_from_ros(ours, range_m=(0.5, 20.0)), cloud_from_ros(ref, range_m=(0.5, 20.0))
        assert np.array_equal(a.cloud.xyz, b.cloud.xyz)
        assert (a.cloud.stamp_ns, a.cloud.frame, a.no_return, a.out_of_range) == (
            b.cloud.stamp_ns, b.cloud.frame, b.no_return, b.out_of_range,
        )  # fmt: skip


def _driver_records(h: int, w: int, seed: int) -> np.ndarray[Any, Any]:
    """A driver's padded layout: x y z at 0/4/8, 4 pad bytes, intensity, a 3-count
    float64 field, ring, then padding to 48 bytes; NaN rows of no-returns."""
    dt = np.dtype({
        "names": ["x", "y", "z", "intensity", "normal", "ring"],
        "formats": ["<f4", "<f4", "<f4", "<f4", ("<f8", (3,)), "<u2"],
        "offsets": [0, 4, 8, 16, 20, 44],
        "itemsize": 48,
    })  # fmt: skip
    rng = np.random.default_rng(seed)
    rec = np.zeros((h, w), dtype=dt)
    for c in ("x", "y", "z", "intensity"):
        rec[c] = rng.uniform(-10, 10, (h, w))
    rec["normal"] = rng.normal(size=(h, w, 3))
    rec["ring"] = np.arange(h, dtype=np.uint16)[:, None]
    rec["x"][rng.random((h, w)) < 0.1] = np.nan
    return rec


def _write_raw_bag(path: Path, payloads: list[bytes]) -> None:
    """A rosbag2 MCAP of the given serialised PointCloud2s, by rosbags' Writer."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = ros2_store()
    with Writer(path, version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection("/points", POINTCLOUD2, typestore=store)
        for k, raw in enumerate(payloads):
            writer.write(conn, 1_700_000_000_000_000_000 + k * 100_000_000, raw)


def _driver_msgs(frames: list[str]) -> list[Any]:
    store = ros2_store()
    msgs = []
    for k, frame in enumerate(frames):
        rec = _driver_records(4 + k % 3, 9 + k, seed=k)
        msg = pointcloud2_to_ros(store, rec, stamp_ns=1_700_000_000_123_456_789 + k, frame=frame)
        if k % 2:  # 16 bytes of padding after every row, as some drivers send
            h, w = rec.shape
            row = w * 48 + 16
            data = np.zeros(h * row, np.uint8)
            for i in range(h):
                data[i * row : i * row + w * 48] = rec[i].view(np.uint8)
            msg = type(msg)(
                header=msg.header, height=h, width=w, fields=msg.fields, is_bigendian=False,
                point_step=48, row_step=row, data=data, is_dense=False,
            )  # fmt: skip
        msgs.append(msg)
    return msgs


@pytest.mark.parametrize("little_endian", [True, False])
def test_a_padded_driver_layout_in_either_cdr_byte_order_reads_as_rosbags_reads_it(
    tmp_path: Path, little_endian: bool
) -> None:
    store = ros2_store()
    # Frame ids of 1..8 characters: the fields after the string start at every
    # offset modulo 4, so each CDR alignment rule is exercised.
    frames = ["a", "ab", "abc", "abcd", "lidar", "os_lidr", "velodyne", "/sensor/lidar_top"]
    msgs = _driver_msgs(frames)
    payloads = [
        bytes(store.serialize_cdr(m, POINTCLOUD2, little_endian=little_endian)) for m in msgs
    ]
    assert all(p[1] == (1 if little_endian else 0) for p in payloads)  # the encapsulation
    path = tmp_path / "driver.mcap"
    _write_raw_bag(path, payloads)
    clouds = _clouds(path)
    assert len(clouds) == len(frames)
    for (ours, ref, _raw), frame in zip(clouds, frames, strict=True):
        _same(ours, ref)
        assert ours.header.frame_id == frame
        assert [f.count for f in ours.fields] == [1, 1, 1, 1, 3, 1]
        # the conversion sees the same cloud, padding and NaN rows included
        a, b = cloud_from_ros(ours, fields=("intensity", "ring")), cloud_from_ros(ref)
        assert np.array_equal(a.cloud.xyz, b.cloud.xyz)
        assert a.no_return == b.no_return > 0


def test_the_bag_reader_gives_the_same_events_with_views_and_with_rosbags(tmp_path: Path) -> None:
    write_bag(tmp_path, "mcap", duration_s=0.3, beams=8, columns=32, camera=True)
    path = next(tmp_path.iterdir())
    with Bag(path) as bag:
        choice = bag.choose()
        cpu: dict[str, float] = {}
        fast = list(bag.events(choice, cloud_views=True, cpu=cpu))
        slow = list(bag.events(choice))
    assert [(e.kind, e.topic, e.log_ns) for e in fast] == [
        (e.kind, e.topic, e.log_ns) for e in slow
    ]
    lidar = [(a, b) for a, b in zip(fast, slow, strict=True) if a.kind == "lidar"]
    assert len(lidar) == 3
    for a, b in lidar:
        assert type(a.msg).__name__ == "CdrPointCloud2"
        _same(a.msg, b.msg)
    assert cpu["read"] > 0
    assert cpu["decode"] > 0


def test_bytes_that_are_no_whole_cloud_are_refused_and_the_bag_reader_asks_rosbags(
    tmp_path: Path,
) -> None:
    store = ros2_store()
    raw = bytes(store.serialize_cdr(_driver_msgs(["lidar"])[0], POINTCLOUD2))
    with pytest.raises(ConversionError, match="not a plain CDR"):
        pointcloud2_from_cdr(b"\x01\x00\x00\x00" + raw[4:])
    with pytest.raises(ConversionError, match="data needs bytes"):
        pointcloud2_from_cdr(raw[: len(raw) // 2])
    with pytest.raises(ConversionError, match="frame_id"):
        pointcloud2_from_cdr(raw[:14])
    # In a bag: the cut message is undecodable either way, counted the same.
    path = tmp_path / "cut.mcap"
    _write_raw_bag(path, [raw, raw[: len(raw) // 2], raw])
    counts = []
    for views in (True, False):
        with Bag(path) as bag:
            choice = bag.choose()
            events = list(bag.events(choice, cloud_views=views))
            counts.append((len(events), dict(bag.counts.undecodable)))
    assert counts[0] == counts[1] == (2, {"/points": 1})


def test_the_view_parses_a_scan_faster_than_rosbags_deserialises_it(tmp_path: Path) -> None:
    """The default-tier check of the decode speed-up: measured 2.4x (23 us vs 56 us for
    a 128 x 1024 scan on the shared 2-core machine); asserted >= 1.4x, the thread's
    CPU time, best of interleaved rounds (a busy machine slows both alike)."""
    from service.ros2.synthetic import write_ramp_bag

    path = tmp_path / "one.mcap"
    write_ramp_bag(path, duration_s=0.1, beams=128, columns=1024, camera=False)
    with Bag(path) as bag:
        r = bag.reader
        conn = next(c for c in r.connections if c.msgtype == POINTCLOUD2)
        raw = next(iter(r.messages(connections=[conn])))[2]
        view = memoryview(raw)
        best = {"ours": np.inf, "rosbags": np.inf}
        for _ in range(15):
            for name, fn in (
                ("ours", lambda: pointcloud2_from_cdr(raw)),
                ("rosbags", lambda: r.deserialize(view, conn.msgtype)),
            ):
                t0 = time.thread_time()
                for _ in range(40):
                    fn()
                best[name] = min(best[name], time.thread_time() - t0)
    ratio = best["rosbags"] / best["ours"]
    assert ratio >= 1.4, f"the CDR view is only {ratio:.2f}x rosbags ({best})"
