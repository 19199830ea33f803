"""`auvctl.jit`'s rules: kernels compiled with their callees, cached in a folder per hash of
the sources (so an edited callee is never taken from a stale cache), compiled in memory
when no folder is writable; and the filter under the same rules as the plant."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import fresh_python

pytest.importorskip("numba")

ROOT = str(Path(__file__).resolve().parents[1])

KERNEL = "from kern import callee\n\n\ndef g(x):\n    return callee.f(x) * 2.0\n"
PLAIN_KERNEL = "from kern.callee import f\n\n\ndef g(x):\n    return f(x) * 2.0\n"

#: compiled by `compile_kernels`: the value and whether it came from the cache
THROUGH_JIT = (
    "import kern.kernel as k\n"
    "from auvctl.jit import compile_kernels\n"
    "(g,) = compile_kernels((k.g,), package='kern')\n"
    "print(g(1.0), bool(g.stats.cache_hits))\n"
)
#: numba's cache alone, the callee compiled and bound by hand (the old way)
NUMBA_ALONE = (
    "import types, numba\n"
    "import kern.plain as k\n"
    "f = numba.njit(cache=True)(k.f)\n"
    "g = numba.njit(cache=True)(types.FunctionType(k.g.__code__, dict(k.g.__globals__, f=f),"
    " 'g'))\n"
    "print(g(1.0), bool(g.stats.cache_hits))\n"
)


def _package(tmp_path: Path) -> Path:
    pkg = tmp_path / "src" / "kern"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "callee.py").write_text("def f(x):\n    return x + 1.0\n")
    (pkg / "kernel.py").write_text(KERNEL)
    (pkg / "plain.py").write_text(PLAIN_KERNEL)
    return pkg


def _run(code: str, tmp_path: Path, cache: str) -> list[str]:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / cache),
               PYTHONPATH=os.pathsep.join((str(tmp_path / "src"), ROOT)))
    return fresh_python(code, env).split()


def test_an_edited_callee_is_not_taken_from_a_stale_cache(tmp_path):
    pkg = _package(tmp_path)
    assert _run(THROUGH_JIT, tmp_path, "jit") == ["4.0", "False"]  # compiled, cached
    assert _run(THROUGH_JIT, tmp_path, "jit") == ["4.0", "True"]  # from the cache
    assert _run(NUMBA_ALONE, tmp_path, "plain") == ["4.0", "False"]
    # the callee changes, its caller's file does not
    (pkg / "callee.py").write_text("def f(x):\n    return x + 2.0\n")
    assert _run(THROUGH_JIT, tmp_path, "jit") == ["6.0", "False"]  # a fresh folder
    assert _run(THROUGH_JIT, tmp_path, "jit") == ["6.0", "True"]
    assert len(list((tmp_path / "jit").glob("auvctl-*"))) == 2
    # what the hash guards against: numba's cache checks only the caller's own file
    assert _run(NUMBA_ALONE, tmp_path, "plain") == ["4.0", "True"]


def test_the_hash_covers_the_callees_file(tmp_path):
    from auvctl.jit import kernel_functions, source_hash

    pkg = _package(tmp_path)
    sys.path.insert(0, str(tmp_path / "src"))
    try:
        import kern.kernel as k

        functions = kernel_functions((k.g,), package="kern")
        assert [f.__name__ for f in functions] == ["f", "g"]
        before = source_hash(functions)
        (pkg / "callee.py").write_text("def f(x):\n    return x + 3.0\n")
        assert source_hash(functions) != before
    finally:
        sys.path.remove(str(tmp_path / "src"))
        for name in [m for m in sys.modules if m == "kern" or m.startswith("kern.")]:
            del sys.modules[name]


def test_no_writable_cache_folder_compiles_in_memory(tmp_path, monkeypatch):
    import numba

    from auvctl import dynamics
    from auvctl.jit import cache_folder, compile_kernels

    blocker = tmp_path / "a_file"
    blocker.write_text("")
    monkeypatch.setattr(numba.config, "CACHE_DIR", str(blocker / "cache"))
    assert cache_folder([dynamics.trig]) is None
    (trig,) = compile_kernels((dynamics.trig,))
    assert trig(0.0, 0.0, 0.0) == (1.0, 0.0, 1.0, 0.0, 1.0, 0.0)
    assert numba.config.CACHE_DIR == str(blocker / "cache")  # put back


# --- the filter under the rules -----------------------------------------------------------


def test_importing_the_estimators_compiles_nothing():
    code = ("import sys\n"
            "import auvctl.estimator, auvctl.estimator.ekf\n"
            "print('numba' in sys.modules)\n")
    assert fresh_python(code).strip() == "False"


def test_the_numpy_filter_is_the_compiled_one(vehicle, monkeypatch):
    from auvctl.estimator import ekf

    def run():
        f = ekf.ExtendedKalmanFilter(vehicle, 0.1, np.full(18, 1e-3), np.full(12, 1e-2),
                                     np.full(6, 10.0), substeps=4)
        rng = np.random.default_rng(0)
        x = np.concatenate(([0, 0, 5, 0.1, -0.2, 0.3], rng.normal(0, 0.5, 6)))
        out = [f.update(k, x + rng.normal(0, 1e-2, 12), rng.normal(0, 50, 6))
               for k in range(4)]
        return np.array(out), f.covariance

    assert ekf._kernels.get() is not None
    compiled = run()
    monkeypatch.setenv(ekf.ENV_VAR, "numpy")
    assert ekf.kernels() is ekf._PYTHON
    numpy = run()
    for a, b in zip(numpy, compiled, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max())


def test_a_failing_numba_leaves_the_numpy_filter(vehicle, monkeypatch):
    from auvctl.estimator import ekf
    from auvctl.jit import LazyKernel

    def broken():
        raise RuntimeError("LLVM is broken here")

    monkeypatch.setattr(ekf, "_kernels", LazyKernel("the compiled filter", ekf.ENV_VAR,
                                                    broken,
                                                    "the filter's CPython functions"))
    with pytest.warns(RuntimeWarning, match="the filter's CPython functions"):
        assert ekf.kernels() is ekf._PYTHON
    f = ekf.ExtendedKalmanFilter(vehicle, 0.1, np.full(18, 1e-3), np.full(12, 1e-2),
                                 np.full(6, 10.0), substeps=2)
    f.update(0, np.zeros(12), np.zeros(6))
    assert np.all(np.isfinite(f.update(1, np.zeros(12), np.zeros(6))))
