"""GridStream: windows between full grids, full grids when due, on growth, for late joiners."""

from __future__ import annotations

import asyncio

import numpy as np

from schemas.codec import decode
from schemas.grid import GridSpec
from schemas.messages import GridMap, GridWindow
from schemas.windows import GridAssembler
from service.pipelines.streams import GridStream
from service.runtime.bus import Bus
from service.runtime.keys import Keys
from tests.conftest import eventually
from workers.grid import Window

SPEC = GridSpec(origin_x=0.0, origin_y=0.0, resolution=0.5, width=20, height=10)
KINDS = {"occupancy": "occupancy"}


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


async def test_stream_rules_and_the_wire(bus: Bus, peer_bus: Bus) -> None:
    key = Keys().map_traversability
    sub = peer_bus.subscribe(Keys.stream(key), maxsize=64)
    clock = Clock()
    stream = GridStream(bus, key, full_hz=1.0, clock=clock)
    await eventually(lambda: stream._win.matching, timeout_s=2.0)
    await asyncio.sleep(0.3)
    occ = np.zeros(SPEC.shape, np.int8)
    sent = []

    def put(w: Window, spec: GridSpec = SPEC) -> None:
        occ[w.slices] += 1
        sent.append(stream.publish(spec, {"occupancy": occ}, KINDS, w, stamp_ns=len(sent) + 1))

    put(Window(0, 2, 0, 2))  # first: a full grid
    clock.t = 0.3
    put(Window(1, 3, 4, 6))  # window
    clock.t = 0.6
    stream.mark(Window(5, 6, 0, 1), SPEC)  # held back by a rate cap ...
    put(Window(8, 9, 9, 10))  # ... goes out with the next window: the union
    assert stream.publish(SPEC, {"occupancy": occ}, KINDS, Window.none(), stamp_ns=9) is None
    clock.t = 1.1
    put(Window(2, 3, 2, 3))  # due: full grid, its window the change
    grown = GridSpec(origin_x=-1.0, origin_y=0.0, resolution=0.5, width=22, height=10)
    occ = np.zeros(grown.shape, np.int8)
    clock.t = 1.2
    put(Window(0, 1, 0, 1), grown)  # the map grew: a full grid at once
    kinds = [type(m).__name__ for m in sent]
    assert kinds == ["GridMap", "GridWindow", "GridWindow", "GridMap", "GridMap"]
    assert [m.seq for m in sent] == [1, 2, 3, 4, 5]  # type: ignore[union-attr]
    assert sent[2].window == (5, 9, 0, 10)  # type: ignore[union-attr]
    assert sent[3].window == (2, 3, 2, 3)  # type: ignore[union-attr]
    assert stream.counters()["windows"] == 2

    got: list[GridMap | GridWindow] = []
    asm = GridAssembler()
    while len(got) < 5:
        s = await sub.get()
        msg = decode(s.payload)
        assert isinstance(msg, GridMap | GridWindow)
        assert s.key == (key if isinstance(msg, GridMap) else Keys.window(key))
        got.append(msg)
        asm.push(msg)
    assert [m.seq for m in got] == [1, 2, 3, 4, 5]
    assert asm.grid is not None
    np.testing.assert_array_equal(asm.grid.layers["occupancy"], occ)


async def test_a_late_joiner_with_history_gets_the_last_full_grid(bus: Bus, peer_bus: Bus) -> None:
    key = Keys().map_slope
    stream = GridStream(bus, key, full_hz=1.0)
    a = np.full(SPEC.shape, 0.1, np.float32)
    stream.publish(SPEC, {"alpha": a}, {"alpha": "angle_rad"}, Window.full(SPEC.shape), stamp_ns=1)
    stream.publish(SPEC, {"alpha": a}, {"alpha": "angle_rad"}, Window(0, 1, 0, 1), stamp_ns=2)
    await asyncio.sleep(0.2)
    sub = peer_bus.subscribe(Keys.stream(key), maxsize=8, history=1)
    s = await asyncio.wait_for(sub.get(), 2.0)
    msg = decode(s.payload)
    assert isinstance(msg, GridMap)
    assert msg.seq == 1
