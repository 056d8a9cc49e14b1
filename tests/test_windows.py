"""Windows of a grid stream: cut, paste, and the subscriber's rules (schemas/windows.py)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas import GridMap, GridSpec, GridWindow, decode, encode
from schemas.windows import GridAssembler, WindowMismatchError, apply_window, crop_window

SPEC = GridSpec(origin_x=0.0, origin_y=0.0, resolution=0.25, width=9, height=7)


def grid(seq: int, rng: np.random.Generator, spec: GridSpec = SPEC) -> GridMap:
    occ = rng.integers(-1, 101, spec.shape).astype(np.int8)
    alpha = rng.random(spec.shape, dtype=np.float32)
    return GridMap(
        stamp_ns=seq, spec=spec, layers={"occ": occ, "alpha": alpha},
        kinds={"occ": "occupancy", "alpha": "angle_rad"}, seq=seq,
    )  # fmt: skip


windows = st.tuples(st.integers(0, 7), st.integers(0, 7), st.integers(0, 9), st.integers(0, 9)).map(
    lambda t: (min(t[0], t[1]), max(t[0], t[1]), min(t[2], t[3]), max(t[2], t[3]))
)


@settings(max_examples=50, deadline=None)
@given(st.lists(windows, min_size=1, max_size=8), st.integers(0, 1000))
def test_windows_applied_in_order_reproduce_the_latest_grid(
    wins: list[tuple[int, int, int, int]], seed: int
) -> None:
    rng = np.random.default_rng(seed)
    first = grid(1, rng)
    state = {k: np.array(v) for k, v in first.layers.items()}
    asm = GridAssembler()
    assert asm.push(first)
    pure = first
    for n, w in enumerate(wins, start=2):
        new = grid(n, rng)  # the producer's map after update n: changed only inside w
        i0, i1, j0, j1 = w
        for k, arr in state.items():
            arr[i0:i1, j0:j1] = new.layers[k][i0:i1, j0:j1]
        latest = GridMap(
            stamp_ns=n, spec=SPEC, layers={k: v.copy() for k, v in state.items()},
            kinds=dict(first.kinds), seq=n, window=w,
        )  # fmt: skip
        win = decode(encode(crop_window(latest)), GridWindow)  # through the wire
        assert win.shape == (i1 - i0, j1 - j0)
        pure = apply_window(pure, win)
        assert asm.push(win)
    got = asm.grid
    assert got is not None
    for k, v in state.items():
        np.testing.assert_array_equal(got.layers[k], v)
        np.testing.assert_array_equal(pure.layers[k], v)
    assert got.seq == pure.seq == len(wins) + 1
    # apply_window never wrote into the first grid
    assert not np.shares_memory(pure.layers["occ"], first.layers["occ"]) or len(wins) == 0


def test_window_bytes_follow_the_window_not_the_map() -> None:
    spec = GridSpec(origin_x=0.0, origin_y=0.0, resolution=0.25, width=400, height=400)
    g = grid(1, np.random.default_rng(0), spec)
    full = len(encode(g))
    small = len(encode(crop_window(g, (0, 40, 0, 40))))
    assert small < full / 80  # 1 % of the cells, plus the envelope


def test_assembler_rules() -> None:
    rng = np.random.default_rng(1)
    asm = GridAssembler()
    g1 = grid(5, rng)
    win = crop_window(grid(4, rng), (0, 2, 0, 2))
    assert not asm.push(win)  # before any full grid
    assert asm.orphans == 1
    assert asm.push(g1)
    assert not asm.push(win)  # seq 4 <= 5: stale
    assert asm.stale == 1
    other = GridSpec(origin_x=1.0, origin_y=0.0, resolution=0.25, width=9, height=7)
    assert not asm.push(crop_window(grid(9, rng, other), (0, 1, 0, 1)))  # another extent
    assert asm.orphans == 2
    # A restarted producer (seq from 1 again, newer stamps) is taken.
    restarted = GridMap(
        stamp_ns=100, spec=SPEC, layers=dict(g1.layers), kinds=dict(g1.kinds), seq=1
    )
    assert asm.push(restarted)
    assert asm.seq == 1
    old = GridMap(stamp_ns=50, spec=SPEC, layers=dict(g1.layers), kinds=dict(g1.kinds), seq=1)
    assert not asm.push(old)  # no newer by seq or stamp
    wrong = GridWindow(
        stamp_ns=200, spec=SPEC, window=(0, 1, 0, 1), layers={"occ": np.zeros((1, 1), np.float32)},
        kinds={"occ": "angle_rad"}, seq=2,
    )  # fmt: skip
    assert not asm.push(wrong)
    assert asm.mismatched == 1
    with pytest.raises(WindowMismatchError, match="occ"):
        apply_window(g1, wrong)


def test_grid_window_validation() -> None:
    with pytest.raises(ValueError, match=r"GridWindow\.window"):
        GridWindow(stamp_ns=0, spec=SPEC, window=(0, 8, 0, 1), layers={}, kinds={})
    with pytest.raises(ValueError, match=r"shape must be \(2, 3\)"):
        GridWindow(
            stamp_ns=0, spec=SPEC, window=(0, 2, 0, 3),
            layers={"a": np.zeros((7, 9), np.float32)}, kinds={"a": "angle_rad"},
        )  # fmt: skip
    with pytest.raises(ValueError, match="no window"):
        crop_window(grid(1, np.random.default_rng(0)))


def test_a_lost_window_is_mended_by_the_idle_refresh_at_the_same_seq() -> None:
    """The service's idle refresh (MapPublisher.refresh) re-sends the map as a full grid
    with the seq of the last window; a subscriber that lost a window (DROP) takes it."""
    rng = np.random.default_rng(2)
    g1 = grid(1, rng)
    producer = {k: np.array(v) for k, v in g1.layers.items()}
    lossy, clean = GridAssembler(), GridAssembler()
    for asm in (lossy, clean):
        assert asm.push(g1)
    for seq, w in ((2, (0, 3, 0, 3)), (3, (4, 7, 5, 9))):
        new = grid(seq, rng)
        i0, i1, j0, j1 = w
        for k, arr in producer.items():
            arr[i0:i1, j0:j1] = new.layers[k][i0:i1, j0:j1]
        msg = crop_window(
            GridMap(stamp_ns=seq, spec=SPEC, layers=producer, kinds=dict(g1.kinds), seq=seq), w
        )
        if seq == 3:  # window 2 never reached this subscriber
            assert lossy.push(msg)
        assert clean.push(msg)
    assert lossy.seq == clean.seq == 3
    assert not np.array_equal(lossy.grid.layers["occ"], producer["occ"])  # type: ignore[union-attr]
    refresh = GridMap(
        stamp_ns=3, spec=SPEC, layers={k: v.copy() for k, v in producer.items()},
        kinds=dict(g1.kinds), seq=3,
    )  # fmt: skip
    for asm in (lossy, clean):
        assert asm.push(refresh)
        np.testing.assert_array_equal(asm.grid.layers["occ"], producer["occ"])  # type: ignore[union-attr]
    # The same full grid twice is not news.
    assert not lossy.push(refresh)
    assert lossy.stale == 1


def _producer_stream(
    rng: np.random.Generator, n: int, full_every: int
) -> tuple[list[GridMap | GridWindow], dict[str, np.ndarray]]:
    """A producer as service/pipelines/streams.py's GridStream publishes: one seq per
    update, each update a window of what changed, or (every ``full_every``-th) the
    full grid instead, carrying that update's change as its window. Returns the
    messages in the order sent and the producer's final layers."""
    g1 = grid(1, rng)
    producer = {k: np.array(v) for k, v in g1.layers.items()}
    out: list[GridMap | GridWindow] = [g1]
    for seq in range(2, n + 2):
        new = grid(seq, rng)
        i0, j0 = int(rng.integers(0, 5)), int(rng.integers(0, 7))  # in the 7 x 9 grid
        w = (i0, i0 + int(rng.integers(1, 4)), j0, j0 + int(rng.integers(1, 4)))
        for k, arr in producer.items():
            arr[w[0] : w[1], w[2] : w[3]] = new.layers[k][w[0] : w[1], w[2] : w[3]]
        full = GridMap(
            stamp_ns=seq, spec=SPEC, layers={k: v.copy() for k, v in producer.items()},
            kinds=dict(g1.kinds), seq=seq, window=w,
        )  # fmt: skip
        out.append(full if seq % full_every == 0 else crop_window(full, w))
    return out, producer


def test_a_full_grid_overtaken_by_windows_keeps_its_change_and_theirs() -> None:
    """Full grids and windows go on two keys (streams.py: the advanced publisher and
    the window key), and a 480 kB grid arrives after the 5 kB window sent just after
    it. Taken with the newer windows pasted again, nothing is lost; rejected as
    stale (as before), that update's cells were lost until a full grid came in
    order."""
    rng = np.random.default_rng(5)
    sent, producer = _producer_stream(rng, 40, full_every=5)
    # Each full grid after the first arrives after the next two windows.
    arrived = list(sent)
    for k in range(len(arrived) - 3, 0, -1):
        if isinstance(arrived[k], GridMap):
            arrived.insert(k + 2, arrived.pop(k))
    assert [m.seq for m in arrived] != [m.seq for m in sent]
    asm = GridAssembler()
    for m in arrived:
        asm.push(m)
    assert asm.replayed > 0
    assert asm.stale == 0
    for k, arr in producer.items():
        np.testing.assert_array_equal(asm.grid.layers[k], arr)  # type: ignore[union-attr]
    assert asm.seq == sent[-1].seq


def test_an_overtaken_full_grid_whose_windows_left_the_log_is_stale() -> None:
    """With one window logged, a full grid overtaken by two windows cannot be mended
    over (the first left the log): it is refused (stale) and the windows stay."""
    rng = np.random.default_rng(6)
    sent, _ = _producer_stream(rng, 4, full_every=3)  # 1 full, 2 window, 3 full, 4, 5 windows
    full1, w2, full3, w4, w5 = sent
    assert isinstance(full3, GridMap)
    asm = GridAssembler(log_windows=1)
    for m in (full1, w2, w4, w5):  # w4 leaves the log when w5 comes
        assert asm.push(m)
    assert not asm.push(full3)
    assert asm.stale == 1
    assert asm.seq == 5
    # With the log long enough the same order loses nothing.
    asm2 = GridAssembler()
    for m in (full1, w2, w4, w5, full3):
        assert asm2.push(m)
    assert asm2.replayed == 2
    # A full grid older than the one held is stale whatever the log holds.
    assert not asm2.push(full1)
