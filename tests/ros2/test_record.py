"""``--record``: the files re-open with rosbags and with the mcap reader."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.interfaces import QosDurability

from schemas.grid import GridSpec
from schemas.messages import GridMap
from schemas.windows import crop_window
from service.pipelines.streams import GridStream
from service.ros2.msgdefs import typestore
from service.ros2.record import GridRecorder, RecordError, foxglove_path
from service.runtime.bus import Bus, BusConfig
from service.runtime.keys import Keys
from workers.grid import Window

SPEC = GridSpec(origin_x=-2.0, origin_y=1.0, resolution=0.5, width=12, height=8)
T0 = 1_700_000_000_000_000_000


def trav(seq: int, occ: np.ndarray, window: tuple[int, int, int, int] | None = None) -> GridMap:
    return GridMap(
        stamp_ns=T0 + seq * 10**8, spec=SPEC, layers={"occupancy": occ.copy()},
        kinds={"occupancy": "occupancy"}, seq=seq, window=window,
    )  # fmt: skip


def slope(seq: int) -> GridMap:
    a = np.full(SPEC.shape, np.radians(9.0), np.float32)
    a[0, 0] = np.nan
    return GridMap(
        stamp_ns=T0 + seq * 10**8, spec=SPEC, layers={"alpha": a}, kinds={"alpha": "angle_rad"},
        seq=seq,
    )  # fmt: skip


def test_recording_reopens_with_rosbags_and_mcap(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    rng = np.random.default_rng(0)
    occ = rng.integers(-1, 101, SPEC.shape).astype(np.int8)
    with GridRecorder(out) as rec:
        rec.write("traversability", trav(1, occ))
        rec.write("slope", slope(1))
        for n in range(2, 6):
            w = (n - 2, n, 1, 4 + n)
            occ[w[0] : w[1], w[2] : w[3]] = n * 10
            rec.write("traversability", crop_window(trav(n, occ, w)))
        rec.write("traversability", trav(6, occ))
    assert out.exists()
    assert foxglove_path(out).exists()
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # no partial folder left

    # rosbags: every ROS 2 topic, CDR decodes, updates on the first grid give the last.
    with AnyReader([out]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics["/traversability"] == "nav_msgs/msg/OccupancyGrid"
        assert topics["/traversability_updates"] == "map_msgs/msg/OccupancyGridUpdate"
        assert topics["/traversability/slope"] == "nav_msgs/msg/OccupancyGrid"
        latched = next(c for c in reader.connections if c.topic == "/traversability")
        # ros2 bag play re-publishes it latched, as the bridge does.
        assert latched.ext.offered_qos_profiles[0].durability == QosDurability.TRANSIENT_LOCAL
        grids, updates, slopes = [], [], []
        for c, t, raw in reader.messages():
            m = reader.deserialize(raw, c.msgtype)
            {"/traversability": grids, "/traversability_updates": updates,
             "/traversability/slope": slopes}.get(c.topic, []).append((t, m))  # fmt: skip
    assert [len(grids), len(updates), len(slopes)] == [2, 4, 1]
    cells = grids[0][1].data.reshape(SPEC.shape).copy()
    for _, u in updates:
        cells[u.y : u.y + u.height, u.x : u.x + u.width] = u.data.reshape(u.height, u.width)
    np.testing.assert_array_equal(cells, occ)
    np.testing.assert_array_equal(grids[-1][1].data.reshape(SPEC.shape), occ)
    assert grids[0][0] == T0 + 10**8  # logged at the grid's stamp
    s = slopes[0][1].data.reshape(SPEC.shape)
    assert s[0, 0] == -1
    assert s[1, 1] == 10  # 9 degrees at 0.9 degrees per unit

    # mcap: the ROS file is profile ros2 with ros2msg schemas; the Foxglove file has Grids.
    with out.open("rb") as f:
        r = make_reader(f)
        assert r.get_header().profile == "ros2"
        assert {s.encoding for s in r.get_summary().schemas.values()} == {"ros2msg"}
    with foxglove_path(out).open("rb") as f:
        r = make_reader(f)
        seen: dict[str, list[bytes]] = {}
        for schema, channel, message in r.iter_messages():
            seen.setdefault(f"{channel.topic} {schema.name}", []).append(message.data)
    assert len(seen["/foxglove/traversability foxglove.Grid"]) == 2
    assert len(seen["/foxglove/slope foxglove.Grid"]) == 1
    assert len(seen["/traversability nav_msgs/msg/OccupancyGrid"]) == 2
    last = seen["/traversability nav_msgs/msg/OccupancyGrid"][-1]
    m = typestore().deserialize_cdr(last, "nav_msgs/msg/OccupancyGrid")
    np.testing.assert_array_equal(m.data.reshape(SPEC.shape), occ)
    # The foxglove.Grid carries the cells as int8 bytes (protobuf field "data").
    assert occ.tobytes() in seen["/foxglove/traversability foxglove.Grid"][-1]


def test_an_existing_recording_is_not_overwritten(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    out.write_bytes(b"keep")
    with pytest.raises(RecordError, match="exists already"):
        GridRecorder(out).open()
    with pytest.raises(RecordError, match=r"\.mcap"):
        GridRecorder(tmp_path / "run.bag")
    assert out.read_bytes() == b"keep"


async def test_recording_a_running_stream(tmp_path: Path, zenoh_config: BusConfig) -> None:
    out = tmp_path / "live.mcap"
    keys = Keys()
    async with Bus.open(zenoh_config) as bus:
        rec = GridRecorder(out).open()
        stop = asyncio.Event()
        task = asyncio.create_task(rec.run(bus, keys, stop))
        await asyncio.sleep(0.3)
        stream = GridStream(bus, keys.map_traversability, full_hz=1.0)
        occ = np.zeros(SPEC.shape, np.int8)
        kinds = {"occupancy": "occupancy"}
        for n in range(6):
            w = Window(n, n + 1, 0, 3) if n else Window.full(SPEC.shape)
            occ[w.slices] = n
            stream.publish(SPEC, {"occupancy": occ}, kinds, w, stamp_ns=T0 + n)
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.3)
        stop.set()
        await task
    assert rec.counts["traversability"] == 1
    assert rec.counts["traversability_updates"] == 5
    with AnyReader([out]) as reader:
        n = sum(1 for _ in reader.messages())
    assert n == 6
