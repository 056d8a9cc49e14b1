"""One map stream on the bus: the full grid at a low rate, the changed window otherwise.

A :class:`GridStream` owns two keys: ``map/<layer>`` (a :class:`GridMap`,
published by a caching advanced publisher, so a subscriber that joins late
and asks for history gets the last full grid at once) and
``map/<layer>/window`` (a :class:`GridWindow` per update, bytes in
proportion to the window). Both share one ``seq`` counter, so a subscriber
(:class:`schemas.windows.GridAssembler`) can tell stale from new.

A full grid goes out instead of a window when one is due (``full_hz``), on
the first update, and whenever the grid's spec changed (the map grew: old
windows no longer line up). Changes that a rate cap held back are merged
into the pending window, so none is lost between two publications.

With a :class:`~service.runtime.put_thread.PutThread` (the service's streams) the
puts leave the event loop, and both publishers use CongestionControl DROP,
as rmw_zenoh's KEEP_LAST publishers do: a monitor whose link stalls (a
stopped process, a saturated uplink) misses grids, which its assembler sees
as a ``seq`` gap and mends with the next full grid (at ``full_hz``), and the
service's loop never waits for it. Without one (tests, tools) the puts
block on the caller's thread, as before.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from schemas.codec import encode
from schemas.grid import GridSpec
from schemas.messages import GridMap, GridWindow
from service.runtime.bus import Bus, Congestion
from service.runtime.keys import Keys
from service.runtime.put_thread import PutThread
from workers.grid import Window

__all__ = ["GridStream", "LayerSource"]

#: Windows waiting for the put thread, per stream, before the oldest is dropped: many,
#: since a window lost costs its cells until the next full grid (the thread waits
#: only while Zenoh's DROP does, milliseconds).
_WINDOW_DEPTH = 256

#: The layers of an update: whole (H, W) arrays, or a function that makes them for a
#: window (None: the whole grid), so derived layers are computed on the window only.
LayerSource = Mapping[str, Any] | Callable[[Window | None], Mapping[str, Any]]


def _make(layers: LayerSource, window: Window | None) -> dict[str, Any]:
    if callable(layers):
        return dict(layers(window))
    if window is None:
        return dict(layers)
    return {k: v[window.slices] for k, v in layers.items()}


class GridStream:
    """Full grids and windows of one map layer group (see the module docstring).

    Counters: ``fulls``, ``windows``, ``full_bytes``, ``window_bytes``.
    """

    def __init__(
        self,
        bus: Bus,
        key: str,
        *,
        full_hz: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        put_thread: PutThread | None = None,
        put_timer: Callable[[float], None] | None = None,
    ) -> None:
        """``put_timer``: called with each put's submit-to-sent time (ms), on the
        put thread (with a put thread only)."""
        if not full_hz > 0:
            msg = f"full_hz must be > 0, got {full_hz}"
            raise ValueError(msg)
        self.key = key
        self.window_key = Keys.window(key)
        self._puts = put_thread
        self._put_timer = put_timer
        congestion: Congestion = "block" if put_thread is None else "drop"
        self._full = bus.advanced_publisher(key, cache=1, congestion=congestion)
        self._win = bus.publisher(self.window_key, congestion=congestion)
        self._period_s = 1.0 / full_hz
        self._clock = clock
        self._last_full = -float("inf")
        self._spec: GridSpec | None = None
        self._pending = Window.none()
        self.seq = 0
        self.fulls = 0
        self.windows = 0
        self.windows_since_full = 0
        self.full_bytes = 0
        self.window_bytes = 0

    def mark(self, changed: Window, spec: GridSpec) -> None:
        """Note that ``changed`` (cells of ``spec``) changed; published with the next put."""
        if spec != self._spec:
            # The map grew or moved: windows in the old cells are meaningless.
            self._spec = spec
            self._last_full = -float("inf")
            self._pending = Window.none()
        self._pending = self._pending.union(changed)

    @property
    def pending(self) -> bool:
        return not self._pending.empty

    def publish(
        self,
        spec: GridSpec,
        layers: LayerSource,
        kinds: dict[str, str],
        changed: Window,
        *,
        stamp_ns: int,
        attachment: bytes | None = None,
    ) -> GridMap | GridWindow | None:
        """Publish ``changed`` (plus what is pending) as a window, or the full grid if due.

        ``layers``: the full (H, W) arrays, or a :data:`LayerSource` function;
        a window's layers are copied out (contiguous). Returns the message
        sent (None if nothing changed).
        """
        self.mark(changed, spec)
        if self._pending.empty:
            return None
        self.seq += 1
        w = self._pending
        now = self._clock()
        msg: GridMap | GridWindow
        if now - self._last_full >= self._period_s:
            window = (w.i0, w.i1, w.j0, w.j1)
            msg = self._put_full(
                spec,
                _make(layers, None),
                kinds,
                stamp_ns=stamp_ns,
                window=window,
                attachment=attachment,
            )
        else:
            msg = GridWindow(
                stamp_ns=stamp_ns, spec=spec, window=(w.i0, w.i1, w.j0, w.j1),
                layers={k: np.ascontiguousarray(v) for k, v in _make(layers, w).items()},
                kinds=kinds, seq=self.seq,
            )  # fmt: skip
            data = encode(msg)
            self._send(self._win, self.window_key, data, attachment, depth=_WINDOW_DEPTH)
            self.windows += 1
            self.windows_since_full += 1
            self.window_bytes += len(data)
        self._pending = Window.none()
        return msg

    def publish_full(
        self,
        spec: GridSpec,
        layers: LayerSource,
        kinds: dict[str, str],
        *,
        stamp_ns: int,
        attachment: bytes | None = None,
    ) -> GridMap:
        """Publish the full grid now (with what is pending as its window)."""
        self.mark(Window.none(), spec)
        w = self._pending
        if not w.empty:
            self.seq += 1
        self._pending = Window.none()
        return self._put_full(
            spec,
            _make(layers, None),
            kinds,
            stamp_ns=stamp_ns,
            window=(w.i0, w.i1, w.j0, w.j1),
            attachment=attachment,
        )

    def _put_full(
        self,
        spec: GridSpec,
        layers: dict[str, Any],
        kinds: dict[str, str],
        *,
        stamp_ns: int,
        window: tuple[int, int, int, int],
        attachment: bytes | None,
    ) -> GridMap:
        msg = GridMap(
            stamp_ns=stamp_ns, spec=spec, layers=layers, kinds=kinds, seq=self.seq, window=window
        )
        data = encode(msg)
        # One full grid waiting is enough: a newer one has every cell of an older.
        self._send(self._full, self.key, data, attachment, depth=1)
        self._last_full = self._clock()
        self.fulls += 1
        self.windows_since_full = 0
        self.full_bytes += len(data)
        return msg

    def _send(
        self, pub: Any, topic: str, data: bytes, attachment: bytes | None, *, depth: int
    ) -> None:
        if self._puts is None:
            pub.put(data, attachment=attachment)
            return
        timer = self._put_timer
        if timer is None:
            self._puts.submit(topic, lambda: pub.put(data, attachment=attachment), depth=depth)
            return
        t0 = time.perf_counter()

        def put() -> None:
            pub.put(data, attachment=attachment)
            timer((time.perf_counter() - t0) * 1e3)

        self._puts.submit(topic, put, depth=depth)

    def counters(self) -> dict[str, int]:
        return {
            "fulls": self.fulls,
            "windows": self.windows,
            "full_bytes": self.full_bytes,
            "window_bytes": self.window_bytes,
        }
