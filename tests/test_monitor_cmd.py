"""``travmap monitor`` and ``travmap explain`` against test doubles of the service on loopback.

The doubles publish a hand-made GridMap and Health, or answer map/explain,
on a real Zenoh session (the ``bus`` fixture); the commands connect to it as
they would to a service. The service's own end-to-end tests live in
tests/integration.
"""

from __future__ import annotations

import asyncio
import io
import json
import sys
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import eventually
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from schemas.codec import encode
from schemas.grid import GridSpec
from schemas.messages import CellExplanationMsg, CellQuery, GridMap, Health
from service.cli.explain import DISCOVERY_S, format_explanation, run_explain
from service.cli.monitor import (
    MonitorOptions,
    MonitorState,
    counter_rates,
    format_status,
    run_monitor,
    summarize_traversability,
)
from service.runtime.bus import Bus, BusConfig, Query, Sample
from service.runtime.keys import Keys

REPO = Path(__file__).resolve().parents[1]
KEYS = Keys()

# 4 rows x 5 columns. Known: 3 + 4 + 5 + 1 = 13; lethal (100): 3; their sum 410.
OCCUPANCY = np.array(
    [
        [-1, -1, 0, 10, 100],
        [-1, 20, 30, 100, 100],
        [0, 0, 0, 0, 0],
        [-1, -1, -1, -1, 50],
    ],
    dtype=np.int8,
)
# Interpolated: (1, 1) and (3, 4); (0, 0) is flagged but unknown, so it does not count.
INTERPOLATED = np.zeros((4, 5), dtype=bool)
INTERPOLATED[1, 1] = INTERPOLATED[3, 4] = INTERPOLATED[0, 0] = True
SPEC = GridSpec(origin_x=-1.0, origin_y=-2.0, resolution=0.25, width=5, height=4)


def trav_grid(seq: int, occupancy: np.ndarray = OCCUPANCY) -> GridMap:
    return GridMap(
        stamp_ns=1_000 + seq,
        spec=SPEC,
        layers={"occupancy": occupancy, "interpolated": INTERPOLATED},
        kinds={"occupancy": "occupancy", "interpolated": "mask"},
        seq=seq,
    )


def health(n: int, stamp_ns: int) -> Health:
    counters = {
        "scans": 10 * n, "frames_camera": 5 * n, "frames_segmented": 2 * n, "vlm_requests": n // 5,
        "bad_messages": 1, "no_pose": 0, "errors": 0,
        "bus_travmap/robot/sensors/lidar:dropped": 3, "bus_travmap/robot/tf:dropped": 4,
    }  # fmt: skip
    return Health(
        node="travmap",
        stamp_ns=stamp_ns,
        status="ok",
        counters=counters,
        gauges={"u": float("nan")},
    )


def client_of(port: int) -> BusConfig:
    return BusConfig(connect=(f"tcp/127.0.0.1:{port}",), shared_memory=False)


@asynccontextmanager
async def fake_service(bus: Bus, period_s: float = 0.05) -> AsyncIterator[None]:
    """Publish the grid (on all four map topics) and a health report every ``period_s``."""
    pubs = {
        topic: bus.publisher(f"{KEYS.root}/{topic}", congestion="block")
        for topic in ("map/traversability", "map/slope", "map/friction", "map/confidence")
    }
    health_pub = bus.publisher(KEYS.health("travmap"))

    async def loop() -> None:
        n = 0
        while True:
            n += 1
            payload = encode(trav_grid(n))
            for pub in pubs.values():
                pub.put(payload)
            health_pub.put(encode(health(n, time.time_ns())))
            await asyncio.sleep(period_s)

    task = asyncio.create_task(loop())
    try:
        yield
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


# --- the pure parts -----------------------------------------------------------------


def test_summary_counts_known_interpolated_lethal_and_mean_cost() -> None:
    s = summarize_traversability(trav_grid(7))
    assert (s.width, s.height, s.cells, s.resolution, s.seq) == (5, 4, 20, 0.25, 7)
    assert (s.known, s.interpolated, s.lethal) == (13, 2, 3)
    assert s.mean_cost == pytest.approx(410 / 13)
    assert s.known_pct == pytest.approx(65.0)
    assert s.interpolated_pct == pytest.approx(10.0)
    unknown = trav_grid(1, np.full((4, 5), -1, dtype=np.int8))
    assert summarize_traversability(unknown).mean_cost is None


def test_summary_rejects_a_grid_without_occupancy() -> None:
    grid = GridMap(
        stamp_ns=0,
        spec=SPEC,
        layers={"mu": np.ones((4, 5), np.float32)},
        kinds={"mu": "friction_mu"},
    )
    with pytest.raises(ValueError, match="no 'occupancy' layer"):
        summarize_traversability(grid)


def _summary_reference(occ: np.ndarray, interp: np.ndarray) -> tuple[int, int, int, float | None]:
    """Cell by cell, the obvious way."""
    known = interpolated = lethal = total = 0
    for i in range(occ.shape[0]):
        for j in range(occ.shape[1]):
            v = int(occ[i, j])
            if v == -1:
                continue
            known += 1
            total += v
            interpolated += bool(interp[i, j])
            lethal += v >= 100
    return known, interpolated, lethal, (total / known if known else None)


@settings(max_examples=40, deadline=None)
@given(
    occ=hnp.arrays(
        np.int8, hnp.array_shapes(min_dims=2, max_dims=2, max_side=9), elements=st.integers(-1, 100)
    ),
    data=st.data(),
)
def test_summary_matches_the_cell_by_cell_reference(occ: np.ndarray, data: st.DataObject) -> None:
    interp = data.draw(hnp.arrays(np.bool_, occ.shape))
    spec = GridSpec(
        origin_x=0.0, origin_y=0.0, resolution=0.5, width=occ.shape[1], height=occ.shape[0]
    )
    grid = GridMap(
        stamp_ns=0, spec=spec, layers={"occupancy": occ, "interpolated": interp},
        kinds={"occupancy": "occupancy", "interpolated": "mask"},
    )  # fmt: skip
    s = summarize_traversability(grid)
    known, interpolated, lethal, mean = _summary_reference(occ, interp)
    assert (s.known, s.interpolated, s.lethal) == (known, interpolated, lethal)
    assert s.mean_cost == (None if mean is None else pytest.approx(mean))


def test_counter_rates_use_report_stamps_and_refuse_resets() -> None:
    a, b = health(10, 1_000_000_000), health(20, 3_000_000_000)  # 2 s apart
    rates = counter_rates(a, b)
    assert rates == {
        "scans": 50.0,
        "frames_camera": 25.0,
        "frames_segmented": 10.0,
        "vlm_requests": 1.0,
    }
    assert counter_rates(None, b)["scans"] is None
    assert counter_rates(b, a)["scans"] is None  # went backwards: the service restarted


def _sample(key: str, payload: bytes) -> Sample:
    return Sample(key=key, payload=payload, attachment=None, recv_ns=0)


def test_state_counts_unreadable_messages_and_missed_grids() -> None:
    now = [100.0]
    # Missed grids are the ones the monitor's own queue dropped (the service numbers all
    # its map topics with one seq, so a seq gap is no sign of a missed grid).
    state = MonitorState(keys=KEYS, clock=lambda: now[0], dropped_grids=lambda: 3)
    state.on_sample("map/traversability", _sample(KEYS.map_traversability, encode(trav_grid(1))))
    state.on_sample("map/traversability", _sample(KEYS.map_traversability, b"not msgpack"))
    state.on_sample("map/traversability", _sample(KEYS.map_traversability, encode(trav_grid(5))))
    state.on_sample("health", _sample(KEYS.health("travmap"), encode(health(1, 1_000_000_000))))
    state.on_sample("health", _sample(KEYS.health("travmap"), encode(health(3, 2_000_000_000))))
    now[0] = 102.0
    snap = state.tick()
    assert snap["bad_messages"] == {"service": 1, "monitor": 1}
    assert snap["drops"] == {"service_bus": 7, "missed_grids": 3}
    assert snap["map"]["seq"] == 5
    assert snap["health"]["rates"]["scans"] == pytest.approx(20.0)
    assert snap["health"]["gauges"] == {"u": None}  # NaN is not JSON
    assert snap["topics"]["map/traversability"]["hz"] == pytest.approx(1.5)  # 3 in 2 s
    line = format_status(snap)
    for part in ("travmap/robot", "map 5x4@0.25m", "known 65.0%", "interp 10.0%", "lethal 3",
                 "scans 30 20.0/s", "drops 7 bad 1", "missed 3, unreadable 1"):  # fmt: skip
        assert part in line, (part, line)
    json.dumps(snap, allow_nan=False)  # strict JSON


# --- monitor on the bus ---------------------------------------------------------------


async def test_monitor_once_json_from_the_cli(bus: Bus, free_port: int) -> None:
    async with fake_service(bus):
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "service", "monitor", "--once", "--json", "--timeout", "8",
            "--zenoh-connect", f"tcp/127.0.0.1:{free_port}",
            cwd=REPO, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
        )  # fmt: skip
        out, err = await asyncio.wait_for(proc.communicate(), 15.0)
    assert proc.returncode == 0, err.decode()
    snap = json.loads(out.decode().strip().splitlines()[-1])
    m = snap["map"]
    assert (m["width"], m["height"], m["cells"]) == (5, 4, 20)
    assert (m["known"], m["interpolated"], m["lethal"]) == (13, 2, 3)
    assert m["mean_cost"] == pytest.approx(410 / 13)
    h = snap["health"]
    assert h["node"] == "travmap"
    assert h["counters"]["scans"] == 10 * h["counters"]["frames_camera"] // 5
    assert snap["drops"]["service_bus"] == 7


async def test_monitor_once_times_out_naming_what_is_missing(bus: Bus, free_port: int) -> None:
    out, err = io.StringIO(), io.StringIO()
    t0 = time.monotonic()
    rc = await run_monitor(
        client_of(free_port), KEYS, MonitorOptions(once=True, timeout_s=0.5), out=out, err=err
    )
    assert rc == 1
    assert time.monotonic() - t0 < 3.0
    assert out.getvalue() == ""
    msg = err.getvalue()
    assert "no traversability grid on travmap/robot/map/traversability" in msg
    assert "no health report on travmap/robot/health/travmap within 0.5 s" in msg


async def test_monitor_live_prints_a_line_per_interval_and_writes_the_png(
    bus: Bus, free_port: int, tmp_path: Path
) -> None:
    out, png = io.StringIO(), tmp_path / "trav.png"
    stop = asyncio.Event()
    options = MonitorOptions(interval_s=0.2, png=png)
    async with fake_service(bus):
        task = asyncio.create_task(
            run_monitor(client_of(free_port), KEYS, options, out=out, stop=stop)
        )
        # Wait for a line with rates (two health reports), then one more.
        assert await eventually(
            lambda: "scans" in out.getvalue() and "/s" in out.getvalue(), timeout_s=5.0
        )
        n = out.getvalue().count("\n")
        assert await eventually(lambda: out.getvalue().count("\n") > n, timeout_s=2.0)
        stop.set()
        assert await asyncio.wait_for(task, 3.0) == 0
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()  # not a terminal: plain lines, no redraw
    last = lines[-1]
    assert "map 5x4@0.25m known 65.0% interp 10.0%" in last
    assert "drops 7 bad 1" in last
    img = cv2.imread(str(png))
    assert img is not None
    assert img.shape[1] >= 5 * 4  # upscaled 5-column grid plus the legend


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


async def test_monitor_live_redraws_in_place_on_a_terminal(bus: Bus, free_port: int) -> None:
    out, stop = _Terminal(), asyncio.Event()
    async with fake_service(bus):
        task = asyncio.create_task(
            run_monitor(
                client_of(free_port), KEYS, MonitorOptions(interval_s=0.1), out=out, stop=stop
            )
        )
        assert await eventually(lambda: out.getvalue().count("known 65.0%") >= 2, timeout_s=5.0)
        stop.set()
        assert await asyncio.wait_for(task, 3.0) == 0
    text = out.getvalue()
    # Each status overwrites the last ("\r" + clear line); one newline at the very end.
    assert text.count("\r\x1b[2K") >= 2
    assert text.count("\n") == 1
    assert text.endswith("\n")


# --- explain --------------------------------------------------------------------------

EXPLANATION: dict[str, float | str | None] = {
    "i": 2, "j": 3, "x": -0.125, "y": -1.375, "alpha_deg": 12.25, "mu": 0.62,
    "material": "concrete", "confidence": 0.875, "age_s": 1.5, "source": "measured",
    "o_trav": 42.0, "o_slope": 13.6, "o_friction": 41.3,
}  # fmt: skip


def serve_explain(bus: Bus, seen: list[CellQuery]) -> None:
    from schemas.codec import decode

    async def handler(q: Query) -> bytes:
        assert q.payload is not None
        cell = decode(q.payload, CellQuery)
        seen.append(cell)
        if cell.x > 100:
            msg = "cannot explain: point (150, 0) is outside the map"
            raise ValueError(msg)
        return encode(CellExplanationMsg(fields=EXPLANATION))

    bus.queryable(KEYS.map_explain, handler)


async def test_explain_prints_the_answer(bus: Bus, free_port: int) -> None:
    seen: list[CellQuery] = []
    serve_explain(bus, seen)
    out = io.StringIO()
    assert await run_explain(client_of(free_port), KEYS, -0.1, -1.4, out=out) == 0
    assert seen == [CellQuery(x=-0.1, y=-1.4)]
    text = out.getvalue()
    rows = ("i=2 j=3", "source      measured", "O_trav      42.0", "alpha       12.2 deg",
            "mu          0.620", "material    concrete", "O_friction  41.3",
            "confidence  0.875", "age         1.5 s")  # fmt: skip
    for row in rows:
        assert row in text, (row, text)


async def test_explain_json_from_the_cli_with_negative_coordinates(
    bus: Bus, free_port: int
) -> None:
    seen: list[CellQuery] = []
    serve_explain(bus, seen)
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "service", "explain", "-0.1", "-1.4", "--json",
        "--zenoh-connect", f"tcp/127.0.0.1:{free_port}",
        cwd=REPO, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    out, err = await asyncio.wait_for(proc.communicate(), 15.0)
    assert proc.returncode == 0, err.decode()
    assert json.loads(out.decode().strip().splitlines()[-1]) == EXPLANATION
    assert seen == [CellQuery(x=-0.1, y=-1.4)]


async def test_explain_error_reply_exits_1_with_the_reason(bus: Bus, free_port: int) -> None:
    serve_explain(bus, [])
    out, err = io.StringIO(), io.StringIO()
    assert await run_explain(client_of(free_port), KEYS, 150.0, 0.0, out=out, err=err) == 1
    assert out.getvalue() == ""
    assert "could not explain (150, 0)" in err.getvalue()
    assert "outside the map" in err.getvalue()


async def test_explain_without_a_service_exits_1(bus: Bus, free_port: int) -> None:
    err = io.StringIO()
    t0 = time.monotonic()
    assert await run_explain(client_of(free_port), KEYS, 1.0, 2.0, err=err) == 1
    assert time.monotonic() - t0 < DISCOVERY_S + 2.0
    assert "no travmap service answered on travmap/robot/map/explain" in err.getvalue()


def test_explanation_block_shows_unknowns_and_new_fields() -> None:
    fields = dict(EXPLANATION, alpha_deg=None, mu=None, material=None, source="unknown", o_new=3.5)
    text = format_explanation(fields, x=0.0, y=0.0)
    assert "alpha       unknown" in text
    assert "material    unknown" in text
    assert "o_new       3.5" in text
