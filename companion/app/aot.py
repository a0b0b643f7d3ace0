"""The flight's kernels compiled ahead of time into one extension module, and loading it.

Why: a process that runs numba-compiled code has numba and LLVM in memory (about 150 MB of the
flight process's 200, docs/performance.md) and spends a second importing them; a board has
little of either. numba's ahead-of-time compiler (``numba.pycc``) writes the same numba code,
compiled by the same LLVM, into a plain CPython extension that needs neither at run time.

:func:`build` (``companion warmup``): first the JIT warm-up of every estimator, detector and
output (:func:`companion.app.warmup.warm_all`), which leaves each kernel's numba dispatcher with
the argument types a flight calls it with; then each kernel called with one set of types is
exported under that signature (its own Python source, so the compiled code is numba's for the
same function and types), and the NLopt callbacks as C functions whose addresses the loader takes
(a small subclass of pycc's module compiler makes their C wrappers visible). A kernel with
several signatures (compile-time constants) is only called from other kernels, which carry it
inside them. It needs a C compiler and the Python headers (pycc compiles numba's runtime into the
module); where they are missing it says so and the JIT cache still serves.

:func:`load` (``companion run``): the module of *these* sources (the directory and the manifest
are keyed by the hash of every source file, :func:`companion.base.kernel_cache.aot_dir`), handed
to :func:`companion.core.jit.use_aot` before the core is imported.
"""
from __future__ import annotations

import contextlib
import ctypes
import importlib.machinery
import importlib.util
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from companion.base import kernel_cache

MODULE = "ftc_kernels"
MANIFEST = "manifest.json"
_loaded: dict = {}  # what load() loaded in this process


class AotError(RuntimeError):
    """The ahead-of-time module could not be built or loaded (the message says why)."""


def _literal_free(sig) -> bool:
    from numba.core import types

    return not any(isinstance(a, types.Literal) for a in sig.args)


@contextlib.contextmanager
def _visible_callbacks(names: list[str], found: dict[str, str]):
    """pycc's module compiler with the C wrappers of the callbacks ``names`` (qualified) left
    visible in the shared object (pycc hides every symbol but the module's init); ``found``
    receives ``qualname -> symbol``."""
    from numba.pycc import cc as pycc_cc
    from numba.pycc import compiler as pycc_compiler

    base = pycc_compiler.ModuleCompiler

    def mangled(q: str) -> str:  # numba's Itanium-style mangling of the function's dotted path
        return "".join(f"{len(part)}{part}" for part in q.split("."))

    class _Compiler(base):
        def _cull_exports(self):
            lib = super()._cull_exports()
            for fn in lib.get_defined_functions():
                for q in names:
                    if fn.name.startswith("cfunc.") and mangled(q) in fn.name:
                        fn.visibility = "default"
                        found[q] = fn.name
            return lib

    pycc_cc.ModuleCompiler = _Compiler
    try:
        yield
    finally:
        pycc_cc.ModuleCompiler = base


def build(out_dir: Path | None = None, controller_presets=None, warm: bool = True) -> dict:
    """Compile the flight's kernels ahead of time into ``out_dir`` (default
    :func:`companion.base.kernel_cache.aot_dir`), after warming every one with numba
    (:func:`companion.app.warmup.warm_all`; ``warm=False``: this process has done it already).
    Returns what it did; raises :class:`AotError` with the reason when the module cannot be
    built."""
    from companion.app.warmup import numba_dispatchers, warm_all
    from companion.core import jit

    if jit.mode() != "jit":
        raise AotError("the ahead-of-time build needs numba's kernels (this process loaded the AOT module)")
    if warm:
        warm_all(controller_presets)
    try:
        from numba.pycc import CC
    except ImportError as err:  # a numba without its AOT compiler
        raise AotError(f"numba's ahead-of-time compiler is not available: {err}") from None
    from companion.core.nmpc.callbacks import CALLBACKS

    out = Path(out_dir) if out_dir is not None else kernel_cache.aot_dir()
    cc = CC(MODULE)
    # for this machine's CPU, as numba's JIT compiles (the module is built where it flies: the
    # install step on the board); pycc's default, a generic x86-64, measured 2-3 % slower on the
    # NMPC's solve here (223-231 against 217-222 us median, the JIT 219-222 us)
    cc.target_cpu = "host"
    exported, not_exported = [], {}  # the latter: used by other kernels only, or not in flight
    for qual, d in sorted(numba_dispatchers().items()):
        sigs = [s for s in d.nopython_signatures if _literal_free(s)]
        if len(sigs) == 1:
            cc.export(jit.export_name(qual), sigs[0])(d.py_func)
            exported.append(qual)
        else:
            not_exported[qual] = len(d.nopython_signatures)
    if not exported:
        raise AotError("no kernel has been called yet: nothing to export (warm them first)")
    for qual, (cf, sig) in CALLBACKS.items():
        cc.export(jit.export_name(qual), sig)(cf._pyfunc)
    found: dict[str, str] = {}
    build_dir = Path(tempfile.mkdtemp(prefix="ftc-aot-"))
    t1 = time.perf_counter()
    try:
        cc.output_dir = str(build_dir)
        with _visible_callbacks(list(CALLBACKS), found):
            try:
                cc.compile()
            except Exception as err:  # noqa: BLE001 - a compiler, header or linker problem: report it
                raise AotError(f"compiling the kernel module failed ({type(err).__name__}: {err}); a C "
                               "compiler and the Python headers are needed (e.g. gcc, python3-dev)") from None
        missing = sorted(set(CALLBACKS) - set(found))
        if missing:
            raise AotError(f"the NLopt callbacks' C functions were not found in the module: {missing}")
        so = build_dir / cc.output_file
        manifest = {"source_hash": kernel_cache.current_hash(), "file": so.name, "callbacks": found,
                    "exported": exported, "not_exported": not_exported, "python": sys.version.split()[0],
                    "numba": _numba_version()}
        (build_dir / MANIFEST).write_text(json.dumps(manifest, indent=1))
        out.mkdir(parents=True, exist_ok=True)
        # each file copied beside its place and renamed over it: a flight that has the old module
        # mapped keeps its own inode, and a reader never sees half a file
        for f in (so, build_dir / MANIFEST):
            tmp = out / f".{f.name}.{os.getpid()}.tmp"  # two warm-ups at once do not write one file
            shutil.copy2(f, tmp)
            tmp.replace(out / f.name)
    except OSError as err:
        raise AotError(f"cannot write the kernel module to {out}: {err}") from None
    finally:
        shutil.rmtree(build_dir, ignore_errors=True)
    return {"dir": str(out), "module": so.name, "exported": len(exported), "not_exported": sorted(not_exported),
            "compile_s": round(time.perf_counter() - t1, 3)}


def _numba_version() -> str:
    import numba

    return numba.__version__


def load(directory: Path | None = None) -> dict:
    """Load the AOT module of these sources and hand it to :func:`companion.core.jit.use_aot`.
    Returns ``{"dir", "module", "exported"}``; raises :class:`AotError` saying what is missing or
    stale (nothing is loaded then: the caller flies numba's kernels)."""
    from companion.core import jit

    if _loaded:  # this process has it already (a benchmark that selected before the CLI did)
        return dict(_loaded)
    d = Path(directory) if directory is not None else kernel_cache.aot_dir()
    mf = d / MANIFEST
    if not mf.is_file():
        raise AotError(f"no ahead-of-time kernels in {d} (run `companion warmup`)")
    try:
        m = json.loads(mf.read_text())
        file, callbacks = d / m["file"], dict(m["callbacks"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise AotError(f"{mf}: unreadable manifest ({err}); run `companion warmup` again") from None
    if m.get("source_hash") != kernel_cache.current_hash():
        raise AotError(f"{d}: built from other sources ({m.get('source_hash')}, these are "
                       f"{kernel_cache.current_hash()}); run `companion warmup` again")
    if not file.name.endswith(tuple(importlib.machinery.EXTENSION_SUFFIXES)):
        raise AotError(f"{file}: not an extension module of this Python ({sys.version.split()[0]})")
    if jit.kernels_made():
        raise AotError("the core's kernels were made before the module could be loaded (companion.core "
                       "imported first): numba's kernels fly")
    try:
        spec = importlib.util.spec_from_file_location(MODULE, file)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        lib = ctypes.CDLL(str(file))
        addresses = {q: ctypes.cast(lib[sym], ctypes.c_void_p).value for q, sym in callbacks.items()}
    except (ImportError, OSError, AttributeError) as err:
        raise AotError(f"{file}: cannot load it ({err}); run `companion warmup` again") from None
    jit.use_aot(mod, addresses)
    _loaded.update({"dir": str(d), "module": file.name, "exported": len(m.get("exported", []))})
    return dict(_loaded)


def select(kind: str) -> dict:
    """``companion run``'s choice of kernels: ``aot`` (the module, or an AotError), ``jit``
    (numba), ``auto`` (the module where it is built for these sources, else numba, with the
    reason). Returns ``{"kernels": "aot" | "jit", ...}``."""
    if kind == "jit":
        return {"kernels": "jit", "why": "asked for"}
    try:
        return {"kernels": "aot", **load()}
    except AotError as err:
        if kind == "aot":
            raise
        return {"kernels": "jit", "why": str(err)}


__all__ = ["build", "load", "select", "AotError", "MODULE"]
