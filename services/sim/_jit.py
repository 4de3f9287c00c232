"""numba's `njit`, or a no-op stand-in when numba is missing or SAR_SIM_NOJIT=1 (debugging).

The simulator's inner kernels are written as plain scalar Python so that they run either way;
compiled they are about 100x faster, which is what makes rtf >= 50 possible.

The on-disk cache lives under a directory named by a hash of every kernel module's source.
numba keys a cached function on its own file only, so a kernel that calls one from another file
(`dynamics.advance` calls `inner_loop.inner_loop_update`) would otherwise keep running the old
callee after that file changes.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

try:
    if os.environ.get("SAR_SIM_NOJIT", "") == "1":
        raise ImportError("disabled by SAR_SIM_NOJIT=1")
    import numba
    from numba import njit as _numba_njit
    JIT = True
except ImportError:  # pragma: no cover - exercised only without numba
    _numba_njit = None
    JIT = False


def kernel_sources_digest(package_dir: Path = Path(__file__).parent) -> str:
    """A hash of this file and of every module beside it that compiles with it."""
    h = hashlib.sha256()
    for path in sorted(package_dir.glob("*.py")):
        text = path.read_bytes()
        if path.name == Path(__file__).name or b"._jit import" in text:
            h.update(path.name.encode() + b"\0" + text + b"\0")
    return h.hexdigest()[:16]


def _cache_dir() -> Path:
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "sar" / "numba" / kernel_sources_digest()


if JIT:
    try:
        _dir = _cache_dir()
        _dir.mkdir(parents=True, exist_ok=True)
        if os.access(_dir, os.W_OK):
            numba.config.CACHE_DIR = str(_dir)
    except OSError:  # pragma: no cover - no writable home: numba's own default
        pass


def njit(fn):
    """Compile `fn` in nopython mode with an on-disk cache (first import compiles, later
    processes load the cached machine code)."""
    if _numba_njit is None:
        return fn
    return _numba_njit(cache=True, fastmath=False, nogil=True)(fn)
