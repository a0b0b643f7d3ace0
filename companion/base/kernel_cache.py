"""Where numba keeps the compiled kernels: a directory named by the sources they come from.

numba invalidates a cached kernel when the file that defines it changes, but not when a kernel
it calls from another module (compiled into it) does. Measured here: after a change that only
touched callees, a cached caller kept the old code, and a rotor-loss flight landed at 1.65 m/s
where the same sources compiled afresh landed at 0.16 m/s. An upgrade that changes only a callee's
file would fly the old code the same way. So, unless ``NUMBA_CACHE_DIR`` is set, the cache is a
directory named by a hash of every source file of the two packages: any change gives a fresh one.
"""
from __future__ import annotations

import hashlib
import os
from functools import lru_cache
from pathlib import Path

PACKAGES = ("companion", "sim_bridge")


def source_hash(roots: list[Path]) -> str:
    """A hash of the path and content of every ``.py`` file under ``roots`` (sorted)."""
    h = hashlib.sha256()
    for root in roots:
        for p in sorted(root.rglob("*.py")):
            h.update(str(p.relative_to(root.parent)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


@lru_cache(maxsize=1)
def current_hash() -> str:
    """:func:`source_hash` of the installed ``companion`` and ``sim_bridge`` packages."""
    here = Path(__file__).resolve().parent.parent.parent  # the folder holding both packages
    return source_hash([here / p for p in PACKAGES if (here / p).is_dir()])


def aot_dir() -> Path:
    """Where the ahead-of-time kernel module of these sources lives (:mod:`companion.app.aot`):
    ``aot-<hash>`` in numba's cache directory (so ``NUMBA_CACHE_DIR`` moves both)."""
    base = configure() or str(_user_cache())  # configure(): NUMBA_CACHE_DIR, set or made
    return Path(base) / f"aot-{current_hash()}"


def _user_cache() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "ftc-companion"


def configure() -> str | None:
    """Point numba's cache at ``<user cache>/ftc-companion/numba-<hash>`` unless
    ``NUMBA_CACHE_DIR`` is already set (then that is used, as numba documents). Must run before
    numba is first imported; returns the directory, or None when it could not be made (numba then
    keeps its default)."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return os.environ["NUMBA_CACHE_DIR"]
    d = _user_cache() / f"numba-{current_hash()}"
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    os.environ["NUMBA_CACHE_DIR"] = str(d)
    return str(d)
