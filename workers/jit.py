"""A numba kernel compiled with LLVM's SLP vectoriser on, for that kernel alone.

Numba turns the SLP ("superword-level parallelism") vectoriser off for
everything (numba PR #8852: LLVM miscompiled some code with it). One of our
kernels gains from it and from nothing else: ``accumulate_moments`` adds ten
adjacent float64 moments per point, which SLP packs into a few vector loads,
adds and stores (measured here: 1.33 -> 1.10 ms for the kernel on the
OS1-128 scan). So it is switched on for that kernel only (and the helper it
calls, compiled with it), while numba compiles it, and the kernel's output
is tested bit for bit against its numpy reference (tests/test_geometry.py),
which is what would catch a miscompilation.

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
    """``njit(cache=cache, nogil=True)(fn)``, each signature compiled with SLP on.

    Use it as a decorator. ``cache=False`` keeps the build in memory only
    (then ``inspect_llvm`` can show it: numba cannot inspect cached code)."""

    def __init__(self, fn: Callable[..., Any], *, cache: bool = True) -> None:
        self.py_func = fn
        self._dispatcher = njit(cache=cache, nogil=True)(fn)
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

    def inspect_llvm(self) -> dict[Any, str]:
        """The optimised LLVM IR of each compiled signature (for tests)."""
        return dict(self._dispatcher.inspect_llvm())
