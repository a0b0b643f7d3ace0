"""The figure registry: every experiment draws its figures from its saved arrays, never from a live run.

An experiment module registers one drawer per result kind, the ``kind`` its ``summary.json``
names (a single flight's summary names none: ``flight``)::

    @figures.register("fault-sweep")
    def plot_fault_sweep(d: Path) -> list[Path]: ...

:func:`redraw` (``companion plot DIR``) reads the directory's kind and calls its drawer. The
drawers are found by importing the modules of this package the first time a kind is not yet
known, so this module imports no experiment and an experiment imports no other one to be drawn.
"""
from __future__ import annotations

import importlib
import json
import pkgutil
from pathlib import Path
from typing import Callable

Drawer = Callable[[Path], "list[Path]"]

_DRAWERS: dict[str, Drawer] = {}


def register(kind: str) -> Callable[[Drawer], Drawer]:
    """Decorator: ``fn(d)`` draws the figures of a result directory of ``kind`` (returns their paths)."""
    def deco(fn: Drawer) -> Drawer:
        old = _DRAWERS.get(kind)
        if old is not None and (old.__module__, old.__qualname__) != (fn.__module__, fn.__qualname__):
            raise ValueError(f"figure kind {kind!r} is drawn by {old.__module__}.{old.__qualname__} already, "
                             f"not also by {fn.__module__}.{fn.__qualname__}")
        _DRAWERS[kind] = fn
        return fn
    return deco


def _discover() -> None:
    """Import every module of the package: each registers the kinds it draws."""
    for m in pkgutil.iter_modules([str(Path(__file__).parent)]):
        importlib.import_module(f"{__package__}.{m.name}")


def kinds() -> list[str]:
    """Every result kind that has figures."""
    _discover()
    return sorted(_DRAWERS)


def drawer(kind: str) -> Drawer:
    """The registered drawer of ``kind``; ValueError naming the known kinds if there is none."""
    if kind not in _DRAWERS:
        _discover()
    if kind not in _DRAWERS:
        raise ValueError(f"no figures for result kind {kind!r} (kinds with figures: {', '.join(sorted(_DRAWERS))})")
    return _DRAWERS[kind]


def kind_of(d: str | Path) -> str:
    """The kind a result directory's ``summary.json`` names (``flight`` when it names none)."""
    d = Path(d)
    if not d.is_dir():
        raise ValueError(f"{d}: not a result directory")
    p = d / "summary.json"
    summary = json.loads(p.read_text()) if p.exists() else {}
    return summary.get("kind", "flight")


def redraw(d: str | Path) -> list[Path]:
    """Redraw the figures of a result directory from its saved arrays (dispatch on its kind)."""
    d = Path(d)
    return drawer(kind_of(d))(d)


def pyplot():
    """matplotlib's pyplot on the file-only Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
