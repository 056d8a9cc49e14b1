"""service/cli/progress.py: tqdm bars on a terminal, nothing in a pipe or a log."""

from __future__ import annotations

import argparse
import io
from pathlib import Path

import pytest

from service.cli import sim as sim_cmd
from service.cli.progress import Progress, bag_progress, sim_progress


class Terminal(io.StringIO):
    """A stream that says it is a terminal, as a user's stderr does."""

    def isatty(self) -> bool:
        return True


def test_shown_on_a_terminal_only() -> None:
    pipe, tty = io.StringIO(), Terminal()
    for stream in (pipe, tty):
        with Progress(total=4, desc="runs", unit="run", file=stream) as bar:
            for _ in range(4):
                bar.advance()
    assert pipe.getvalue() == ""
    assert "runs" in tty.getvalue()
    assert "4/4" in tty.getvalue()
    forced = io.StringIO()
    with Progress(total=2, desc="forced", enabled=True, file=forced) as bar:
        bar.to(5.0)  # clamped to the total
        assert bar.position == 2.0
    assert "forced" in forced.getvalue()


def test_bag_progress_says_what_map_said() -> None:
    # `travmap map --progress on`: the bar shows percent, bag seconds, scans, speed.
    tty = Terminal()
    progress = bag_progress(None, file=tty)
    for k in range(11):
        progress(2.9 * k, 29.0, {"scans": 10 * k})
    text = tty.getvalue()
    assert "100.0 %" in text
    assert "29.0 / 29.0 s of bag" in text
    assert "100 scans" in text
    assert "x real time" in text
    off = io.StringIO()
    quiet = bag_progress(None, file=off)
    quiet(29.0, 29.0, {"scans": 1})
    assert off.getvalue() == ""


def test_sim_progress_follows_simulated_time() -> None:
    tty = Terminal()
    progress, bar = sim_progress("recording", 10.0, file=tty)
    for t in (0.0, 2.5, 5.0, 10.0):
        progress(t, 10.0, scans=int(t * 10), grids=3)
    bar.close()
    assert "scans 100, grids 3" in tty.getvalue()  # demo's counters beside the time
    assert "100 %" in tty.getvalue()
    assert "10.0 / 10.0 s simulated" in tty.getvalue()


def test_sim_record_draws_the_bar_on_a_terminal(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    tty = Terminal()
    monkeypatch.setattr("sys.stderr", tty)
    parser = argparse.ArgumentParser()
    sim_cmd.add_parser(parser.add_subparsers())
    args = parser.parse_args(["sim", "record", "--duration", "0.3", "--out", str(tmp_path / "b")])
    assert args.func(args) == 0
    text = tty.getvalue()
    assert "recording" in text
    assert "0.3 / 0.3 s simulated" in text
    assert "wrote" in capsys.readouterr().out


def test_run_plan_reports_reused_runs_to_the_bar(tmp_path: Path) -> None:
    """``travmap experiment``'s bar: run_plan tells it every finished run (here all reused)."""
    from service.experiment.plan import _save, plan_runs, run_plan
    from service.experiment.runner import StreamSpec

    stream = StreamSpec()
    specs = plan_runs(["modes"], 2)
    for s in specs:
        _save(tmp_path, stream, {"key": s.key})
    tty = Terminal()
    logged: list[str] = []
    with Progress(total=len(specs), desc="experiment", unit="run", file=tty) as bar:
        done, timing = run_plan(
            stream, specs, tmp_path, resume=True, log=logged.append, on_runs=bar.advance
        )
    assert len(done) == len(specs) == timing["runs_reused"]
    assert f"{len(specs)}/{len(specs)}" in tty.getvalue()
    assert logged[0].startswith(f"resuming: {len(specs)} of {len(specs)} runs")
