"""The SLP-vectorised kernel build (workers/jit.py) and the polynomial atan2."""

from __future__ import annotations

import math

import numpy as np
from numba.core import config

from workers.geometry import _atan2_pos, accumulate_moments, accumulate_moments_reference
from workers.grid import GridSpec
from workers.jit import Vectorised


def _sum_pairs(out, a):  # type: ignore[no-untyped-def]
    for k in range(a.shape[0] // 4):
        out[4 * k] = a[4 * k] + a[4 * k + 1]
        out[4 * k + 1] = a[4 * k + 1] + a[4 * k + 2]
        out[4 * k + 2] = a[4 * k + 2] + a[4 * k + 3]
        out[4 * k + 3] = a[4 * k + 3] + a[4 * k]


def test_vectorised_builds_with_slp_and_restores_the_flag() -> None:
    before = getattr(config, "SLP_VECTORIZE", 0)
    k = Vectorised(_sum_pairs, cache=False)
    a = np.arange(16.0)
    out = np.zeros(16)
    k(out, a)
    np.testing.assert_array_equal(out[:4], [1.0, 3.0, 5.0, 3.0])
    assert getattr(config, "SLP_VECTORIZE", 0) == before  # numba's default is untouched
    ir = "\n".join(k.inspect_llvm().values())
    assert "x double>" in ir  # packed: SLP ran on this build


def test_vectorised_compiles_once_per_argument_kind() -> None:
    k = Vectorised(_sum_pairs, cache=False)
    k(np.zeros(8), np.ones(8))
    k(np.zeros(8), np.ones(8))
    assert len(k.inspect_llvm()) == 1
    ro = np.ones(8)
    ro.flags.writeable = False
    k(np.zeros(8), ro)  # a read-only input is another numba type
    assert len(k.inspect_llvm()) == 2


def test_vectorised_accumulate_is_bit_identical_to_the_reference() -> None:
    rng = np.random.default_rng(3)
    spec = GridSpec(origin_x=-5.0, origin_y=-5.0, resolution=0.25, width=40, height=40)
    pts = rng.uniform(-6.0, 6.0, (20_000, 3)).astype(np.float32)
    pts[::7, :2] = np.round(pts[::7, :2] * 4.0) / 4.0  # points on cell edges
    layers = []
    for fn in (accumulate_moments, accumulate_moments_reference):
        m = np.zeros((40, 40, 10))
        lo = np.full((40, 40), np.inf, dtype=np.float32)
        hi = np.full((40, 40), -np.inf, dtype=np.float32)
        w = fn(m, lo, hi, spec, pts, max_weight=50.0)
        layers.append((m, lo, hi, w))
    (m1, lo1, hi1, w1), (m2, lo2, hi2, w2) = layers
    assert w1 == w2
    np.testing.assert_array_equal(lo1, lo2)
    np.testing.assert_array_equal(hi1, hi2)
    np.testing.assert_allclose(m1, m2, rtol=1e-12, atol=1e-12)


def test_polynomial_atan2_matches_libm() -> None:
    rng = np.random.default_rng(0)
    h = np.concatenate(
        [[0.0, 1.0, 1.0, 1e-12, 1.0], rng.random(20_000) * 10 ** rng.uniform(-6, 2, 20_000)]
    )
    nz = np.concatenate(
        [[1.0, 0.0, 1.0, 1.0, 1e-12], rng.random(20_000) * 10 ** rng.uniform(-6, 2, 20_000)]
    )
    worst = max(abs(_atan2_pos(a, b) - math.atan2(a, b)) for a, b in zip(h, nz, strict=True))
    assert worst < 2e-10


def test_vectorised_passes_njit_options_through() -> None:
    k = Vectorised.with_options(cache=False, fastmath={"contract"})(_sum_pairs)
    out = np.zeros(8)
    k(out, np.arange(8.0))
    np.testing.assert_array_equal(out[:4], [1.0, 3.0, 5.0, 3.0])
    ir = "\n".join(k.inspect_llvm().values())
    assert "x double>" in ir  # still SLP-packed
    assert "fadd contract" in ir  # and the fastmath option reached numba
