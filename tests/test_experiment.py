"""``travmap experiment`` on a tiny scene: the orchestrator on the virtual clock, scored.

A two-ramp scene, a 9 m path and small sensors keep each run to seconds.
"""

from __future__ import annotations

import asyncio
import io
import json
import math
import resource
from pathlib import Path
from typing import Any

import pytest

from schemas.codec import decode
from schemas.messages import GridMap
from service.cli import main as cli_main
from service.cli.demo import free_port
from service.experiment.perception import SimRecognizer, TimedSegmenter
from service.experiment.plan import VARIANTS
from service.experiment.runner import RunSpec, StreamSpec, run_group
from service.experiment.score import score_maps
from service.perception import PoolSegmenter as ZenohSegmenter
from service.pipelines.orchestrator import Orchestrator
from service.runtime.bus import Bus, BusConfig
from service.runtime.keys import Keys
from service.sim_node import run_sim_node
from workers.perception.openai_vlm import OpenAIVLM
from workers.sim.scene import load_scene
from workers.sim.sensors import CameraConfig, LidarConfig

TINY_SCENE: dict[str, Any] = {
    "version": 1,
    "name": "tiny-test",
    "resolution": 0.25,
    "bounds": [[-1.0, -3.0], [11.0, 5.0]],
    "ground": {"material": "concrete"},
    "materials": {
        "concrete": {"friction": 0.75, "color": [128, 128, 128], "aliases": ["grey concrete"]},
        "snow": {"friction": 0.20, "color": [240, 244, 250], "aliases": ["white snow"]},
        "rubber": {"friction": 0.80, "color": [40, 40, 45], "aliases": ["black rubber"]},
    },
    "ramps": [
        {"center": [5.0, 2.0], "length": 3.0, "width": 1.5, "yaw_deg": 0.0, "slope_deg": 16.15,
         "material": "snow"},
        {"center": [5.0, -2.0], "length": 3.0, "width": 1.5, "yaw_deg": 0.0, "slope_deg": 8.86,
         "material": "rubber"},
    ],
    "trajectory": {"speed": 0.5, "sensor_height": 0.8, "waypoints": [[0.0, 0.0], [9.0, 0.0]]},
}  # fmt: skip

SMALL_CAMERA = CameraConfig(width=212, height=120, fx=107.0, fy=107.0, pitch_deg=25.0)
SMALL_LIDAR = LidarConfig(beams=32, columns=256)


@pytest.fixture
def tiny_scene(tmp_path: Path) -> str:
    p = tmp_path / "tiny.json"
    p.write_text(json.dumps(TINY_SCENE))
    return str(p)


def test_answers_never_arrive_before_request_plus_latency(tiny_scene: str) -> None:
    """On the virtual clock each VLM answer arrives exactly its drawn latency after its
    request, and paper mode segments a frame only after the VLM has answered."""
    seen: dict[str, tuple[Orchestrator, SimRecognizer, TimedSegmenter]] = {}

    def observe(spec: RunSpec, orch: Orchestrator, rec: SimRecognizer, seg: TimedSegmenter) -> None:
        seen[spec.variant.name] = (orch, rec, seg)

    stream = StreamSpec(scene=tiny_scene, camera=SMALL_CAMERA, lidar=SMALL_LIDAR)
    specs = [RunSpec(variant=VARIANTS[n], seed=3) for n in ("paper", "improved")]
    results = run_group(stream, specs, observe=observe)
    assert [r["key"] for r in results] == ["paper@3", "improved@3"]
    for name, (orch, rec, seg) in seen.items():
        assert rec.calls, name
        # A request still in flight when the stream ends is asked but never answered.
        assert 0 <= orch.stats["vlm_requests"] - len(rec.calls) <= 1
        for c in rec.calls:
            assert 3.0 <= c.latency <= 6.0
            assert c.answered_at >= c.requested_at + c.latency - 1e-9, (name, c)
            assert c.answered_at == pytest.approx(c.requested_at + c.latency, abs=1e-6)
        for c in seg.calls:
            assert c.answered_at == pytest.approx(c.requested_at + 0.15, abs=1e-6)
    _, rec, seg = seen["paper"]
    answers = sorted(c.answered_at for c in rec.calls)
    assert seg.calls
    for c in seg.calls:
        # The paper's pipeline: VLM, then segmentation of that frame.
        assert any(a <= c.requested_at + 1e-9 for a in answers), c
    # Improved mode segments at the segmenter's rate, far more frames than paper mode.
    assert len(seen["improved"][2].calls) > 3 * len(seg.calls)


def _cpu_s() -> float:
    """CPU seconds of this process and of its waited-for children (the experiment's
    worker processes: ``run_plan``'s pool is joined before ``cli_main`` returns)."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


#: CPU seconds the mini experiment (14 runs) may take; see the test.
MINI_CPU_BOUND_S = 90.0


class _Terminal(io.StringIO):
    """A stderr that says it is a terminal: the progress bar draws (service.cli.progress)."""

    def isatty(self) -> bool:
        return True


# The CPU bound below is the speed check; the wall limit only catches a hang (a loaded
# 2-core machine stretches the 14 runs' wall time several-fold).
@pytest.mark.timeout(600)
def test_mini_experiment_all_two_trials(
    tiny_scene: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    out = tmp_path / "exp"
    argv = [
        "experiment", "all", "--trials", "2", "--scene", tiny_scene, "--small-sensors",
        "--out", str(out), "--json",
    ]  # fmt: skip
    tty = _Terminal()
    monkeypatch.setattr("sys.stderr", tty)
    cpu0 = _cpu_s()
    assert cli_main(argv) == 0
    cpu = _cpu_s() - cpu0
    # The bar counted every run, and the log lines stayed whole above it.
    assert "experiment exp" in tty.getvalue()
    assert "14/14" in tty.getvalue()
    assert "travmap experiment: 14 runs in " in tty.getvalue()
    # A CPU-time bound, not a wall one (the runs are on the virtual clock: only CPU makes
    # them slow, and a loaded machine's wall time says nothing about them). Measured:
    # 43 CPU-s for the 14 runs (`travmap experiment all` alone, 2 loaded cores, its
    # /usr/bin/time user + sys); the bound is about twice that.
    stdout = capsys.readouterr().out  # before the print below: its last line is the JSON
    print(f"the mini experiment: {cpu:.1f} CPU-s")  # shown with -rP
    assert cpu < MINI_CPU_BOUND_S, f"the mini experiment took {cpu:.0f} CPU-s"
    last = json.loads(stdout.strip().splitlines()[-1])
    assert set(last) == {"continuity", "interpolation", "realtime", "modes", "decisions"}
    assert set(last["modes"]) == {"paper", "improved"}
    assert set(last["decisions"]) == {"paper", "improved", "perfect"}
    for entry in last["modes"].values():
        for k in ("rmse_mean", "rmse_std", "coverage_mean", "coverage_std", "slope_mae_deg"):
            assert isinstance(entry[k], float), (k, entry)
            assert math.isfinite(entry[k]), (k, entry)
        assert entry["vlm_requests"] >= 1
        assert entry["n"] == 2
    report = (out / "report.md").read_text()
    for row in (
        "| With friction continuity |", "| Without friction continuity |",
        "| Interpolated cells |", "| Non-interpolated cells |",
        "| Real-time execution |", "| Slowed execution (rate 0.17) |",
        "| paper |", "| improved |", "| perfect perception (true mu, same pipeline) |",
        "25.91 ± 2.33", "97.38 ± 2.74",  # the paper's numbers beside ours
    ):  # fmt: skip
        assert row in report, row
    # Which truth and which cells each RMSE covers, and every run against both truths.
    for text in (
        "## RMSE against each truth, by cells", "RMSE ramps (physical truth)",
        "RMSE incl. assumed mu (paper's truth)", "ring share of sq. error (physical truth)",
        "the cells costed from an assumed mu left out",
    ):  # fmt: skip
        assert text in report, text
    for entry in last["modes"].values():
        for k in ("rmse_physical_mean", "rmse_ramps_mean", "rmse_with_assumed_physical_mean"):
            assert isinstance(entry[k], float), (k, entry)
    doc = json.loads((out / "results.json").read_text())
    # 6 variants at rate 1 (perfect perception among them) and the slowed one, 2 trials each.
    assert len(doc["runs"]) == 14
    for run in doc["runs"]:
        assert math.isfinite(run["rmse"])
        assert math.isfinite(run["rmse_physical"])
        assert run["rmse_defs"]["rmse_physical"]["truth"] == "physical"
        assert 0 < run["coverage_pct"] <= 100
        # `all` includes the decisions: every run is judged by the paths it makes.
        assert run["decisions"]["pairs"] > 0
        assert run["dec_found"] is None or 0.0 <= run["dec_found"] <= 100.0
    slowed = [r for r in doc["runs"] if r["variant"] == "paper-slowed"]
    fast = [r for r in doc["runs"] if r["variant"] == "paper"]
    # Rate 0.17: the same VLM latency is six times shorter against the stream.
    assert min(r["frames_segmented"] for r in slowed) > max(r["frames_segmented"] for r in fast)
    assert all(r["virtual_s"] > 5 * r["sim_s"] for r in slowed)
    no_interp = [r for r in doc["runs"] if r["variant"] == "paper-no-interpolation"]
    assert all(r["coverage_measured_pct"] == r["coverage_pct"] for r in no_interp)
    for f in ("fig5_continuity.png", "fig6_realtime.png", "modes.png", "modes_bars.png",
              "decisions_worst_paper.png", "decisions_worst_improved.png",
              "decisions_worst_perfect.png"):  # fmt: skip
        assert (out / f).stat().st_size > 1000, f
    worst = json.loads((out / "decisions_worst.json").read_text())
    assert set(worst) == {"paper", "improved", "perfect"}

    # --resume: every run is picked up from runs/, nothing is run again.
    tty.seek(0)
    tty.truncate()
    assert cli_main([*argv, "--resume"]) == 0
    assert "14/14" in tty.getvalue()  # the reused runs fill the bar at once
    doc2 = json.loads((out / "results.json").read_text())
    assert doc2["timing"]["runs_reused"] == 14
    assert doc2["timing"]["jobs"] == []
    assert doc2["experiments"] == doc["experiments"]


# --- the virtual clock agrees with real time -----------------------------------------
# Real time is the real system: the sim node (sensors in wall time, the VLM
# simulator over HTTP, the segmenter behind the Zenoh queryable) and the
# orchestrator with the real OpenAI-compatible client, on real Zenoh sessions on
# loopback. The virtual run uses the same seed for the sensors and the
# perception. Target (issue 12): RMSE within 10 % and ramp coverage within 2 points.


async def _real_time(scene_file: str, variant: str, seed: int) -> dict[str, Any]:
    """One run of the real system in wall time, scored like the virtual runs."""
    scene = load_scene(scene_file)
    port, vport = free_port(), free_port()
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys()
    cfg = VARIANTS[variant].config().replace(vlm={"base_url": f"http://127.0.0.1:{vport}/v1"})
    last: dict[str, bytes] = {}
    async with Bus.open(BusConfig(listen=(ep,), shared_memory=False)) as bus:
        vlm = OpenAIVLM(base_url=cfg.vlm.base_url, timeout_s=20.0)
        orch = Orchestrator(cfg, bus, keys, vlm, ZenohSegmenter(bus, keys, timeout_s=5.0))
        stop = asyncio.Event()
        service = asyncio.create_task(orch.run(stop))
        subs = {k: bus.subscribe(k, maxsize=1) for k in
                (keys.map_traversability, keys.map_slope, keys.map_friction)}  # fmt: skip

        async def keep(key: str) -> None:
            async for s in subs[key]:
                last[key] = s.payload

        watchers = [asyncio.create_task(keep(k)) for k in subs]
        await asyncio.sleep(1.0)  # kernels warm, subscriptions declared
        await run_sim_node(
            scene, BusConfig(connect=(ep,), shared_memory=False), seed=seed, vlm_port=vport,
            camera=SMALL_CAMERA, lidar=SMALL_LIDAR, start_delay_s=0.5,
        )  # fmt: skip
        await asyncio.sleep(1.0)  # as the demo: the last scans' grids
        stop.set()
        await service
        for w in watchers:
            w.cancel()
        await asyncio.gather(*watchers, return_exceptions=True)
        await vlm.aclose()

    def grid(key: str) -> GridMap | None:
        return decode(last[key], GridMap) if key in last else None

    metrics, _ = score_maps(
        scene,
        grid(keys.map_traversability),
        grid(keys.map_slope),
        grid(keys.map_friction),
    )
    metrics["frames_segmented"] = orch.stats["frames_segmented"]
    return metrics


@pytest.mark.parametrize("variant", ["paper", "improved"])
async def test_virtual_clock_agrees_with_real_time_on_a_tiny_scene(
    tmp_path: Path, variant: str
) -> None:
    scene_file = tmp_path / "tiny.json"
    scene_file.write_text(json.dumps(TINY_SCENE))
    seed = 2
    real = await _real_time(str(scene_file), variant, seed)
    stream = StreamSpec(
        scene=str(scene_file), sensor_seed=seed, camera=SMALL_CAMERA, lidar=SMALL_LIDAR
    )
    [virt] = await asyncio.to_thread(
        run_group, stream, [RunSpec(variant=VARIANTS[variant], seed=seed)]
    )
    msg = f"real time {real}, virtual {virt}"
    print(msg)  # shown with -rP: the numbers behind the tolerance
    assert virt["rmse"] == pytest.approx(real["rmse"], rel=0.10), msg
    assert abs(virt["coverage_pct"] - real["coverage_pct"]) <= 2.0, msg


@pytest.mark.slow
@pytest.mark.timeout(600)  # the 99 s demo in real time, then its virtual twin (~1 min)
@pytest.mark.parametrize("mode", ["paper", "improved"])
def test_virtual_clock_agrees_with_the_real_time_demo(tmp_path: Path, mode: str) -> None:
    """The 99 s real-time ``travmap demo`` on the paper arena against its virtual twin."""
    from service.cli.demo import DemoOptions, run_demo

    seed = 0
    real = asyncio.run(run_demo(DemoOptions(mode=mode, seed=seed, out=tmp_path, progress=False)))
    [virt] = run_group(StreamSpec(sensor_seed=seed), [RunSpec(variant=VARIANTS[mode], seed=seed)])
    msg = f"real time {real}, virtual {virt}"
    print(msg)  # shown with -rP: the numbers behind the tolerance
    assert virt["rmse"] == pytest.approx(real["rmse"], rel=0.10), msg
    assert abs(virt["coverage_pct"] - real["coverage_pct"]) <= 2.0, msg
