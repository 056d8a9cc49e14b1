"""Nav2 sees every update: the StaticLayer model fed by the bridge's live stream.

Our side: a real map stream (``GridStream``, as the service publishes) and
the bridge on one bus, a client of a Zenoh router on loopback. Nav2's side:
another Zenoh session subscribing to the rmw_zenoh keys as rmw_zenoh does
(a TRANSIENT_LOCAL advanced subscriber for the map, a plain one for the
updates), decoding the CDR with rosbags and handing each message to
:mod:`tests.ros2.nav2_static_layer`, the StaticLayer and update cycle as
navigation2 (jazzy) writes them, running on its own threads at 5 Hz (Nav2's
default ``update_frequency``).

The map changes every 50 ms (four updates per cycle), each change in a
block of its own with a value of its own, and the bridge sends full grids
at 1 Hz. For every change we take the time from its publication to the
first costmap cycle that shows it (or a later value): the model's lag.
Nav2 applies a full grid one cycle after it arrives and the updates that
come in between are overwritten by it, so without the bridge's resend a
change can wait for the next full grid (~1 s); with it, at most
``resend_s`` + one cycle.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import zenoh
import zenoh.ext
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from schemas.grid import GridSpec
from service.pipelines.streams import GridStream
from service.ros2.bridge import Ros2Bridge, Ros2Options
from service.runtime.bus import Bus, BusConfig
from service.runtime.keys import Keys
from tests.conftest import eventually, free_tcp_port
from tests.ros2.nav2_static_layer import Costmap2DROS, Params, interpret
from tests.ros2.test_ros2_out import OCC, UPD, UPDATE_MSG, zconfig
from workers.grid import Window

# It times the costmap's lag behind the stream: alone, after the parallel tier.
pytestmark = pytest.mark.serial

CYCLE_HZ = 5.0  # costmap_2d_ros.cpp: update_frequency defaults to 5.0
BLOCK = 5  # cells: each change writes one BLOCK x BLOCK block of its own
SIDE = 10  # blocks per side: a 50 x 50 grid, up to 100 changes
CHANGE_S = 0.05


@pytest.fixture
def router() -> Iterator[str]:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = zenoh.open(zconfig("router", listen=(ep,)))
    try:
        yield ep
    finally:
        session.close()  # type: ignore[no-untyped-call]


class Nav2Side:
    """A costmap node on rmw_zenoh: its two subscriptions feed the StaticLayer model."""

    def __init__(self, ep: str, params: Params) -> None:
        self.store = get_typestore(Stores.ROS2_JAZZY)
        self.store.register(get_types_from_msg(UPDATE_MSG, UPD))
        self.lock = threading.Lock()
        self.cycles: list[tuple[float, np.ndarray]] = []
        self.arrivals: list[float] = []
        self.node = Costmap2DROS(params, on_cycle=self._cycle)
        self.session = zenoh.open(zconfig("client", connect=(ep,)))
        grid_key = (
            f"0/traversability/nav_msgs::msg::dds_::OccupancyGrid_/{self.store.hash_rihs01(OCC)}"
        )
        upd_key = (
            "0/traversability_updates/map_msgs::msg::dds_::OccupancyGridUpdate_/"
            f"{self.store.hash_rihs01(UPD)}"
        )
        self._decl = [
            # static_layer.cpp onInitialize: transient local, reliable, keep_last 1.
            zenoh.ext.declare_advanced_subscriber(
                self.session,
                grid_key,
                self._on(OCC, self.node.deliver_map),
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1),
                recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
                subscriber_detection=True,
            ),
            self.session.declare_subscriber(upd_key, self._on(UPD, self.node.deliver_update)),
        ]
        self.node.start()

    def _on(self, msgtype: str, deliver: Any) -> Any:
        def cb(s: zenoh.Sample) -> None:  # rmw_zenoh: deserialised by the executor, here at once
            with self.lock:
                self.arrivals.append(time.monotonic())
            deliver(self.store.deserialize_cdr(s.payload.to_bytes(), msgtype))

        return cb

    def _cycle(self, t: float, master: np.ndarray) -> None:
        with self.lock:
            self.cycles.append((t, master))

    def close(self) -> None:
        self.node.stop()
        for d in reversed(self._decl):
            d.undeclare()
        self.session.close()  # type: ignore[no-untyped-call]


def _lags(
    changes: list[tuple[float, Window]], cycles: list[tuple[float, np.ndarray]], p: Params
) -> list[float]:
    """Seconds from each change to the first cycle whose costmap shows it (inf: never)."""
    # Change k writes value k + 1 to its block; the costmap shows interpret(k + 1).
    cost_to_version = {int(interpret(np.array([k + 1], np.int8), p)[0]): k for k in range(100)}
    lags = []
    for k, (t_k, w) in enumerate(changes):
        lag = float("inf")
        for t_c, master in cycles:
            if t_c < t_k:
                continue
            block = master[w.slices]
            versions = np.vectorize(lambda c: cost_to_version.get(int(c), -1))(block)
            if (versions >= k).all():
                lag = t_c - t_k
                break
        lags.append(lag)
    return lags


async def _drive(router: str, resend_s: float, n_changes: int) -> dict[str, Any]:
    keys = Keys()
    spec = GridSpec(
        origin_x=-5.0, origin_y=-5.0, resolution=0.2, width=SIDE * BLOCK, height=SIDE * BLOCK
    )
    params = Params(trinary_costmap=False, update_frequency=CYCLE_HZ)
    nav2 = Nav2Side(router, params)
    changes: list[tuple[float, Window]] = []
    try:
        async with Bus.open(
            BusConfig(mode="client", connect=(router,), shared_memory=False)
        ) as bus:
            opts = Ros2Options(full_hz=1.0, ingest=False, resend_s=resend_s)
            bridge = Ros2Bridge(bus, keys, opts)
            stop = asyncio.Event()
            task = asyncio.create_task(bridge.run(stop))
            stream = GridStream(bus, keys.map_traversability, full_hz=1.0)
            await asyncio.sleep(0.3)  # the bridge's map subscription meets the stream
            occ = np.zeros(spec.shape, np.int8)
            kinds = {"occupancy": "occupancy"}
            stream.publish(spec, {"occupancy": occ}, kinds, Window.full(spec.shape), stamp_ns=1)
            assert await eventually(lambda: nav2.node.costmap.layer.map_received, timeout_s=3.0)
            for k in range(n_changes):
                bi, bj = divmod(k, SIDE)
                w = Window(bi * BLOCK, (bi + 1) * BLOCK, bj * BLOCK, (bj + 1) * BLOCK)
                occ[w.slices] = k + 1
                stream.publish(spec, {"occupancy": occ}, kinds, w, stamp_ns=2 + k)
                changes.append((time.monotonic(), w))
                await asyncio.sleep(CHANGE_S)
            t_last = changes[-1][0]
            want = interpret(occ, params)

            def settled() -> bool:
                with nav2.lock:
                    return bool(nav2.cycles) and np.array_equal(nav2.cycles[-1][1], want)

            await eventually(settled, timeout_s=2.5)
            await asyncio.sleep(2.0 / CYCLE_HZ)  # and it stays so
            stats = bridge.counters()
            stop.set()
            await task
    finally:
        nav2.close()
    with nav2.lock:
        cycles, arrivals = list(nav2.cycles), list(nav2.arrivals)
    lags = _lags(changes, cycles, params)
    settle = next(
        (t - t_last for t, m in cycles if t >= t_last and np.array_equal(m, want)), float("inf")
    )
    last_msg = max(arrivals)
    first_after = next((t for t, _ in cycles if t > last_msg), float("inf"))
    return {
        "lags": lags,
        "settle_s": settle,
        "final_equal": np.array_equal(cycles[-1][1], want),
        "equal_one_cycle_after_last_msg": first_after - last_msg <= 1.0 / CYCLE_HZ + 0.05
        and any(t == first_after and np.array_equal(m, want) for t, m in cycles),
        "stats": stats,
        "layer": nav2.node.costmap.layer,
        "duration_s": changes[-1][0] - changes[0][0],
        "cycles": len(cycles),
    }


def _report(label: str, r: dict[str, Any]) -> None:
    lags = np.array(r["lags"])
    cycle = 1.0 / CYCLE_HZ
    print(
        f"{label}: max lag {lags.max():.3f} s ({lags.max() / cycle:.1f} cycles), "
        f"p50 {np.median(lags):.3f} s, changes later than 2 cycles: {(lags > 2 * cycle).sum()}, "
        f"settle {r['settle_s']:.3f} s ({r['settle_s'] / cycle:.1f} cycles), "
        f"grids {r['stats'].get('ros2_grids')}, updates {r['stats'].get('ros2_updates')}, "
        f"resends {r['stats'].get('ros2_resends', 0)}, cycles {r['cycles']}"
    )


async def test_nav2_costmap_has_every_change_within_resend_plus_one_cycle(router: str) -> None:
    resend_s = 0.25
    r = await _drive(router, resend_s, n_changes=60)
    _report("resend 0.25 s", r)
    cycle = 1.0 / CYCLE_HZ
    layer = r["layer"]
    # Full grids did arrive between cycles and were buffered (the case this is about).
    assert layer.buffered_maps >= 2
    assert layer.ignored_updates == 0
    assert layer.rejected_maps == 0
    # Every change is in the costmap within resend_s + one cycle (+ 0.1 s for delivery).
    lags = np.array(r["lags"])
    assert np.isfinite(lags).all()
    assert lags.max() <= resend_s + cycle + 0.1, lags.round(3)
    # The stream is what the issue says: updates every cycle, full grids at 1 Hz.
    assert r["stats"]["ros2_updates"] >= 60
    assert r["stats"]["ros2_grids"] >= int(r["duration_s"])  # 1 Hz, plus the first
    assert r["stats"]["ros2_grids"] <= int(r["duration_s"]) + 3
    assert r["stats"]["ros2_resends"] >= 2
    # It settles: equal to the service's grid in the cycle after the last message.
    assert r["final_equal"]
    assert r["equal_one_cycle_after_last_msg"]
    assert r["settle_s"] <= resend_s + cycle + 0.1


@pytest.mark.slow
async def test_without_the_resend_changes_wait_for_the_next_full_grid(router: str) -> None:
    """Today's stream (resend off): updates sent before Nav2 applies a full grid are lost.

    The loss is up to chance (a change must fall between a full grid's
    arrival and the next cycle: 3 in 4 per grid here), so four grids.
    """
    r = await _drive(router, 0.0, n_changes=90)
    _report("resend off", r)
    lags = np.array(r["lags"])
    assert lags.max() > 0.25 + 0.2 + 0.1, lags.round(3)
    assert r["final_equal"]  # the next full grid repairs it


def test_resend_s_is_checked() -> None:
    with pytest.raises(ValueError, match="resend_s must be >= 0 s"):
        Ros2Options(resend_s=-0.1)
    assert Ros2Options().resend_s == 0.25  # > Nav2's default cycle (0.2 s) + latency
