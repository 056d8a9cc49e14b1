"""A numba kernel compiled with LLVM's SLP vectoriser on, for that kernel alone.

Numba turns the SLP ("superword-level parallelism") vectoriser off for
everything (numba PR #8852: LLVM miscompiled some code with it). Two of our
kernels gain from it, written for it: the same expression on adjacent
float64 values, all loaded before any is stored (else the compiler must
assume a store may change a later load, and cannot pack them).

* ``accumulate_moments`` adds ten adjacent moments per point: a few vector
  loads, adds and stores (1.33 -> 1.10 ms for the kernel on the OS1-128 scan);
* the 3x3 fusion of ``fit_slope`` (``_fuse_window``) sums the weighted
  moments of nine neighbours into adjacent slots, four to a vector (its
  fusion pass 1.25 -> 1.10 ms on the same scan).

So it is switched on for those kernels only (and the helpers they call,
compiled with them), while numba compiles them, and their outputs are
tested against their numpy references (tests/test_geometry.py: bit for bit
for the accumulation), which is what would catch a miscompilation.

Numba reads ``config.SLP_VECTORIZE`` each time it builds a function's pass
pipeline; the switch is flipped under numba's global compiler lock, so no
other function compiles with it meanwhile. The on-disk cache does not record
the flag: only :class:`Vectorised` must call the dispatcher, or a plain call
could cache a plain build.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numba
import numpy as np
from numba import njit
from numba.core import config
from numba.core.compiler_lock import global_compiler_lock

__all__ = ["Vectorised"]


def _key(a: object) -> object:
    """What numba's type of an argument depends on, cheaply (no ``typeof``)."""
    if isinstance(a, np.ndarray):
        return (a.dtype.num, a.ndim, a.flags.c_contiguous, a.flags.f_contiguous, a.flags.writeable)
    return type(a)


class Vectorised:
    """``njit(cache=cache, nogil=True, **options)(fn)``, each signature compiled
    with SLP on.

    Use it as a decorator, bare or called with options (``fastmath=...``).
    ``cache=False`` keeps the build in memory only (then ``inspect_llvm`` can
    show it: numba cannot inspect cached code)."""

    def __init__(self, fn: Callable[..., Any], *, cache: bool = True, **options: Any) -> None:
        self.py_func = fn
        self._dispatcher = njit(cache=cache, nogil=True, **options)(fn)
        self._compiled: set[tuple[object, ...]] = set()

    def __call__(self, *args: Any) -> Any:
        key = tuple(_key(a) for a in args)
        if key not in self._compiled:
            self.compile(args)
            self._compiled.add(key)
        return self._dispatcher(*args)

    def compile(self, args: tuple[Any, ...]) -> None:
        """Compile (or load from the cache) the signature of ``args``, SLP on."""
        sig = tuple(numba.typeof(a) for a in args)  # type: ignore[no-untyped-call]
        with global_compiler_lock:
            before = getattr(config, "SLP_VECTORIZE", 0)
            setattr(config, "SLP_VECTORIZE", 1)  # noqa: B010 - not in numba's stubs
            try:
                self._dispatcher.compile(sig)
            finally:
                setattr(config, "SLP_VECTORIZE", before)  # noqa: B010

    @classmethod
    def with_options(cls, **options: Any) -> Callable[[Callable[..., Any]], Vectorised]:
        """A decorator: ``Vectorised(fn, **options)``."""
        return lambda fn: cls(fn, **options)

    def inspect_llvm(self) -> dict[Any, str]:
        """The optimised LLVM IR of each compiled signature (for tests)."""
        return dict(self._dispatcher.inspect_llvm())
