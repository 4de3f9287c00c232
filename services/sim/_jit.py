"""numba's `njit`, or a no-op stand-in when numba is missing or SAR_SIM_NOJIT=1 (debugging).

The simulator's inner kernels are written as plain scalar Python so that they run either way;
compiled they are about 100x faster, which is what makes rtf >= 50 possible.
"""
from __future__ import annotations

import os

try:
    if os.environ.get("SAR_SIM_NOJIT", "") == "1":
        raise ImportError("disabled by SAR_SIM_NOJIT=1")
    from numba import njit as _numba_njit
    JIT = True
except ImportError:  # pragma: no cover - exercised only without numba
    _numba_njit = None
    JIT = False


def njit(fn):
    """Compile `fn` in nopython mode with an on-disk cache (first import compiles, later
    processes load the cached machine code)."""
    if _numba_njit is None:
        return fn
    return _numba_njit(cache=True, fastmath=False, nogil=True)(fn)
