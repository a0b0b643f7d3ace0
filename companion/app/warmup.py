"""Compiled kernels ready before the first flight, and what start-up cost.

The core's kernels are numba functions with ``cache=True``: the first process that calls one
compiles it (seconds each on a small board) and writes the machine code to the cache directory
(:mod:`companion.base.kernel_cache`: ``~/.cache/ftc-companion/numba-<hash of the sources>``, or
``NUMBA_CACHE_DIR`` when that is set). Later processes load it from there; a changed source gives
a fresh directory, so no kernel is ever loaded compiled from older code.

:func:`warm_up` drives every kernel a live control step uses on throwaway objects (a pipeline
of its own with its own NMPC, estimator and detector: the flight's objects are not touched), so
that a live flight never compiles or loads code in a control period. ``companion run`` calls it
before connecting and reports how long it took; ``companion warmup`` (at install or first
start) calls it for every estimator, detector and output a flight can use, so the first
``companion run`` loads instead of compiling.

:func:`process_age_s` is the time since this process started (from ``/proc``), the reference of
the start-up figures.
"""
from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np

from companion.base.config import load
from companion.base.layout import NX, PZ

_T_IMPORT = time.monotonic()


def process_age_s() -> float:
    """Seconds since this process started (Linux ``/proc``; else since this module was imported)."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rpartition(")")[2].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return max(0.0, uptime - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return time.monotonic() - _T_IMPORT


def _hover_rows(model, n: int = 6) -> list[tuple[float, np.ndarray]]:
    """Time-stamped 9-channel rows of a vehicle hovering at 1 m with a little noise (seeded)."""
    rng = np.random.default_rng(0)
    rows = []
    for k in range(n):
        y = np.zeros(9)
        y[8] = 1.0
        y += 1e-3 * rng.standard_normal(9)
        if k % 2:
            y[6:9] = np.nan  # a row without position, as at 50 Hz under a 100 Hz loop
        rows.append(((k + 1) * model.dt, y))
    return rows


def warm_up(model, controller, estimator: str, anomaly: str, r_nominal=None, mission=None) -> float:
    """Run the kernels of a live step (detector screen, estimator predict/update, model step,
    NMPC solve with and without the thrust-bound rows, hover-margin check) on objects of their
    own; returns the seconds it took (compilation or cache loading)."""
    from companion.core.estimation import make_estimator
    from companion.core.nmpc import NMPC
    from companion.assemble import detector_for
    from companion.core.pipeline import FTCPipeline
    from companion.core.trajectories import make_trajectory
    from companion.base.config import HoverRef

    t0 = time.perf_counter()
    cfg = load("estimator", kind=estimator)
    est = make_estimator(model, cfg)
    det = detector_for(anomaly)
    traj = mission if mission is not None else make_trajectory(HoverRef(type="hover"))
    r = np.array(cfg.r_diag) if r_nominal is None else np.asarray(r_nominal, float)
    pipe = FTCPipeline(model, NMPC(model, controller), traj, est, det, r_nominal=r)
    x0 = np.zeros(NX)
    x0[PZ] = 1.0
    pipe.reset(x0, t=0.0)
    for t, y in _hover_rows(model):
        pipe.observe(t, y)
        pipe.command(t + 0.5 * model.dt, budget_ms=math.inf)
        pipe.prepare()  # the live loop's preparation of the next step, after its setpoint
    # a start far from the reference drives SLSQP against the thrust bounds (its second pass)
    far = x0.copy()
    far[10] = -5.0
    pipe.nmpc.solve(far, model.hover_thrust(), np.zeros(model.n_motors), traj.horizon(
        0.0, model.dt, controller.horizon_np, controller.reference_preview), math.inf)
    pipe.nmpc.fallback(np.zeros(model.n_motors))
    from companion.core.isolation import warm_kernels

    warm_kernels(model)  # the onset isolator's first window comes seconds into a flight
    return time.perf_counter() - t0


def numba_dispatchers() -> dict[str, object]:
    """Every numba dispatcher of the core modules the live loop imports, by ``module.name``."""
    import importlib

    from numba.core.registry import CPUDispatcher

    out = {}
    for mod in ("companion.core.model", "companion.core.nmpc.kernels", "companion.core.nmpc.callbacks",
                "companion.core.estimation", "companion.core.anomaly.kernels", "companion.core.isolation"):
        m = importlib.import_module(mod)
        for name, obj in vars(m).items():
            if isinstance(obj, CPUDispatcher) and obj.__module__ == mod:
                out[f"{mod}.{name}"] = obj
    return out


def cache_dirs() -> list[str]:
    """Where numba keeps the compiled kernels of the core modules (one directory per module)."""
    dirs = set()
    for d in numba_dispatchers().values():
        cache = getattr(d, "_cache", None)
        path = getattr(cache, "_cache_path", None)
        if path:
            dirs.add(str(path))
    return sorted(dirs)


def warm_all(controller_presets=None) -> dict:
    """``companion warmup``: every estimator (aekf, ekf) and detector (esn, lpf, none) on the
    shipped vehicle and controller presets; returns what it did and where the cache is."""
    
    from companion.core.model import Model

    t0 = time.perf_counter()
    scn = load("scenario", "hover")
    model = Model.from_config(load("vehicle", scn.vehicle))
    presets = controller_presets or [scn.controller]
    runs = []
    for preset in presets:
        ctrl = load("controller", preset)
        for est in ("aekf", "ekf"):
            for det in ("esn", "lpf", "none"):
                runs.append({"controller": ctrl.preset, "estimator": est, "anomaly": det,
                             "s": round(warm_up(model, ctrl, est, det), 3)})
    return {"total_s": round(time.perf_counter() - t0, 3), "runs": runs, "cache_dirs": cache_dirs(),
            "numba_cache_dir_env": os.environ.get("NUMBA_CACHE_DIR"),
            "package_dir_writable": os.access(Path(__file__).resolve().parents[1] / "core", os.W_OK)}


__all__ = ["warm_up", "warm_all", "process_age_s", "numba_dispatchers", "cache_dirs"]
