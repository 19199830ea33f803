"""Compiled kernels built once per process, with the numpy code as the fallback.

`auvctl.plant_kernel` and `auvctl.controller.fast_kernel` each compile a few functions with
numba on first use. Both follow the same rules, kept here once: numba is imported only
then, the compiled code is cached on disk when some cache folder is writable (and compiled
in memory when none is), an environment variable set to ``numpy`` selects the numpy
reference, and a numba that is missing or fails never ends a run: numpy is exact.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable
from typing import Any


def njit_cached(build: Callable[[bool], Any]) -> Any:
    """``build(cache)`` with ``cache=True``, or ``cache=False`` when numba finds no writable
    cache folder ("no locator available": it raises RuntimeError when compiling)."""
    try:
        return build(True)
    except RuntimeError:
        return build(False)


class LazyKernel:
    """A compiled function (or tuple of them), compiled on the first call of `get`.

    Parameters
    ----------
    what : str
        What it is, for the warning ("the compiled plant").
    env_var : str
        ``env_var=numpy`` makes `get` return None: the numpy reference is used.
    compile : callable
        Imports numba and returns the compiled kernel(s).
    fallback : str
        What is used instead, for the warning ("the numpy plant").
    """

    def __init__(self, what: str, env_var: str, compile: Callable[[], Any], fallback: str):
        self.what, self.env_var, self.fallback = what, env_var, fallback
        self._compile = compile
        self._kernel: Any = None
        #: why the kernel cannot be had (None: not tried yet, or compiled)
        self.unavailable: str | None = None

    def get(self) -> Any:
        """The compiled kernel, or None (numba missing or failed, or numpy asked for)."""
        if os.environ.get(self.env_var, "").strip().lower() == "numpy":
            return None
        if self._kernel is None and self.unavailable is None:
            try:
                self._kernel = self._compile()
            except ImportError:
                self.unavailable = "numba is not installed"
            except Exception as exc:  # a broken numba must not end a run
                self.unavailable = f"{type(exc).__name__}: {exc}"
                warnings.warn(f"auvctl: {self.what} is unavailable ({self.unavailable}); "
                              f"using {self.fallback}", RuntimeWarning, stacklevel=3)
        return self._kernel


def kernels_from(steps: int, after: int) -> int:
    """The step a run of ``steps`` steps switches to a compiled kernel at, given the
    default switch ``after``: 0 when the run reaches ``after`` (it pays for numba's load
    either way, so it may as well take the kernel from the start), else ``after`` (never
    reached: the run stays on numpy and never imports numba)."""
    return 0 if steps >= after else after
