"""The numba cache of services/sim is keyed on every kernel module, not on each file alone."""
import shutil
from pathlib import Path

import services.sim._jit as jit


def test_digest_changes_with_any_kernel_module(tmp_path):
    src = Path(jit.__file__).parent
    for name in ("_jit.py", "dynamics.py", "inner_loop.py", "config.py"):
        shutil.copy(src / name, tmp_path / name)
    before = jit.kernel_sources_digest(tmp_path)
    # a callee's file changes: the caller's cached machine code must not be reused
    (tmp_path / "inner_loop.py").write_text((tmp_path / "inner_loop.py").read_text() + "\n# edit\n")
    after = jit.kernel_sources_digest(tmp_path)
    assert after != before
    # a module that compiles nothing does not invalidate the cache
    (tmp_path / "config.py").write_text((tmp_path / "config.py").read_text() + "\n# edit\n")
    assert jit.kernel_sources_digest(tmp_path) == after


def test_cache_dir_is_under_the_digest():
    assert jit._cache_dir().name == jit.kernel_sources_digest()
    assert jit._cache_dir().parent.name == "numba"
    if jit.JIT:
        import numba
        assert Path(numba.config.CACHE_DIR).name == jit.kernel_sources_digest()


def test_njit_compiles_with_numba_and_passes_the_function_through_without():
    def twice(x):
        return 2.0 * x

    compiled = jit.njit(twice)
    assert compiled(1.5) == 3.0
    if jit.JIT:
        assert compiled is not twice and hasattr(compiled, "signatures")
        assert compiled.signatures          # compiled for the float it was called with
    else:
        assert compiled is twice
