"""Progress bars on stderr for the long commands: map, sim record, demo, experiment.

One tqdm bar per run, shown only when stderr is a terminal (``enabled=None``);
in a log, a pipe or a test's captured stderr it writes nothing, so logs hold
the commands' own lines and not hundreds of redraws. ``enabled=True`` forces
it (``travmap map --progress on``).

Use::

    with Progress(total=duration_s, desc="recording", unit="s") as bar:
        for t in ...:
            bar.to(t, scans=n)          # absolute position; tqdm limits redraws
    # or bar.advance() per finished item (``experiment``: one per run),
    # and bar.write(line) for a log line that must not tear the bar.

:func:`bag_progress` is the ``map`` command's callback shape
(``progress(done_s, total_s, stats)``), :func:`sim_progress` the shape
``record_mcap``, the simulator and ``demo`` report in (``progress(t, end)``).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Mapping
from typing import IO, Any

__all__ = ["Progress", "bag_progress", "sim_progress"]


def _shown(stream: IO[str], enabled: bool | None) -> bool:
    if enabled is not None:
        return enabled
    isatty = getattr(stream, "isatty", None)
    return bool(isatty and isatty())


class Progress:
    """A tqdm bar over ``total`` units, or a no-op when not shown.

    Args:
        total: the end position (seconds of bag or simulation, runs, ...);
            None for an open-ended count.
        desc: the bar's label.
        unit: what a position counts (``s``, ``run``).
        enabled: None: shown when ``file`` is a terminal; True/False: forced.
        file: where to draw (default ``sys.stderr``).
        bar_format: tqdm's format string (default: label, percentage, bar,
            position / total, rate, postfix).
    """

    def __init__(
        self,
        *,
        total: float | None,
        desc: str,
        unit: str = "it",
        enabled: bool | None = None,
        file: IO[str] | None = None,
        bar_format: str | None = None,
    ) -> None:
        from tqdm import tqdm

        stream = file if file is not None else sys.stderr
        self.shown = _shown(stream, enabled)
        self._bar: Any = tqdm(
            total=total,
            desc=desc,
            unit=unit,
            file=stream,
            disable=not self.shown,
            mininterval=0.25,  # redraws at most 4 times a second
            dynamic_ncols=True,
            bar_format=bar_format,
            leave=True,
        )

    @property
    def position(self) -> float:
        """Where the bar is (0 when it is not shown)."""
        return float(self._bar.n) if self.shown else 0.0

    def to(self, position: float, **postfix: object) -> None:
        """Move to ``position`` (clamped to the total; never backwards) with ``postfix`` shown."""
        if not self.shown:
            return
        bar = self._bar
        if bar.total is not None:
            position = min(position, float(bar.total))
        if postfix:
            bar.set_postfix_str(", ".join(f"{k} {v}" for k, v in postfix.items()), refresh=False)
        delta = position - float(bar.n)
        if delta > 0:
            bar.update(delta)
        elif postfix:
            bar.refresh()

    def advance(self, n: float = 1, **postfix: object) -> None:
        """Move on by ``n`` (one run, one file)."""
        if not self.shown:
            return
        if postfix:
            text = ", ".join(f"{k} {v}" for k, v in postfix.items())
            self._bar.set_postfix_str(text, refresh=False)
        self._bar.update(n)  # an int stays an int: "3/4 runs", not "3.0/4"

    def write(self, line: str) -> None:
        """A line on the bar's stream, above the bar (printed also when the bar is off)."""
        if self.shown:
            self._bar.write(line, file=self._bar.fp)
        else:
            print(line, file=sys.stderr)

    def close(self) -> None:
        """Draw the last state and end the line."""
        self._bar.close()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def bag_progress(
    enabled: bool | None = None, *, file: IO[str] | None = None
) -> Callable[[float, float, Mapping[str, int]], None]:
    """``map``'s callback: ``progress(done_s, total_s, stats)`` -> a bar of bag seconds.

    Shows ``[####  ]  42.0 %  12.3 / 29.0 s of bag, 118 scans, 6.1x real time``; closes
    itself when ``done_s`` reaches ``total_s``. ``enabled`` as :class:`Progress`.
    """
    state: dict[str, Any] = {"bar": None, "t0": time.perf_counter()}

    def progress(done_s: float, total_s: float, stats: Mapping[str, int]) -> None:
        bar: Progress | None = state["bar"]
        if bar is None:
            bar = Progress(
                total=max(total_s, 1e-9),
                desc="map",
                unit="s",
                enabled=enabled,
                file=file,
                bar_format="{desc} [{bar:30}] {percentage:5.1f} %  {n:.1f} / {total:.1f} s of bag"
                "{postfix}",
            )
            state["bar"] = bar
        if not bar.shown:
            return
        wall = time.perf_counter() - state["t0"]
        speed = done_s / wall if wall > 0 else 0.0
        bar._bar.set_postfix_str(
            f"{stats.get('scans', 0)} scans, {speed:.1f}x real time", refresh=False
        )
        bar.to(done_s)
        if total_s > 0 and done_s >= total_s:
            bar.close()

    return progress


def sim_progress(
    desc: str, total_s: float, enabled: bool | None = None, *, file: IO[str] | None = None
) -> tuple[Callable[..., None], Progress]:
    """A callback ``progress(t, end, **postfix)`` in simulated seconds, and its bar.

    ``demo`` can show its counters beside the time: ``progress(mon.sim_t, duration,
    scans=..., segmented=..., grids=...)``. Close the bar at the end.
    """
    bar = Progress(
        total=max(total_s, 1e-9),
        desc=desc,
        unit="s",
        enabled=enabled,
        file=file,
        bar_format="{desc} [{bar:30}] {percentage:3.0f} %  {n:.1f} / {total:.1f} s simulated, "
        "{elapsed} wall{postfix}",
    )

    def progress(t: float, end: float, **postfix: object) -> None:
        if bar.shown and end > 0 and bar._bar.total != end:
            bar._bar.total = end
        bar.to(t, **postfix)

    return progress, bar
