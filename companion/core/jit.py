"""How the core's compiled kernels are made: numba's JIT, or one module compiled ahead of time.

Every kernel of the core is a plain Python function under :func:`kernel`. By default that is
``numba.njit(cache=True)``: the first call compiles (or loads numba's cache) in this process,
which needs numba and LLVM in memory (about 150 MB of the flight process, docs/performance.md).

For flight, ``companion warmup`` also compiles the kernels ahead of time into one extension
module (:mod:`companion.app.aot`: numba's AOT compiler, the same numba code generation, no JIT
at run time), and ``companion run`` calls :func:`use_aot` with it *before* it imports the core.
:func:`kernel` then hands out the module's compiled functions, and numba is never imported: a
kernel the module does not hold (one no flight calls from Python) is compiled by numba the first
time it is called, so nothing breaks, only that process then loads numba
(:func:`jit_fallbacks` names them). The NLopt callbacks, C functions called by NLopt, come from
:func:`callback_address`.

The choice is made once per process, before the first :func:`kernel` runs; :func:`mode` says
which it was.
"""
from __future__ import annotations

import threading
from types import ModuleType

_aot: ModuleType | None = None
_addresses: dict[str, int] = {}
_decorated = False
_fallbacks: list[str] = []
_lock = threading.Lock()


def export_name(qualname: str) -> str:
    """The AOT module's name for the kernel ``module.function`` (dots are not allowed there)."""
    return qualname.replace(".", "__")


def use_aot(module: ModuleType, addresses: dict[str, int]) -> None:
    """Take the kernels from ``module`` (an extension built by :mod:`companion.app.aot`) and the
    NLopt callbacks' C addresses ``addresses`` (by ``module.function``). Must be called before
    any core module is imported; raises RuntimeError otherwise (the kernels already handed out
    would be numba's)."""
    global _aot, _addresses
    if _decorated:
        raise RuntimeError("use_aot() after the core's kernels were made: call it before importing companion.core")
    _aot, _addresses = module, dict(addresses)


def mode() -> str:
    """``aot`` (kernels from the ahead-of-time module) or ``jit`` (numba, compiled or cached)."""
    return "jit" if _aot is None else "aot"


def kernels_made() -> bool:
    """Whether a core module has made its kernels already (too late for :func:`use_aot`)."""
    return _decorated


def jit_fallbacks() -> list[str]:
    """Kernels that, in AOT mode, were not in the module and have been compiled by numba."""
    return list(_fallbacks)


class _LazyJit:
    """A kernel the AOT module does not hold: compiled by numba at its first call."""

    def __init__(self, fn):
        self.py_func = fn
        self._d = None
        self.__name__, self.__qualname__, self.__module__ = fn.__name__, fn.__qualname__, fn.__module__
        self.__doc__ = fn.__doc__

    def __call__(self, *args):
        d = self._d
        if d is None:
            with _lock:
                if self._d is None:
                    from numba import njit

                    _fallbacks.append(f"{self.__module__}.{self.__qualname__}")
                    self._d = njit(cache=True)(self.py_func)
                d = self._d
        return d(*args)


def kernel(fn):
    """The compiled form of the kernel ``fn`` (see the module's docstring)."""
    global _decorated
    _decorated = True
    if _aot is None:
        from numba import njit

        return njit(cache=True)(fn)
    compiled = getattr(_aot, export_name(f"{fn.__module__}.{fn.__qualname__}"), None)
    return _LazyJit(fn) if compiled is None else compiled


def callback_address(qualname: str, jit_callback) -> int:
    """The C address of the callback ``module.function``: from the AOT module in AOT mode, else
    ``jit_callback()``'s (a numba ``cfunc``, made on demand so that AOT mode never imports it)."""
    if _aot is not None:
        if qualname in _addresses:
            return _addresses[qualname]
        if qualname not in _fallbacks:  # a module without it: numba's, and said so like a kernel's
            _fallbacks.append(qualname)
    return jit_callback().address


__all__ = ["kernel", "use_aot", "mode", "kernels_made", "jit_fallbacks", "callback_address", "export_name"]
