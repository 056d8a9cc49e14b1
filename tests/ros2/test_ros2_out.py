"""The bridge's output seen by an independent ROS 2-style subscriber, through a router.

The subscriber is built from eclipse-zenoh and rosbags only (nothing of
``service.ros2``): it computes the key and the type hash itself, watches
``@ros2_lv`` liveliness tokens, checks the 33-byte attachments and decodes
the CDR with rosbags. Our side is a real map stream (``GridStream``) and the
bridge on one bus, a client of a Python router on loopback, as a ROS 2
robot's ``rmw_zenohd`` would be.
"""

from __future__ import annotations

import asyncio
import json
import struct
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import xxhash
import zenoh
import zenoh.ext
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from schemas.grid import GridSpec
from service.pipelines.streams import GridStream
from service.ros2.bridge import Ros2Bridge, Ros2Options
from service.runtime.bus import Bus, BusConfig
from service.runtime.keys import Keys
from tests.conftest import eventually, free_tcp_port
from workers.grid import Window

OCC = "nav_msgs/msg/OccupancyGrid"
UPD = "map_msgs/msg/OccupancyGridUpdate"
UPDATE_MSG = "std_msgs/Header header\nint32 x\nint32 y\nuint32 width\nuint32 height\nint8[] data\n"


def zconfig(mode: str, *, listen: tuple[str, ...] = (), connect: tuple[str, ...] = ()) -> Any:
    cfg = zenoh.Config()
    for k, v in {
        "mode": mode,
        "listen/endpoints": list(listen),
        "connect/endpoints": list(connect),
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "transport/shared_memory/enabled": False,
    }.items():
        cfg.insert_json5(k, json.dumps(v))
    return cfg


@pytest.fixture
def router() -> Iterator[str]:
    """A Zenoh router on loopback (as rmw_zenohd or ``travmap router``); yields its endpoint."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = zenoh.open(zconfig("router", listen=(ep,)))
    try:
        yield ep
    finally:
        session.close()  # type: ignore[no-untyped-call]


@pytest.fixture
def store() -> Any:
    s = get_typestore(Stores.ROS2_JAZZY)
    s.register(get_types_from_msg(UPDATE_MSG, UPD))
    return s


class RosSide:
    """An independent subscriber: tokens, grids and updates with their attachments."""

    def __init__(self, ep: str, store: Any) -> None:
        self.store = store
        self.session = zenoh.open(zconfig("client", connect=(ep,)))
        self.lock = threading.Lock()
        self.tokens: set[str] = set()
        self.grids: list[tuple[str, bytes, bytes | None]] = []
        self.updates: list[tuple[str, bytes, bytes | None]] = []
        self.grid_key = (
            f"0/traversability/nav_msgs::msg::dds_::OccupancyGrid_/{store.hash_rihs01(OCC)}"
        )
        self.update_key = (
            f"0/traversability_updates/map_msgs::msg::dds_::OccupancyGridUpdate_/"
            f"{store.hash_rihs01(UPD)}"
        )
        self._decl = [
            self.session.liveliness().declare_subscriber(
                "@ros2_lv/0/**", self._token, history=True
            ),
            self.session.declare_subscriber(self.grid_key, self._into(self.grids)),
            self.session.declare_subscriber(self.update_key, self._into(self.updates)),
        ]

    def _token(self, s: zenoh.Sample) -> None:
        with self.lock:
            (self.tokens.add if s.kind == zenoh.SampleKind.PUT else self.tokens.discard)(
                str(s.key_expr)
            )

    def _into(self, out: list[tuple[str, bytes, bytes | None]]) -> Any:
        def cb(s: zenoh.Sample) -> None:
            att = None if s.attachment is None else s.attachment.to_bytes()
            with self.lock:
                out.append((str(s.key_expr), s.payload.to_bytes(), att))

        return cb

    def close(self) -> None:
        for d in reversed(self._decl):
            d.undeclare()
        self.session.close()  # type: ignore[no-untyped-call]


def parse_attachment(att: bytes | None) -> tuple[int, int, bytes]:
    assert att is not None
    assert len(att) == 33
    seq, stamp, n = struct.unpack_from("<qqB", att)
    assert n == 16
    return seq, stamp, att[17:]


async def produce(stream: GridStream, spec: GridSpec, steps: int, seed: int = 0) -> np.ndarray:
    """Our map changing in random windows, published as the service does; the final map."""
    rng = np.random.default_rng(seed)
    occ = rng.integers(-1, 101, spec.shape).astype(np.int8)
    mask = np.zeros(spec.shape, bool)
    kinds = {"occupancy": "occupancy", "interpolated": "mask"}
    stream.publish(
        spec, {"occupancy": occ, "interpolated": mask}, kinds, Window.full(spec.shape), stamp_ns=1
    )
    for n in range(steps):
        i0, j0 = int(rng.integers(0, spec.height - 10)), int(rng.integers(0, spec.width - 10))
        w = Window(i0, i0 + int(rng.integers(1, 10)), j0, j0 + int(rng.integers(1, 10)))
        occ[w.slices] = rng.integers(-1, 101, w.shape).astype(np.int8)
        stream.publish(spec, {"occupancy": occ, "interpolated": mask}, kinds, w, stamp_ns=2 + n)
        await asyncio.sleep(0.02)
    return occ.copy()


async def test_an_independent_ros2_subscriber_gets_the_grid_and_its_updates(
    router: str, store: Any
) -> None:
    keys = Keys()
    spec = GridSpec(origin_x=-20.0, origin_y=-10.0, resolution=0.25, width=120, height=80)
    ros = RosSide(router, store)
    try:
        async with Bus.open(
            BusConfig(mode="client", connect=(router,), shared_memory=False)
        ) as bus:
            bridge = Ros2Bridge(bus, keys, Ros2Options(full_hz=5.0, ingest=False))
            stop = asyncio.Event()
            task = asyncio.create_task(bridge.run(stop))
            node_token = f"@ros2_lv/0/{bus.zid}/0/0/NN/%/%/travmap"
            assert await eventually(lambda: node_token in ros.tokens, timeout_s=3.0)
            stream = GridStream(bus, keys.map_traversability, full_hz=2.0)
            await asyncio.sleep(0.3)  # the bridge's map subscription meets the stream
            final = await produce(stream, spec, steps=40)
            # The bridge sends the full grid at 5 Hz when it changed: the last one follows.
            assert await eventually(
                lambda: len(ros.grids) >= 2 and ros.updates != [], timeout_s=3.0
            )
            await asyncio.sleep(0.6)
            with ros.lock:
                tokens, grids, updates = set(ros.tokens), list(ros.grids), list(ros.updates)
            stop.set()
            await task
            # Closing withdraws every token (ros2 node list forgets us).
            assert await eventually(lambda: not ros.tokens, timeout_s=3.0)
    finally:
        ros.close()

    # Discovery: the node and its map publisher, with the QoS Nav2 expects (TRANSIENT_LOCAL, 1).
    map_hash = store.hash_rihs01(OCC)
    pub_tokens = [t for t in tokens if "/MP/%/%/travmap/%traversability/" in t]
    assert len(pub_tokens) == 1, tokens
    assert pub_tokens[0].endswith(
        f"/%traversability/nav_msgs::msg::dds_::OccupancyGrid_/{map_hash}/:1:,1:,:,:,,"
    )
    assert any("/MP/%/%/travmap/%traversability_updates/map_msgs::msg::dds_::" in t for t in tokens)
    assert any("/%traversability%slope/nav_msgs::msg::dds_::OccupancyGrid_/" in t for t in tokens)

    # Grids: exact key, increasing sequence numbers, one gid = XXH3-128 of the token.
    assert {k for k, _, _ in grids} == {ros.grid_key}
    atts = [parse_attachment(a) for _, _, a in grids]
    seqs = [s for s, _, _ in atts]
    assert seqs == sorted(set(seqs))
    assert seqs[0] == 1
    h = xxhash.xxh3_128_intdigest(pub_tokens[0].encode()).to_bytes(16, "little")
    assert {g for _, _, g in atts} == {h}
    assert all(abs(t - time.time_ns()) < 60e9 for _, t, _ in atts)

    msgs = [store.deserialize_cdr(p, OCC) for _, p, _ in grids]
    for m in msgs:
        assert (m.info.width, m.info.height) == (spec.width, spec.height)
        assert m.header.frame_id == "map"
        assert m.info.origin.position.x == spec.origin_x
        assert int(m.data.min()) >= -1
        assert int(m.data.max()) <= 100
    np.testing.assert_array_equal(msgs[-1].data.reshape(spec.shape), final)

    # Updates applied to the first full grid reproduce the latest, cell for cell.
    useqs = [parse_attachment(a)[0] for _, _, a in updates]
    assert useqs == sorted(useqs)
    cells = msgs[0].data.reshape(spec.shape).copy()
    for _, payload, _ in updates:
        u = store.deserialize_cdr(payload, UPD)
        cells[u.y : u.y + u.height, u.x : u.x + u.width] = u.data.reshape(u.height, u.width)
    np.testing.assert_array_equal(cells, final)
    # ... and each costs bytes in proportion to its window.
    for _, payload, _ in updates:
        u = store.deserialize_cdr(payload, UPD)
        assert len(payload) < u.width * u.height + 80
    assert len(grids[-1][1]) > spec.width * spec.height


async def test_a_late_joiner_gets_the_last_grid_at_once(router: str, store: Any) -> None:
    keys = Keys()
    spec = GridSpec(origin_x=0.0, origin_y=0.0, resolution=0.5, width=30, height=20)
    async with Bus.open(BusConfig(mode="client", connect=(router,), shared_memory=False)) as bus:
        bridge = Ros2Bridge(bus, keys, Ros2Options(full_hz=10.0, ingest=False))
        stop = asyncio.Event()
        task = asyncio.create_task(bridge.run(stop))
        await asyncio.sleep(0.3)
        stream = GridStream(bus, keys.map_traversability, full_hz=10.0)
        await asyncio.sleep(0.3)
        final = await produce(stream, spec, steps=5, seed=3)
        await asyncio.sleep(0.5)  # the bridge has sent the last full grid by now

        # A TRANSIENT_LOCAL subscriber joining now, as Nav2's StaticLayer does on rmw_zenoh.
        late = zenoh.open(zconfig("client", connect=(router,)))
        got: list[tuple[float, bytes]] = []
        t0 = time.monotonic()
        key = f"0/traversability/nav_msgs::msg::dds_::OccupancyGrid_/{store.hash_rihs01(OCC)}"
        sub = zenoh.ext.declare_advanced_subscriber(
            late,
            key,
            lambda s: got.append((time.monotonic() - t0, s.payload.to_bytes())),
            history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1),
            recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
            subscriber_detection=True,
        )
        try:
            assert await eventually(lambda: bool(got), timeout_s=2.0)
            first_s, payload = got[0]
            assert first_s < 1.0
            m = store.deserialize_cdr(payload, OCC)
            np.testing.assert_array_equal(m.data.reshape(spec.shape), final)
        finally:
            sub.undeclare()
            late.close()  # type: ignore[no-untyped-call]
            stop.set()
            await task


async def test_namespace_domain_and_the_ros2dds_key_style(router: str, store: Any) -> None:
    """zenoh-bridge-ros2dds style: key = topic without its slash, raw CDR, no attachment."""
    keys = Keys()
    spec = GridSpec(origin_x=0.0, origin_y=0.0, resolution=0.5, width=8, height=6)
    raw = zenoh.open(zconfig("client", connect=(router,)))
    got: list[tuple[str, bytes, bytes | None]] = []
    tokens: list[str] = []
    decl = [
        raw.declare_subscriber(
            "robot1/**",
            lambda s: got.append(
                (
                    str(s.key_expr),
                    s.payload.to_bytes(),
                    None if s.attachment is None else s.attachment.to_bytes(),
                )
            ),
        ),
        raw.liveliness().declare_subscriber(
            "@ros2_lv/**", lambda s: tokens.append(str(s.key_expr))
        ),
    ]
    try:
        async with Bus.open(
            BusConfig(mode="client", connect=(router,), shared_memory=False)
        ) as bus:
            opts = Ros2Options(
                namespace="robot1", topic="traversability", domain=7, style="ros2dds", ingest=False
            )
            bridge = Ros2Bridge(bus, keys, opts)
            stop = asyncio.Event()
            task = asyncio.create_task(bridge.run(stop))
            assert bridge.topic_of(keys.map_traversability) == "/robot1/traversability"
            await asyncio.sleep(0.3)
            stream = GridStream(bus, keys.map_traversability, full_hz=10.0)
            await asyncio.sleep(0.3)
            await produce(stream, spec, steps=0)
            assert await eventually(lambda: bool(got), timeout_s=3.0)
            stop.set()
            await task
    finally:
        for d in decl:
            d.undeclare()
        raw.close()  # type: ignore[no-untyped-call]
    key, payload, att = got[0]
    assert key == "robot1/traversability"
    assert att is None
    assert store.deserialize_cdr(payload, OCC).info.width == 8
    assert tokens == []  # the ros2dds bridge discovers over DDS, not through tokens


async def test_grid_map_with_every_layer(router: str) -> None:
    """--ros-grid-map: grid_map_msgs/GridMap on <topic>/grid_map, traversability and slope."""
    from service.ros2.msgdefs import GRID_MAP, type_hash, typestore

    keys = Keys()
    spec = GridSpec(origin_x=0.0, origin_y=0.0, resolution=0.5, width=8, height=6)
    raw = zenoh.open(zconfig("client", connect=(router,)))
    got: list[bytes] = []
    key = f"0/traversability/grid_map/grid_map_msgs::msg::dds_::GridMap_/{type_hash(GRID_MAP)}"
    sub = raw.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))
    try:
        async with Bus.open(
            BusConfig(mode="client", connect=(router,), shared_memory=False)
        ) as bus:
            bridge = Ros2Bridge(bus, keys, Ros2Options(grid_map=True, full_hz=10.0, ingest=False))
            stop = asyncio.Event()
            task = asyncio.create_task(bridge.run(stop))
            await asyncio.sleep(0.3)
            trav = GridStream(bus, keys.map_traversability, full_hz=10.0)
            slope = GridStream(bus, keys.map_slope, full_hz=10.0)
            await asyncio.sleep(0.3)
            occ = await produce(trav, spec, steps=0)
            alpha = np.full(spec.shape, 0.2, np.float32)
            slope.publish(
                spec, {"alpha": alpha}, {"alpha": "angle_rad"}, Window.full(spec.shape), stamp_ns=3
            )
            assert await eventually(
                lambda: any(b"alpha" in g for g in got) and bool(got), timeout_s=3.0
            )
            stop.set()
            await task
    finally:
        sub.undeclare()
        raw.close()  # type: ignore[no-untyped-call]
    msg = typestore().deserialize_cdr(next(g for g in got if b"alpha" in g), GRID_MAP)
    assert set(msg.layers) >= {"occupancy", "interpolated", "alpha"}
    layer = msg.data[msg.layers.index("occupancy")].data.reshape(6, 8)[::-1, ::-1]
    expect = np.where(occ < 0, np.nan, occ).astype(np.float32)
    np.testing.assert_array_equal(layer, expect)
