"""Changed windows of a grid stream: cut one out of a grid, paste one into a grid.

A map producer publishes, per stream (``map/traversability``, ``map/slope``,
...), the full :class:`~schemas.messages.GridMap` at a low rate and a
:class:`~schemas.messages.GridWindow` for every update in between. Windows
carry absolute cell values, not differences, so a subscriber that missed one
is wrong only in that window's cells, and only until the next full grid.

Rules a subscriber follows (:class:`GridAssembler` implements them):

* a full grid replaces what it holds unless it is older (a lower ``seq``
  and no newer stamp: a restarted producer counts from 1 again) or the same
  full grid again. A full grid with the ``seq`` of the window last pasted is
  taken: the producer's idle refresh (``MapPublisher.refresh``) sends one,
  and it mends a subscriber that lost a window before it;
* full grids and windows travel on two keys, so a full grid can arrive after
  windows newer than it (a 480 kB grid takes longer than a 5 kB window).
  Such a full grid, newer than the one held, is still taken, and the windows
  pasted since with a higher ``seq`` are pasted again on top of it: the cells
  it changed (a full grid goes out instead of that update's window) are not
  lost (rejected as stale, they were lost until the next full grid that came
  in order). Only if the log of recent windows no longer holds them all is
  it stale;
* a window applies only on top of a grid of the same ``spec`` (when the map
  grows the producer sends a full grid first) and only if its ``seq`` is
  newer than the grid's (an older window is stale: dropped);
* a window before any full grid is dropped (nothing to paste it into).

Pure functions over messages: no I/O, no clock.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec
from schemas.messages import GridMap, GridWindow

__all__ = ["GridAssembler", "WindowMismatchError", "apply_window", "crop_window"]

Window = tuple[int, int, int, int]


class WindowMismatchError(ValueError):
    """A window that does not fit the grid it was applied to (spec or layers differ)."""


def crop_window(grid: GridMap, window: Window | None = None) -> GridWindow:
    """The window message for ``window`` (default ``grid.window``) of ``grid``.

    The layers are copies (contiguous), so the result stays valid when the
    producer's arrays change afterwards. ``seq`` and ``stamp_ns`` are the grid's.
    """
    win = window if window is not None else grid.window
    if win is None:
        msg = "crop_window: the grid has no window and none was given"
        raise ValueError(msg)
    i0, i1, j0, j1 = win
    return GridWindow(
        stamp_ns=grid.stamp_ns,
        spec=grid.spec,
        window=(i0, i1, j0, j1),
        layers={k: np.ascontiguousarray(v[i0:i1, j0:j1]) for k, v in grid.layers.items()},
        kinds=dict(grid.kinds),
        seq=grid.seq,
    )


def _check_fits(grid: GridMap, win: GridWindow) -> None:
    if win.spec != grid.spec:
        msg = f"window seq {win.seq} is for grid {win.spec}, not {grid.spec}"
        raise WindowMismatchError(msg)
    missing = sorted(set(win.layers) - set(grid.layers))
    if missing:
        msg = f"window seq {win.seq} has layers {missing} that the grid lacks"
        raise WindowMismatchError(msg)
    for name in win.layers:
        if win.kinds[name] != grid.kinds[name] or win.layers[name].dtype != grid.layers[name].dtype:
            msg = (
                f"window seq {win.seq} layer {name!r} is {win.kinds[name]} "
                f"{win.layers[name].dtype}, the grid's is {grid.kinds[name]} "
                f"{grid.layers[name].dtype}"
            )
            raise WindowMismatchError(msg)


def apply_window(full: GridMap, win: GridWindow) -> GridMap:
    """``full`` with ``win`` pasted in: a new grid (``full`` is not modified).

    The result has ``win``'s ``seq``, ``stamp_ns`` and ``window``. Layers the
    window does not carry are shared with ``full``, not copied. Raises
    :class:`WindowMismatchError` if the spec, a layer's kind or dtype differ.
    For a stream of windows on a large map use :class:`GridAssembler`, which
    pastes in place instead of copying the changed layers each time.
    """
    _check_fits(full, win)
    i0, i1, j0, j1 = win.window
    layers: dict[str, npt.NDArray[np.generic]] = dict(full.layers)
    for name, part in win.layers.items():
        out = full.layers[name].copy()
        out[i0:i1, j0:j1] = part
        layers[name] = out
    return GridMap(
        stamp_ns=win.stamp_ns,
        spec=full.spec,
        layers=layers,
        kinds=dict(full.kinds),
        seq=win.seq,
        window=win.window,
    )


class GridAssembler:
    """The latest grid of one stream, kept from full grids and windows (see the module rules).

    Holds writable copies of the layers and pastes windows in place (a
    window costs its own size, not the map's). Counts what it did in
    ``fulls``, ``windows``, ``stale`` (older than the grid), ``orphans``
    (before any full grid or for another spec), ``mismatched`` and
    ``replayed`` (windows pasted again over a full grid that came after them).
    """

    def __init__(self, *, log_windows: int = 256) -> None:
        """log_windows: how many recent windows are kept to paste again over a
        full grid that arrives after them (see the module rules)."""
        self._layers: dict[str, npt.NDArray[np.generic]] = {}
        self._grid: GridMap | None = None  # the last full grid (metadata; layers are ours)
        self._latest: tuple[int, int, Window] | None = None  # (stamp, seq, window) since it
        self._built: GridMap | None = None
        # The windows pasted since the full grid held, oldest first (seq ascending),
        # to paste again over a full grid that arrives after them; the newest
        # ``log_windows``. ``_log_cut``: the highest seq that left the log.
        self._log: deque[GridWindow] = deque()
        self._log_cut = -1
        self.log_windows = log_windows
        self.fulls = 0
        self.replayed = 0
        self.windows = 0
        self.stale = 0
        self.orphans = 0
        self.mismatched = 0

    @property
    def grid(self) -> GridMap | None:
        """The latest grid (its arrays are this assembler's: copy to keep), or None."""
        base = self._grid
        if base is None or self._latest is None:
            return base
        if self._built is None:
            stamp_ns, seq, window = self._latest
            self._built = GridMap(
                stamp_ns=stamp_ns,
                spec=base.spec,
                layers=self._layers,
                kinds=base.kinds,
                seq=seq,
                window=window,
            )
        return self._built

    @property
    def spec(self) -> GridSpec | None:
        """The spec of the grid held (cheap: :attr:`grid` builds a message), or None."""
        return None if self._grid is None else self._grid.spec

    @property
    def seq(self) -> int | None:
        """``seq`` of the latest full grid or window taken, None before the first grid."""
        if self._grid is None:
            return None
        return self._grid.seq if self._latest is None else self._latest[1]

    def _stamp(self) -> int:
        if self._grid is None:
            return -1
        return self._grid.stamp_ns if self._latest is None else self._latest[0]

    def push(self, msg: GridMap | GridWindow) -> bool:
        """Take a full grid or a window; True if the held grid changed."""
        if isinstance(msg, GridMap):
            held, held_stamp = self.seq, self._stamp()
            # A restarted producer counts from 1 again: its grids are newer by stamp.
            # At the seq of the last window pasted, a full grid is the idle refresh: it
            # holds every cell, so it mends a window lost on the way (DROP).
            same = msg.seq == held and self._latest is None
            replay: list[GridWindow] = []
            if held is not None and (msg.seq < held or same) and msg.stamp_ns <= held_stamp:
                if not self._overtaken(msg):
                    self.stale += 1
                    return False
                # Newer than the full grid held, older than windows pasted since:
                # take it, then those windows again (they are newer than it).
                replay = [w for w in self._log if w.seq > msg.seq]
            self._layers = {k: np.array(v) for k, v in msg.layers.items()}
            self._grid = GridMap(
                stamp_ns=msg.stamp_ns,
                spec=msg.spec,
                layers=self._layers,
                kinds=dict(msg.kinds),
                seq=msg.seq,
                window=msg.window,
            )
            self._latest = None
            self._built = None
            self._log.clear()
            self._log_cut = msg.seq
            self.fulls += 1
            for w in replay:
                if self._paste(w):
                    self.replayed += 1
            return True
        return self._paste(msg)

    def _overtaken(self, msg: GridMap) -> bool:
        """Whether ``msg``, older than the latest window, is newer than the full grid
        held and every window pasted after it is still in the log."""
        base = self._grid
        return (
            base is not None
            and self._latest is not None
            and msg.spec == base.spec
            and msg.seq > base.seq
            and msg.seq >= self._log_cut
        )

    def _paste(self, msg: GridWindow) -> bool:
        grid = self._grid
        if grid is None or msg.spec != grid.spec:
            self.orphans += 1
            return False
        if msg.seq <= (self.seq or 0):
            self.stale += 1
            return False
        try:
            _check_fits(grid, msg)
        except WindowMismatchError:
            self.mismatched += 1
            return False
        i0, i1, j0, j1 = msg.window
        for name, part in msg.layers.items():
            self._layers[name][i0:i1, j0:j1] = part
        # Built lazily by ``grid``: validating the whole map per window would cost O(map).
        self._latest = (msg.stamp_ns, msg.seq, msg.window)
        self._built = None
        self.windows += 1
        self._log.append(msg)
        while len(self._log) > self.log_windows:
            self._log_cut = self._log.popleft().seq
        return True

    def counters(self) -> dict[str, int]:
        return {
            "fulls": self.fulls,
            "windows": self.windows,
            "stale": self.stale,
            "orphans": self.orphans,
            "mismatched": self.mismatched,
            "replayed": self.replayed,
        }
