"""``report.md`` and the figures of an experiment run.

Figures (PNG, drawn with OpenCV through :mod:`service.render`; no matplotlib):

* ``fig5_continuity.png``: final friction maps without / with continuity
  (the paper's Fig. 5), trial 1;
* ``fig6_realtime.png``: final traversability maps, real time / slowed /
  improved in real time / the paper's truth / the physical truth (the
  paper's Fig. 6), trial 1;
* ``modes.png``: paper / improved / the paper's truth / the physical truth, trial 1;
* ``<experiment>_bars.png``: RMSE and coverage, mean with +-sigma error
  bars, ours beside the paper's;
* ``decisions_worst_<variant>.png``: the decisions' worst unsafe path and
  longest detour over all trials, on the map and on the physical truth
  (:mod:`service.experiment.decision_figures`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from service import render

__all__ = ["bar_chart", "table_md", "truths_md", "write_figures", "write_report"]

_OURS = (52, 101, 164)  # blue
_PAPER = (170, 170, 170)  # grey
_INK = (0, 0, 0)

_COLUMN_TITLES = {
    "rmse": "RMSE",
    "coverage": "coverage %",
    "coverage_without_assumed": "coverage % w/o assumed mu",
    "rmse_with_assumed": "RMSE incl. assumed mu",
    "rmse_ramps": "RMSE ramps",
    "rmse_physical": "RMSE",
    "rmse_ramps_physical": "RMSE ramps",
    "rmse_with_assumed_physical": "RMSE incl. assumed mu",
    "ring_share": "ring share of sq. error",
    "ring_share_physical": "ring share of sq. error",
    "slope_mae_deg": "slope MAE deg",
    "frames_segmented": "frames segmented",
    "vlm_requests": "VLM requests",
    "dec_found": "found %",
    "dec_safe": "safe %",
    "dec_excess_median": "excess cost % (median)",
    "dec_false_safe": "false-safe cells %",
    "dec_false_safe_exposed": "false-safe exposed %",
    "dec_false_lethal": "false-lethal cells %",
}


_BY_TRUTH = {
    "paper": ("rmse", "rmse_ramps", "rmse_with_assumed", "ring_share"),
    "physical": (
        "rmse_physical",
        "rmse_ramps_physical",
        "rmse_with_assumed_physical",
        "ring_share_physical",
    ),
}
"""The RMSE columns of the "by truth" tables (keys of the aggregated rows)."""


def _fmt(x: float | None, nd: int = 2) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{nd}f}"


def _cell(row: dict[str, Any], metric: str) -> str:
    m, s = row.get(f"{metric}_mean"), row.get(f"{metric}_std")
    nd = 0 if metric in ("frames_segmented", "vlm_requests") else 2
    return f"{_fmt(m, nd)} ± {_fmt(s, nd)}" if m is not None else "-"


def _paper_cell(row: dict[str, Any], metric: str) -> str:
    p = row["paper"].get(metric)
    return f"{p['mean']:.2f} ± {p['std']:.2f}" if p else ""


def table_md(agg: dict[str, Any], columns: Sequence[str]) -> str:
    """One experiment as a markdown table: ours (mean ± sigma) beside the paper's."""
    head = ["Version"]
    for c in columns:
        truth = ", paper's truth" if c in _BY_TRUTH["paper"] else ""
        head.append(f"{_COLUMN_TITLES[c]}{truth} (ours)")
        if c in ("rmse", "coverage"):
            head.append(f"{_COLUMN_TITLES[c]} (paper)")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in agg["rows"]:
        cells = [row["label"]]
        for c in columns:
            cells.append(_cell(row, c))
            if c in ("rmse", "coverage"):
                cells.append(_paper_cell(row, c))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def truths_md(aggs: dict[str, dict[str, Any]]) -> str:
    """Every row of every experiment, its RMSEs against each truth over each cell set."""
    head = ["Experiment", "Version"]
    for truth, cols in _BY_TRUTH.items():
        name = "paper's truth" if truth == "paper" else f"{truth} truth"
        head += [f"{_COLUMN_TITLES[c]} ({name})" for c in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    seen: set[str] = set()
    for name, agg in aggs.items():
        for row in agg["rows"]:
            if row["variant"] in seen:
                continue  # a variant shared by two experiments is one set of runs
            seen.add(row["variant"])
            cells = [name, row["label"]]
            for cols in _BY_TRUTH.values():
                cells += [_cell(row, c) for c in cols]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _defs_md() -> list[str]:
    from service.scoring import RING_CELLS, RMSE_DEFS

    titles = {
        "rmse": "RMSE", "rmse_ramps": "RMSE ramps", "rmse_with_assumed": "RMSE incl. assumed mu",
    }  # fmt: skip
    out = []
    for key, d in RMSE_DEFS.items():
        if d["truth"] == "paper":
            out.append(f"- **{titles[key]}** (`{key}`, `{key}_physical`): {d['cells']}.")
    out.append(
        f"- **ring share of sq. error**: of the squared error over every cell the map knows "
        f"(assumed included), the share on the ground within {RING_CELLS} cells of a ramp "
        "(next to the faces)."
    )
    return out


def write_report(
    out: Path,
    aggs: dict[str, dict[str, Any]],
    columns: dict[str, Sequence[str]],
    *,
    command: str,
    timing: dict[str, Any],
    stream: dict[str, Any],
    figures: Sequence[str],
) -> Path:
    parts = [
        "# travmap experiment report",
        "",
        f"Command: `{command}`",
        "",
        "The orchestrator of `travmap serve` on a virtual clock (service/experiment/): the "
        "simulated VLM answers 3-6 s of simulated time after each request and the segmenter "
        "0.15 s, whatever the CPU does; compute itself takes no simulated time. One sensor "
        "stream (the paper arena, sensor seed "
        f"{stream.get('sensor_seed')}) for every trial, as the paper ran its trials on one ROS "
        "bag; trial k uses perception seed k (VLM names, mu noise, latency; mask boundaries). "
        "Mean ± sample sigma over the trials. The tables of the paper's experiments score "
        "against the paper's truth (slope and friction of the surface under each cell's "
        "centre, flat ground elsewhere), like for like with the paper: RMSE (eq. 19) over the "
        "cells the map knows whose friction was measured or interpolated, the cells costed "
        "from an assumed mu left out (they are in 'RMSE incl. assumed mu'); coverage over the "
        "ramp cells only. The paper's numbers: METHOD.md §7. The last table scores every run "
        "against both truths; the physical one also makes lethal every cell that a vertical "
        "face higher than the robot's step limit (0.15 m: the ramps' sides and high ends) "
        "passes through or borders (docs/DESIGN.md, 'Two ground truths').",
        "",
        f"Wall time: {timing.get('wall_s', 0):.0f} s with {timing.get('workers')} worker "
        f"processes; {timing.get('runs_total')} runs, {timing.get('runs_reused')} reused "
        "from an earlier run (--resume).",
        "",
    ]
    for name, agg in aggs.items():
        parts += [f"## {agg['title']}", "", f"{agg['trials']} trials. {agg['note']}", ""]
        parts += [table_md(agg, columns[name]), ""]
    parts += ["## RMSE against each truth, by cells", "", *_defs_md(), ""]
    parts += [truths_md(aggs), ""]
    if figures:
        parts += ["## Figures", ""]
        parts += [f"![{f}]({f})" for f in figures]
        parts.append("")
    p = out / "report.md"
    p.write_text("\n".join(parts))
    return p


# --- figures ------------------------------------------------------------------------


def _text(img: npt.NDArray[np.uint8], s: str, xy: tuple[int, int], scale: float = 0.45) -> None:
    cv2.putText(img, s, xy, cv2.FONT_HERSHEY_SIMPLEX, scale, _INK, 1, cv2.LINE_AA)


def bar_chart(
    title: str,
    groups: Sequence[str],
    ours: Sequence[tuple[float | None, float | None]],
    paper: Sequence[tuple[float | None, float | None]],
    *,
    vmax: float | None = None,
    width: int = 560,
    height: int = 300,
) -> npt.NDArray[np.uint8]:
    """Grouped bars (ours, paper) with +-sigma error bars; RGB image."""
    img = np.full((height, width, 3), 255, dtype=np.uint8)
    left, right, top, bottom = 50, 10, 42, 60
    vals = [v for pair in (*ours, *paper) for v in (pair[0], (pair[0] or 0) + (pair[1] or 0))]
    finite = [v for v in vals if v is not None and math.isfinite(v)]
    top_v = max(vmax if vmax is not None else (max(finite) * 1.15 if finite else 1.0), 1e-6)
    # Round the axis up to four ticks of a "nice" step (1, 2, 2.5 or 5 times 10^k).
    mag = 10.0 ** math.floor(math.log10(top_v / 4))
    step = next(m * mag for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * mag * 4 >= top_v)
    top_v = 4 * step
    plot_h = height - top - bottom

    def y(v: float) -> int:
        return int(round(top + plot_h * (1.0 - min(v, top_v) / top_v)))

    _text(img, title, (left, 20), 0.5)
    cv2.line(img, (left, top), (left, height - bottom), _INK, 1)
    cv2.line(img, (left, height - bottom), (width - right, height - bottom), _INK, 1)
    for k in range(5):
        v = top_v * k / 4
        cv2.line(img, (left - 4, y(v)), (left, y(v)), _INK, 1)
        _text(img, f"{v:g}", (4, y(v) + 4), 0.38)
    n = max(1, len(groups))
    slot = (width - left - right) / n
    bw = int(slot * 0.3)
    for g, name in enumerate(groups):
        x0 = int(left + g * slot + slot * 0.15)
        for b, ((m, s), colour) in enumerate(((ours[g], _OURS), (paper[g], _PAPER))):
            if m is None:
                continue
            xa = x0 + b * (bw + 4)
            cv2.rectangle(img, (xa, y(m)), (xa + bw, height - bottom), colour, -1)
            if s:
                xc = xa + bw // 2
                cv2.line(img, (xc, y(m + s)), (xc, y(max(0.0, m - s))), _INK, 1)
                for v in (m + s, max(0.0, m - s)):
                    cv2.line(img, (xc - 5, y(v)), (xc + 5, y(v)), _INK, 1)
            _text(img, f"{m:.1f}", (xa, y(m) - 4), 0.35)
        short = name if len(name) <= 26 else name[:25] + "."
        _text(img, short, (x0, height - bottom + 16), 0.36)
    ly = height - 18
    cv2.rectangle(img, (left, ly - 9), (left + 12, ly + 1), _OURS, -1)
    _text(img, "ours (mean +- sigma)", (left + 18, ly), 0.4)
    cv2.rectangle(img, (left + 220, ly - 9), (left + 232, ly + 1), _PAPER, -1)
    _text(img, "paper", (left + 238, ly), 0.4)
    return img


def _pair(row: dict[str, Any], metric: str) -> tuple[float | None, float | None]:
    return row.get(f"{metric}_mean"), row.get(f"{metric}_std")


def _paper_pair(row: dict[str, Any], metric: str) -> tuple[float | None, float | None]:
    p = row["paper"].get(metric)
    return (p["mean"], p["std"]) if p else (None, None)


def _load(path: Path) -> dict[str, npt.NDArray[np.float64]] | None:
    try:
        with np.load(path) as z:
            return {k: np.asarray(z[k], dtype=np.float64) for k in z.files}
    except OSError:
        return None


def write_figures(
    out: Path,
    aggs: dict[str, dict[str, Any]],
    maps: dict[str, Path],
    *,
    resolution: float | None = None,
) -> list[str]:
    """Every figure the experiments' results allow; returns the file names written.

    resolution: the scene's cell edge, m; the decisions' worst cases are drawn
    only when it is given (they replan on the saved maps)."""
    written: list[str] = []
    for name, agg in aggs.items():
        labels = [r["label"] for r in agg["rows"]]
        charts = [
            bar_chart(
                f"{name}: RMSE",
                labels,
                [_pair(r, "rmse") for r in agg["rows"]],
                [_paper_pair(r, "rmse") for r in agg["rows"]],
            ),
            bar_chart(
                f"{name}: ramp coverage %",
                labels,
                [_pair(r, "coverage") for r in agg["rows"]],
                [_paper_pair(r, "coverage") for r in agg["rows"]],
                vmax=100.0,
            ),
        ]
        f = f"{name}_bars.png"
        render.write_png(out / f, render.panel(charts))
        written.append(f)

    def layer(key: str, what: str) -> npt.NDArray[np.float64] | None:
        p = maps.get(key)
        d = _load(p) if p is not None else None
        return None if d is None else d.get(what)

    def trav_panel(items: Sequence[tuple[str, str]], fname: str) -> None:
        tiles = []
        gt = None
        for key, title in items:
            est = layer(key, "est")
            if est is None:
                return
            gt = layer(key, "gt")
            tiles.append(render.label(render.colorize(est, 0, 100), title))
        if gt is not None:
            tiles.append(render.label(render.colorize(gt, 0, 100), "paper's truth"))
        phys = layer(items[-1][0], "gt_physical") if items else None
        if phys is not None:
            tiles.append(render.label(render.colorize(phys, 0, 100), "physical truth"))
        img = render.stack([render.panel(tiles), render.legend(0, 100, "cost")])
        render.write_png(out / fname, img)
        written.append(fname)

    if "continuity" in aggs:
        a, b = layer("paper-no-continuity@1", "mu"), layer("paper@1", "mu")
        if a is not None and b is not None:
            tiles = [
                render.label(render.colorize(a, 0, 1.0, cmap="turbo"), "friction, no continuity"),
                render.label(render.colorize(b, 0, 1.0, cmap="turbo"), "friction, continuity"),
            ]
            img = render.stack([render.panel(tiles), render.legend(0, 1.0, "mu", cmap="turbo")])
            render.write_png(out / "fig5_continuity.png", img)
            written.append("fig5_continuity.png")
    if "realtime" in aggs:
        trav_panel(
            [
                ("paper@1", "paper, real time"),
                ("paper-slowed@1", "paper, slowed (0.17)"),
                ("improved@1", "improved, real time"),
            ],
            "fig6_realtime.png",
        )
    if "modes" in aggs:
        trav_panel([("paper@1", "paper mode"), ("improved@1", "improved mode")], "modes.png")
    if "decisions" in aggs and resolution is not None:
        from service.experiment.decision_figures import write_decision_figures

        agg = aggs["decisions"]
        files, _ = write_decision_figures(
            out, [r["variant"] for r in agg["rows"]], agg["trials"], maps, resolution
        )
        written += files
    return written
