"""``map/plan`` over a real loopback Zenoh session, and ``travmap plan`` asking it live."""

from __future__ import annotations

import asyncio
import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from schemas.grid import GridSpec
from service.cli.plan import PlanError, query_plan
from service.pipelines.planning import Planner, runtime_snapshot
from service.runtime.bus import Bus
from service.runtime.keys import Keys

REPO = Path(__file__).resolve().parents[1]
SPEC = GridSpec(origin_x=0.0, origin_y=0.0, resolution=0.1, width=40, height=30, frame="map")


def _runtime(trav: np.ndarray | None) -> Any:
    """The two things runtime_snapshot reads of a Runtime: the map and its lock."""

    async def in_map(fn: Any) -> Any:
        return await asyncio.to_thread(fn)

    m = SimpleNamespace(spec=None if trav is None else SPEC, layers={"trav": trav})
    return SimpleNamespace(map=m, in_map=in_map)


def _trav() -> np.ndarray:
    """float32 occupancy as the map holds it: NaN unknown; a lethal wall on row 15, cols 0-29."""
    t = np.full((30, 40), 10.4, np.float32)
    t[15, :30] = 100.0
    t[:, 39] = np.nan
    return t


async def _reachable(peer_bus: Bus, key: str) -> None:
    """Wait until a queryable just declared on the other session answers (its declaration
    takes a moment to reach the peer, longer on a loaded machine): any reply will do."""
    deadline = time.monotonic() + 10.0
    while not await peer_bus.get(key, b"{}", timeout_s=0.5):
        assert time.monotonic() < deadline, f"no queryable answered on {key}"
        await asyncio.sleep(0.05)


async def test_map_plan_over_zenoh(bus: Bus, peer_bus: Bus) -> None:
    keys = Keys(robot="r1")
    planner = Planner.for_runtime(_runtime(_trav()))
    Planner.warm_up()  # as the orchestrator does before it declares the queryable
    bus.queryable(keys.map_plan, planner)
    await _reachable(peer_bus, keys.map_plan)
    planner.queries = planner.found = 0  # the probe's bad request is not a plan
    req = {"start": [0.55, 0.55], "goal": [0.55, 2.55], "options": {"radius_m": 0.1}}
    reply = await query_plan(peer_bus, keys, req, timeout_s=3.0)
    assert reply["found"] is True
    assert reply["start_cell"] == [5, 5]
    assert reply["goal_cell"] == [25, 5]
    wp = np.array(reply["waypoints"])
    assert wp[:, 0].max() >= 3.05 - 1e-9  # round the wall's end (column 30 + 1 of radius)
    # the published int8 occupancy: 10.4 rounds to 10, cost 1.2 per metre
    assert reply["worst_cell"]["occupancy"] == 10
    assert reply["cost"] == pytest.approx(1.2 * reply["length_m"], rel=1e-6)
    assert reply["map_cells"] == [30, 40]
    assert reply["planning_ms"] > 0
    # answers with a reason: no path, off the map, unknown goal
    closed = await query_plan(peer_bus, keys, {**req, "options": {"radius_m": 1.2}}, timeout_s=3.0)
    assert (closed["found"], closed["code"]) == (False, "start_blocked")
    walled = _trav()
    walled[15, :] = 100.0
    bus.queryable(Keys(robot="r2").map_plan, Planner.for_runtime(_runtime(walled)))
    await _reachable(peer_bus, Keys(robot="r2").map_plan)
    none = await query_plan(peer_bus, Keys(robot="r2"), req, timeout_s=3.0)
    assert (none["found"], none["code"]) == (False, "no_path")
    off = await query_plan(peer_bus, keys, {**req, "goal": [9.0, 1.0]}, timeout_s=3.0)
    assert off["code"] == "goal_outside"
    unk = await query_plan(peer_bus, keys, {**req, "goal": [3.95, 0.55]}, timeout_s=3.0)
    assert unk["code"] == "goal_blocked"
    assert "unknown" in unk["reason"]
    assert planner.queries == 4
    assert planner.found == 1


async def test_bad_requests_get_error_replies(bus: Bus, peer_bus: Bus) -> None:
    keys = Keys(robot="r1")
    bus.queryable(keys.map_plan, Planner.for_runtime(_runtime(_trav())))
    await _reachable(peer_bus, keys.map_plan)
    for payload, words in (
        (b"not json", "not JSON"),
        (b"[1, 2]", "JSON object"),
        (json.dumps({"start": [0, 0]}).encode(), "no 'goal'"),
        (json.dumps({"start": [0, 0], "goal": [1, "a"]}).encode(), "goal must be [x, y]"),
        (json.dumps({"start": [0, 0], "goal": [1, 1], "options": {"speed": 2}}).encode(),
         "unknown option 'speed'"),
        (json.dumps({"start": [0, 0], "goal": [1, 1], "options": {"radius_m": -1}}).encode(),
         "radius_m"),
    ):  # fmt: skip
        (r,) = await peer_bus.get(keys.map_plan, payload, timeout_s=3.0)
        assert not r.ok
        assert words in (r.error or ""), r.error
    with pytest.raises(PlanError, match=r"refused the plan: .*unknown option"):
        await query_plan(
            peer_bus, keys, {"start": [0, 0], "goal": [1, 1], "options": {"x": 1}}, timeout_s=3.0
        )
    empty = Keys(robot="empty")
    bus.queryable(empty.map_plan, Planner.for_runtime(_runtime(None)))
    await _reachable(peer_bus, empty.map_plan)
    with pytest.raises(PlanError, match="nothing mapped yet"):
        await query_plan(peer_bus, empty, {"start": [0, 0], "goal": [1, 1]}, timeout_s=3.0)
    with pytest.raises(PlanError, match="no travmap service answered"):
        await query_plan(
            peer_bus, Keys(robot="nobody"), {"start": [0, 0], "goal": [1, 1]}, timeout_s=0.5
        )


async def test_snapshot_is_the_published_int8() -> None:
    spec, occ = await runtime_snapshot(_runtime(_trav()))()  # type: ignore[misc]
    assert spec == SPEC
    assert occ.dtype == np.int8
    assert occ[0, 0] == 10
    assert occ[0, 39] == -1


async def test_plan_cli_live(bus: Bus, free_port: int) -> None:
    Planner.warm_up()
    bus.queryable(Keys().map_plan, Planner.for_runtime(_runtime(_trav())))
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "service", "plan", "0.55,0.55", "0.55,2.55", "--radius", "0.1",
        "--zenoh-connect", f"tcp/127.0.0.1:{free_port}",
        cwd=REPO, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    out, err = await asyncio.wait_for(proc.communicate(), 60.0)
    assert proc.returncode == 0, err.decode()
    reply = json.loads(out.decode().strip().splitlines()[-1])
    assert reply["found"] is True
    assert reply["params"]["radius_m"] == 0.1
    assert reply["goal_cell"] == [25, 5]
    assert "path of" in err.decode()
