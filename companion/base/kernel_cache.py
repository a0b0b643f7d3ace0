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
import re
import shutil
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


_VERSION_DIR = re.compile(r"numba-[0-9a-f]{16}")


def _tree_bytes(d: Path) -> int:
    total = 0
    for p in d.rglob("*"):
        try:
            if p.is_file() and not p.is_symlink():
                total += p.stat().st_size
        except OSError:
            pass
    return total


def prune_other_versions() -> dict:
    """Remove the kernel caches of other versions of the code from the user cache: every
    ``numba-<hash>`` directory there but this code's (each holds that version's numba cache and
    its ahead-of-time module, about 10 MB for one installation; every upgrade makes a new one,
    and nothing else ever removes the old). Only the directories this module names are touched,
    and nothing when ``NUMBA_CACHE_DIR`` is the user's own choice. A process of another version
    that is running keeps the module it has loaded, but would compile again on its next start.

    Returns what was done: ``removed`` (directory names), ``freed_mb``, ``kept`` (this code's),
    ``errors`` (a directory that could not be removed, with the reason), or ``skipped`` with the
    reason."""
    own = os.environ.get("NUMBA_CACHE_DIR")
    root = _user_cache()
    mine = f"numba-{current_hash()}"
    if own and Path(own).resolve() != (root / mine).resolve():
        return {"skipped": f"NUMBA_CACHE_DIR is set ({own}): that cache is the user's to manage"}
    out = {"root": str(root), "kept": mine, "removed": [], "freed_mb": 0.0, "errors": []}
    try:
        entries = sorted(root.iterdir())
    except FileNotFoundError:
        return out
    except OSError as err:
        out["errors"].append(f"{root}: {err.strerror or err}")
        return out
    freed = 0
    for d in entries:
        if d.name == mine or not _VERSION_DIR.fullmatch(d.name) or d.is_symlink() or not d.is_dir():
            continue
        size = _tree_bytes(d)
        try:
            shutil.rmtree(d)
        except OSError as err:
            out["errors"].append(f"{d}: {err.strerror or err}")
            continue
        out["removed"].append(d.name)
        freed += size
    out["freed_mb"] = round(freed / 1e6, 1)
    return out
