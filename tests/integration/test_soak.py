"""``travmap soak``: the service under a looping arena, its figures and targets.

The short soak runs the real thing (router here, ``travmap serve`` and the
looping simulated robot as processes, real Zenoh on loopback) on a tiny scene
with small sensors; the long one (``-m slow``) is the issue's 10 minutes at 2x.
The pieces (the sim's loops, the bus's queue depths, the evaluation) are
tested apart, each with a case where they must say "no".
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import eventually, free_tcp_port

from schemas.codec import decode
from schemas.messages import Transform
from service.cli.soak import SoakOptions, _Latest, evaluate, read_rss_mib
from service.runtime.bus import Bus, BusConfig
from service.runtime.keys import Keys
from service.sim_node import SMALL_CAMERA, SMALL_LIDAR, run_sim_node
from workers.sim.scene import parse_scene

TINY: dict[str, Any] = {
    "name": "tiny",
    "resolution": 0.25,
    "bounds": [[-1.0, -3.0], [7.0, 3.0]],
    "ground": {"material": "concrete"},
    "materials": {
        "concrete": {"friction": 0.75, "color": [128, 128, 128], "aliases": ["grey concrete"]},
        "snow": {"friction": 0.20, "color": [240, 244, 250], "aliases": ["white snow"]},
    },
    "ramps": [
        {"center": [3.0, 1.5], "length": 2.0, "width": 1.5, "yaw_deg": 0.0, "slope_deg": 12.0,
         "material": "snow"},
    ],
    "trajectory": {"speed": 0.5, "sensor_height": 0.8, "waypoints": [[0.0, 0.0], [3.0, 0.0]]},
}  # fmt: skip


def _soak(tmp_path: Path, *args: str, timeout: float) -> tuple[int, dict[str, Any], str]:
    scene = tmp_path / "tiny.json"
    scene.write_text(json.dumps(TINY))
    proc = subprocess.run(
        [sys.executable, "-m", "service", "soak", "--scene", str(scene), "--small-sensors",
         "--out", str(tmp_path / "out"), "--json", *args],
        capture_output=True, text=True, timeout=timeout, check=False,
    )  # fmt: skip
    lines = proc.stdout.strip().splitlines()
    assert lines, proc.stderr[-3000:]
    report: dict[str, Any] = json.loads(lines[-1])
    return proc.returncode, report, proc.stderr


@pytest.mark.serial  # it measures latency and loop lag: run alone, after the parallel tier
@pytest.mark.timeout(150)
def test_a_short_soak_loops_jumps_back_and_drops_no_scan(tmp_path: Path) -> None:
    # 6 s of sim at 2x = 3 s a loop (if the robot keeps up); 0.45 min -> about 7 loops.
    # The warm-up (15 s from the robot's start) covers its process start (2-5 s),
    # the first map of the scene and the first frictions, each of which grows the
    # RSS once (measured: +40 MiB at the first scans, +26 MiB in the second loop,
    # flat from the third on); after it the RSS target applies as in a long soak.
    rc, r, err = _soak(
        tmp_path, "--minutes", "0.45", "--rate", "2", "--sample-s", "1", "--warmup-min", "0.25",
        timeout=140,
    )  # fmt: skip
    assert r["loops"] >= 4, err[-2000:]
    assert r["loops_done"] >= r["loops"] - 1, err[-2000:]
    assert not r["interrupted"]
    assert r["wall_s"] >= 15
    for key in ("rss_mib_start", "rss_mib_after_warmup", "rss_mib_end", "rss_growth_pct",
                "drops", "queue_depth_max", "loop_lag_ms_p99", "latency_ms_p50",
                "latency_ms_p99", "clock_jumps", "targets"):  # fmt: skip
        assert key in r, key
    assert 50 < r["rss_mib_start"] <= r["rss_mib_peak"] < 4096
    assert r["rss_mib_end"] > 50
    # The clock jumped back at every new loop, and the pose buffer, the camera pairing
    # and the grid stamp each said so (3 detectors; at least one jump per loop).
    assert r["clock_jumps"] >= r["loops"] - 1
    assert r["targets"]["clock_jump_each_loop"]
    # Every scan published reached the service, none fell out of its queue, and all were
    # used (integrated, or counted as adding nothing or finding no pose).
    assert r["scans_published"] > 50
    assert r["scans_received"] == r["scans_published"]
    assert r["drops"]["sensors/lidar"] == 0
    assert r["scans_integrated"] + r["scans_empty"] + r["no_pose"] >= r["scans_received"]
    assert r["targets"]["lidar_no_drop"]
    assert r["targets"]["camera_drops_counted"]
    assert "sensors/camera/color" in r["drops"]
    assert r["frames_published"] > 50
    # Every target holds, so the command exits 0 (a failed one exits 1: the
    # evaluation's own test below says no to each).
    assert r["targets"]["rss_growth_ok"], (r["rss_mib_after_warmup"], r["rss_growth_pct"])
    assert r["rss_growth_pct"] <= 10.0
    assert r["ok"], r["targets"]
    assert rc == 0, err[-2000:]
    # The README's soak figures (small sensors): scan-to-grid p50 7.6 ms idle and
    # 10 ms loaded, worst window's p99 17 ms idle and 117 ms loaded; loop lag p99
    # 3.1 ms idle and 116 ms loaded. Bounds: about twice the loaded figures.
    assert 0 < r["latency_ms_p50"] <= 25.0, r["latency_ms_p50"]
    assert 0 < r["latency_ms_p99"] <= 250.0, r["latency_ms_p99"]
    assert 0 <= r["loop_lag_ms_p99"] <= 250.0, r["loop_lag_ms_p99"]
    series = json.loads((tmp_path / "out" / "soak.json").read_text())["series"]
    assert len(series) >= 10
    assert all(s["rss_mib"] > 0 for s in series)
    assert {s["loop"] for s in series} >= {0, 1, 2}
    assert (tmp_path / "out" / "soak.png").stat().st_size > 1000


def test_bad_arguments_exit_2(tmp_path: Path) -> None:
    for args in (["--minutes", "0"], ["--rate", "-1"], ["--minutes", "1", "--warmup-min", "2"],
                 ["--scene", str(tmp_path / "missing.json")]):  # fmt: skip
        proc = subprocess.run(
            [sys.executable, "-m", "service", "soak", *args],
            capture_output=True, text=True, timeout=60, check=False,
        )  # fmt: skip
        assert proc.returncode == 2, (args, proc.stderr)
        assert "travmap soak:" in proc.stderr


def _row(t: float, rss: float, lidar: tuple[int, int], jumps: int = 0) -> dict[str, Any]:
    return {
        "t_s": t, "rss_mib": rss, "loop_lag_ms_p99": 5.0, "latency_ms_p50": 20.0,
        "latency_ms_p99": 80.0, "clock_jumps": jumps, "queues": {"sensors/lidar": 1},
        "streams": {
            "sensors/lidar": {"received": lidar[0], "dropped": lidar[1]},
            "sensors/camera/color": {"received": 10, "dropped": 3},
            "sensors/camera/depth": {"received": 10, "dropped": 2},
        },
    }  # fmt: skip


def _final(published: int, jumps: int) -> _Latest:
    return _Latest(
        counters={"clock_jumps": jumps, "scans": published},
        sim_counters={"scans": published, "frames": 10, "loops": 3},
    )


def test_evaluate_says_no_to_growth_drops_and_missing_jumps() -> None:
    keys = Keys(robot="robot")
    flat = [_row(0, 100, (0, 0)), _row(60, 200, (50, 0)), _row(120, 210, (100, 0))]
    ok = evaluate(flat, _final(100, 6), warmup_s=60, loops=3, keys=keys)
    assert ok["rss_mib_after_warmup"] == 200
    assert ok["rss_mib_end"] == 210
    assert ok["rss_growth_pct"] == pytest.approx(5.0)
    assert ok["ok"], ok["targets"]
    assert ok["frames_dropped_queue"] == 3
    assert ok["depth_dropped_queue"] == 2
    grown = [*flat[:2], _row(120, 230, (100, 0))]
    bad = evaluate(grown, _final(100, 6), warmup_s=60, loops=3, keys=keys)
    assert bad["rss_growth_pct"] == pytest.approx(15.0)
    assert not bad["targets"]["rss_growth_ok"]
    assert not bad["ok"]
    dropped = [*flat[:2], _row(120, 210, (100, 1))]
    assert not evaluate(dropped, _final(100, 6), warmup_s=60, loops=3, keys=keys)["targets"][
        "lidar_no_drop"
    ]
    lost = evaluate(flat, _final(101, 6), warmup_s=60, loops=3, keys=keys)  # one never arrived
    assert not lost["targets"]["lidar_no_drop"]
    assert not evaluate(flat, _final(100, 1), warmup_s=60, loops=3, keys=keys)["targets"][
        "clock_jump_each_loop"
    ]


def test_the_warm_up_defaults_to_a_fifth_of_the_run_at_most_two_minutes() -> None:
    assert SoakOptions(minutes=10).warmup_s() == 120
    assert SoakOptions(minutes=1).warmup_s() == 12
    assert SoakOptions(minutes=1, warmup_min=0.5).warmup_s() == 30


def test_rss_of_this_process_and_of_none() -> None:
    import os

    rss = read_rss_mib(os.getpid())
    assert rss is not None
    assert 10 < rss < 65536
    assert read_rss_mib(2**22 + 12345) is None  # above pid_max's default: no such process


async def test_queue_depth_is_what_the_consumer_has_not_read(bus: Bus, peer_bus: Bus) -> None:
    sub = peer_bus.subscribe("t/q", maxsize=4)
    pub = bus.publisher("t/q", congestion="block")
    assert await pub.wait_matching()
    for i in range(3):
        pub.put(b"%d" % i)
    assert await eventually(lambda: sub.received == 3)
    assert sub.depth == 3
    assert peer_bus.queue_depths() == {"t/q": 3}
    await sub.get()
    assert peer_bus.queue_depths() == {"t/q": 2}
    for i in range(5):
        pub.put(b"%d" % i)
    assert await eventually(lambda: sub.received == 8)
    assert sub.depth == 4  # bounded by maxsize; the rest counted as dropped
    assert sub.dropped == 3


@pytest.mark.timeout(60)
async def test_the_sim_replays_the_same_stamps_every_loop() -> None:
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    scene = parse_scene(json.loads(json.dumps(TINY)))
    keys = Keys(robot="loops")
    epoch = 1_700_000_000_000_000_000
    async with Bus.open(BusConfig(listen=(ep,), shared_memory=False)) as bus:
        sub = bus.subscribe(keys.tf, maxsize=10_000)
        counts = await run_sim_node(
            scene, BusConfig(connect=(ep,), shared_memory=False), robot="loops", rate=8.0,
            loops=2, epoch_ns=epoch, camera=SMALL_CAMERA, lidar=SMALL_LIDAR,
            start_delay_s=0.5, vlm_latency_s=(0.0, 0.0),
        )  # fmt: skip
        assert await eventually(lambda: sub.received >= counts["scans"] + counts["frames"])
        stamps = []
        while sub.depth:
            stamps.append(decode((await sub.get()).payload, Transform).stamp_ns)
    assert counts["loops"] == 2
    assert counts["loops_started"] == 2
    assert 10_000 < counts["sim_ms"] <= 12_000  # two loops of 6 s of sim
    half = len(stamps) // 2
    assert len(stamps) == 2 * half
    assert half > 10
    assert stamps[0] == epoch
    assert stamps[half] == epoch
    assert stamps[:half] == stamps[half:]
    assert stamps[half - 1] > stamps[half]
    with pytest.raises(ValueError, match="loops"):
        await run_sim_node(scene, BusConfig(), loops=-1)


@pytest.mark.timeout(60)
async def test_the_sim_loops_until_stopped_and_counts_what_it_played() -> None:
    scene = parse_scene(json.loads(json.dumps(TINY)))
    stop = asyncio.Event()
    asyncio.get_running_loop().call_later(2.5, stop.set)
    t0 = time.monotonic()
    counts = await run_sim_node(
        scene, BusConfig(listen=(f"tcp/127.0.0.1:{free_tcp_port()}",), shared_memory=False),
        robot="stop", rate=4.0, loops=0, camera=SMALL_CAMERA, lidar=SMALL_LIDAR,
        start_delay_s=0.1, vlm_latency_s=(0.0, 0.0), stop=stop,
    )  # fmt: skip
    assert time.monotonic() - t0 < 10  # it stopped although loops=0 means "for ever"
    assert counts["loops_started"] >= 1
    # The last loop was cut short (or, by chance, stopped right at its end).
    assert counts["loops_started"] - 1 <= counts["loops"] <= counts["loops_started"]
    assert 0 < counts["sim_ms"] < 2.5 * 4.0 * 1e3 + 500
    assert counts["scans"] > 0


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_the_issue_soak_ten_minutes_at_twice_real_time(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "service", "soak", "--minutes", "10", "--rate", "2",
         "--out", str(tmp_path / "out"), "--json"],
        capture_output=True, text=True, timeout=880, check=False,
    )  # fmt: skip
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    assert r["targets"]["rss_growth_ok"], r["rss_growth_pct"]
    assert r["targets"]["lidar_no_drop"], (r["scans_published"], r["drops"])
    assert r["targets"]["clock_jump_each_loop"]
    assert proc.returncode == 0


def test_namespace_is_what_main_reads() -> None:
    # The parser's defaults are the issue's: 10 minutes at 2x.
    from service.cli.soak import add_parser

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers())
    args = parser.parse_args(["soak"])
    assert (args.minutes, args.rate, args.sample_s, args.warmup_min) == (10.0, 2.0, 5.0, None)
