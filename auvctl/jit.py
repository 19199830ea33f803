"""Compiled kernels built once per process, with the numpy code as the fallback.

`auvctl.plant_kernel`, `auvctl.estimator.ekf` and `auvctl.controller.fast_kernel` each
compile a few plain functions with numba on first use (`LazyKernel`), most of them calling
the equations of `auvctl.dynamics`. They follow the same rules, kept here once:

- numba is imported only then (importing a module that has kernels compiles nothing);
- an environment variable set to ``numpy`` selects the numpy reference, and a numba that is
  missing or fails never ends a run: the reference is exact;
- `compile_kernels` compiles a function together with the plain ``auvctl`` functions it
  calls (found by name in its globals, then theirs), so a kernel is written as ordinary
  Python and its callees are compiled, not copied;
- the compiled code is cached on disk in a folder named after a hash of the source files
  of the kernels and of every callee (`cache_folder`). numba's own cache checks only the
  file that defines the function it compiled; a kernel that calls `auvctl.dynamics` would
  keep the code of an older `auvctl.dynamics` from its cache. With the hash in the folder's
  name, an edit to any of the files sends the kernels to a fresh folder, and the stale
  cache is never read. The folder is ``auvctl-<hash>`` under ``NUMBA_CACHE_DIR`` when that
  is set, else under the ``__pycache__`` next to the kernels' module, else under numba's
  user-wide cache folder; when none is writable the kernels are compiled in memory.
  Folders of older hashes are left behind (a few megabytes each; delete them at will).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import types
import warnings
from collections.abc import Callable, Sequence
from typing import Any


def kernel_functions(roots: Sequence[types.FunctionType], package: str = "auvctl"
                     ) -> list[types.FunctionType]:
    """``roots`` and every plain function of ``package`` they call, callees first.

    A callee is a global name of a function's code bound, in its module, to a plain
    Python function of a module of ``package``, or an attribute of such a module bound to
    one (``dynamics.rotation``).
    """
    order: list[types.FunctionType] = []
    seen: set[int] = set()

    def visit(f: types.FunctionType) -> None:
        if id(f) in seen:
            return
        seen.add(id(f))
        direct, via = _callees(f, package)
        for g in [*direct.values(), *(h for _, attrs in via.values() for h in attrs.values())]:
            visit(g)
        order.append(f)

    for f in roots:
        visit(f)
    return order


def _ours(obj: object, package: str) -> bool:
    return (obj.__name__ if isinstance(obj, types.ModuleType)
            else getattr(obj, "__module__", None) or "").split(".")[0] == package


def _callees(f: types.FunctionType, package: str) -> tuple[dict, dict]:
    """``({name: function}, {name: (module, {attribute: function})})`` of `kernel_functions`."""
    names = f.__code__.co_names
    direct, via = {}, {}
    for name in names:
        g = f.__globals__.get(name)
        if isinstance(g, types.FunctionType) and g is not f and _ours(g, package):
            direct[name] = g
        elif isinstance(g, types.ModuleType) and _ours(g, package):
            attrs = {a: h for a in names
                     if isinstance(h := getattr(g, a, None), types.FunctionType)
                     and _ours(h, package)}
            if attrs:
                via[name] = (g, attrs)
    return direct, via


def _bound(f: types.FunctionType, compiled: dict[int, Any], package: str
           ) -> types.FunctionType:
    """``f`` with its callees' names bound to their compiled versions (``f`` itself when
    it calls none): a copy of the function with new globals, the module attributes on a
    stand-in module."""
    direct, via = _callees(f, package)
    if not (direct or via):
        return f
    glob = dict(f.__globals__)
    glob.update({name: compiled[id(g)] for name, g in direct.items()})
    for name, (module, attrs) in via.items():
        stand_in = types.ModuleType(module.__name__)
        for a, g in attrs.items():
            setattr(stand_in, a, compiled[id(g)])
        glob[name] = stand_in
    return _copy(f, glob)


def _copy(f: types.FunctionType, glob: dict[str, Any], name: str | None = None
          ) -> types.FunctionType:
    """``f``'s code with the globals ``glob``, named ``name`` (default: as ``f``, its
    qualified name too), in ``f``'s module."""
    out = types.FunctionType(f.__code__, glob, name or f.__name__, f.__defaults__)
    out.__qualname__ = f.__qualname__ if name is None else name
    out.__module__ = f.__module__
    return out


def rebound(f: types.FunctionType, name: str, **callees: types.FunctionType
            ) -> types.FunctionType:
    """A copy of ``f`` named ``name`` whose global names ``callees`` are bound to other
    functions (the same code calling another callee), in CPython and for
    `compile_kernels` (which compiles the new callees with it). The name keeps numba's
    cache of the copy apart from the original's."""
    return _copy(f, dict(f.__globals__, **callees), name)


def source_hash(functions: Sequence[types.FunctionType]) -> str:
    """A hash (16 hex digits) of the contents of the files that define ``functions``."""
    digest = hashlib.sha256()
    for path in sorted({f.__code__.co_filename for f in functions}):
        digest.update(os.path.basename(path).encode())
        with open(path, "rb") as fh:
            digest.update(fh.read())
    return digest.hexdigest()[:16]


def cache_folder(functions: Sequence[types.FunctionType]) -> str | None:
    """The writable folder the kernels made of ``functions`` are cached in (module
    docstring), or None when no candidate is writable."""
    import numba

    name = f"auvctl-{source_hash(functions)}"
    if numba.config.CACHE_DIR:
        bases = [numba.config.CACHE_DIR]
    else:
        from numba.misc.appdirs import AppDirs

        here = os.path.dirname(os.path.abspath(functions[-1].__code__.co_filename))
        bases = [os.path.join(here, "__pycache__"),
                 AppDirs(appname="numba", appauthor=False).user_cache_dir]
    for base in bases:
        path = os.path.join(base, name)
        try:
            os.makedirs(path, exist_ok=True)
            tempfile.TemporaryFile(dir=path).close()
        except OSError:
            continue
        return path
    return None


def compile_kernels(roots: Sequence[types.FunctionType], package: str = "auvctl") -> tuple:
    """``roots`` compiled with numba (``nogil``, ``fastmath`` off), each calling the
    compiled versions of its callees in ``package`` (`kernel_functions`); cached in
    `cache_folder`, or compiled in memory when no folder is writable or numba finds no
    cache locator."""
    import numba

    functions = kernel_functions(roots, package)
    folder = cache_folder(functions)

    def build(cache: bool) -> tuple:
        compiled: dict[int, Any] = {}
        for f in functions:  # callees first
            compiled[id(f)] = numba.njit(cache=cache, nogil=True)(_bound(f, compiled, package))
        return tuple(compiled[id(f)] for f in roots)

    if folder is None:
        return build(False)
    before = numba.config.CACHE_DIR
    numba.config.CACHE_DIR = folder  # read by numba's cache locator at decoration
    try:
        return build(True)
    except RuntimeError:  # "no locator available": numba cannot cache after all
        return build(False)
    finally:
        numba.config.CACHE_DIR = before


class LazyKernel:
    """A compiled function (or tuple of them), compiled on the first call of `get`.

    Parameters
    ----------
    what : str
        What it is, for the warning ("the compiled plant").
    env_var : str
        ``env_var=numpy`` makes `get` return None: the numpy reference is used.
    compile : callable
        Imports numba and returns the compiled kernel(s) (`compile_kernels`).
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
