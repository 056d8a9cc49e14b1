"""``view_messages`` yields what rosbags' ``AnyReader.messages`` yields, as views.

The reference is rosbags itself, reading the same real bags (written by rosbags
through :mod:`service.ros2.synthetic`): the same connections, log times, order
and bytes, for every topic subset and time window tried; the same error on a
corrupt chunk. It stands in for ``rosbags/rosbag2/storage_mcap.py``'s
``msgsrc`` and ``McapReader.messages`` (chunks opened in time order by a merge
on (log time, chunk offset), messages sorted by log time within a chunk) and
``DirectoryReader.messages`` (files one after the other).
"""

from __future__ import annotations

import itertools
import struct
from pathlib import Path
from typing import Any

import pytest
from ros2_bags import write_bag

from service.ros2.bag import Bag
from service.ros2.mcap_views import view_messages


def _both(
    bag: Bag, topics: set[str] | None, start: int | None, stop: int | None
) -> tuple[list[Any], list[Any]]:
    conns = [c for c in bag.reader.connections if topics is None or c.topic in topics]
    it = view_messages(bag.reader, conns, start, stop)
    assert it is not None
    got = [(c.id, c.topic, t, type(d).__name__, bytes(d)) for c, t, d in it]
    want = [
        (c.id, c.topic, t, "memoryview", bytes(d))
        for c, t, d in bag.reader.messages(connections=conns, start=start, stop=stop)
    ]
    return got, want


@pytest.mark.parametrize("storage", ["mcap", "mcap-dir"])
@pytest.mark.parametrize("compress", [False, True])
def test_views_are_rosbags_messages_in_rosbags_order(
    tmp_path: Path, storage: str, compress: bool
) -> None:
    # 64 x 512 clouds of 1.5 MB: rosbags closes a chunk after each (its chunks are
    # ~1 MB), the camera and TF messages fall in between: a merge over many chunks.
    sb = write_bag(
        tmp_path, storage, duration_s=1.0, beams=64, columns=512, compress=compress,  # type: ignore[arg-type]
        extra_topics=True,
    )  # fmt: skip
    with Bag(sb.path) as bag:
        t0, t1 = bag.start_ns, bag.end_ns
        topics = {c.topic for c in bag.reader.connections}
        assert len(topics) >= 6  # clouds, camera, TF, strings: several channels a chunk
        mid = (t0 + t1) // 2
        cases = [
            (None, None, None),
            ({"/tf", "/tf_static"}, None, None),
            ({"/ouster/points", "/lidar/second"}, mid, None),
            (None, t0 + 1, mid),
            (None, mid, mid + 1),  # at most the messages logged at one instant
            ({"/diagnostics_text"}, None, None),
        ]
        for topics_, start, stop in cases:
            got, want = _both(bag, topics_, start, stop)
            assert got == want, (topics_, start, stop)
        everything, _ = _both(bag, None, None, None)
        assert len(everything) > 40
        # several chunks, or the merge across them was never exercised
        storages = getattr(
            bag.reader.readers[0].storage, "storages", [bag.reader.readers[0].storage]
        )
        assert sum(len(s.chunks) for s in storages) > 3


def test_a_corrupt_chunk_is_refused_as_rosbags_refuses_it(tmp_path: Path) -> None:
    from rosbags.rosbag2.errors import ReaderError

    sb = write_bag(tmp_path, "mcap", duration_s=0.5, beams=16, columns=64)
    with Bag(sb.path) as bag:
        chunk = bag.reader.readers[0].storage.chunks[0]
    raw = bytearray(Path(sb.path).read_bytes())
    at = chunk.chunk_start_offset + 9 + 24
    crc = struct.unpack_from("<I", raw, at)[0]
    if crc == 0:  # rosbags writes no CRC: give the chunk a wrong one
        struct.pack_into("<I", raw, at, 0xDEADBEEF)
    else:
        raw[chunk.chunk_start_offset + 9 + 40 + len(chunk.compression) + 20] ^= 0xFF
    Path(sb.path).write_bytes(bytes(raw))
    with Bag(sb.path) as bag:
        conns = list(bag.reader.connections)
        with pytest.raises(ReaderError, match="Chunk checksum mismatch") as ours:
            list(view_messages(bag.reader, conns, None, None))  # type: ignore[arg-type]
        with pytest.raises(ReaderError, match="Chunk checksum mismatch") as theirs:
            list(bag.reader.messages(connections=conns))
        assert str(ours.value) == str(theirs.value)


def test_a_truncated_file_raises_a_reader_error_not_a_struct_error(tmp_path: Path) -> None:
    from rosbags.rosbag2.errors import ReaderError

    sb = write_bag(tmp_path, "mcap", duration_s=0.5, beams=16, columns=64)
    with Bag(sb.path) as bag:
        conns = list(bag.reader.connections)
        last = bag.reader.readers[0].storage.chunks[-1]
        # Cut the file inside the last chunk; the summary was read at open.
        with Path(sb.path).open("r+b") as f:
            f.truncate(last.chunk_start_offset + 100)
        with pytest.raises(ReaderError, match="Truncated"):
            list(view_messages(bag.reader, conns, None, None))  # type: ignore[arg-type]


@pytest.mark.parametrize("storage", ["sqlite3", "ros1"])
def test_other_storages_are_left_to_rosbags(tmp_path: Path, storage: str) -> None:
    sb = write_bag(tmp_path, storage, duration_s=0.3, beams=8, columns=32, camera=False)  # type: ignore[arg-type]
    with Bag(sb.path) as bag:
        assert view_messages(bag.reader, list(bag.reader.connections), None, None) is None


def test_the_bag_mapper_reads_views_and_maps_the_same(tmp_path: Path) -> None:
    # Bag.events with cloud_views (the bag mapper's) takes the views; without, rosbags.
    sb = write_bag(tmp_path, "mcap", duration_s=1.0, beams=16, columns=64)
    with Bag(sb.path) as bag:
        choice = bag.choose()
        fast = [
            (e.topic, e.log_ns, type(e.raw).__name__, bytes(e.raw))
            for e in bag.events(choice, cloud_views=True)
        ]
        slow = [(e.topic, e.log_ns, bytes(e.raw)) for e in bag.events(choice, cloud_views=False)]
    assert [(a, b, d) for a, b, _, d in fast] == slow
    assert {k for _, _, k, _ in fast} == {"memoryview"}


def test_chunks_that_overlap_in_time_merge_as_rosbags_merges_them(tmp_path: Path) -> None:
    # Written out of time order: 1.2 MB strings close a chunk each, so the chunks'
    # time ranges overlap and interleave, and ties at one instant span chunks.
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    String = store.types["std_msgs/msg/String"]
    path = tmp_path / "overlap"
    big_t = [50, 10, 30, 30, 70, 20]
    small_t = [20, 40, 0, 30, 60, 10, 30]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        big = w.add_connection("/big", String.__msgtype__, typestore=store)
        small = w.add_connection("/small", String.__msgtype__, typestore=store)
        for k in range(max(len(big_t), len(small_t))):
            if k < len(small_t):
                w.write(
                    small, small_t[k], store.serialize_cdr(String(data=f"s{k}"), String.__msgtype__)
                )
            if k < len(big_t):
                text = f"b{k}" + "x" * 1_200_000
                w.write(big, big_t[k], store.serialize_cdr(String(data=text), String.__msgtype__))
    with Bag(path) as bag:
        storages = bag.reader.readers[0].storage.storages
        chunks = sorted(
            (c.message_start_time, c.message_end_time) for s in storages for c in s.chunks
        )
        assert len(chunks) >= 4
        assert any(a[1] > b[0] for a, b in itertools.pairwise(chunks))  # overlap
        for topics, start, stop in ((None, None, None), ({"/small"}, None, None), (None, 20, 40)):
            got, want = _both(bag, topics, start, stop)
            assert got == want, (topics, start, stop)
        got, _ = _both(bag, None, None, None)
        assert [t for _, _, t, _, _ in got] == sorted(big_t + small_t)
