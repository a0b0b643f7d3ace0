"""Campaign execution: independent tasks on local worker processes, or on a Dask cluster.

A task is a picklable ``(function, spec)``; every flight is seeded by its spec, so the results
are identical whichever way the campaign ran (and in whatever order tasks finish: results come
back in task order). Local runs use all cores by default and show a progress bar with an
estimate of the time left; ``scheduler="tcp://host:port"`` sends the same tasks to a
``dask.distributed`` scheduler instead.
"""
from __future__ import annotations

import logging
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, Callable, Sequence

from tqdm import tqdm

from companion.base.threads import one_blas_thread

log = logging.getLogger(__name__)


def default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def run_tasks(fn: Callable[[dict], Any], specs: Sequence[dict], *, workers: int | None = None,
              scheduler: str | None = None, progress: bool = True, desc: str = "flights") -> list:
    """Run ``fn(spec)`` for every spec; return the results in the order of ``specs``."""
    specs = list(specs)
    if not specs:
        return []
    bar = tqdm(total=len(specs), desc=desc, disable=not progress, unit="task", smoothing=0.1)
    results: list = [None] * len(specs)
    try:
        if scheduler:
            _run_dask(fn, specs, scheduler, results, bar)
        elif (workers or default_workers()) <= 1 or len(specs) == 1:
            for i, s in enumerate(specs):
                results[i] = fn(s)
                bar.update()
        else:
            with ProcessPoolExecutor(max_workers=workers or default_workers(),
                                     initializer=_worker_init) as pool:
                futs = {pool.submit(fn, s): i for i, s in enumerate(specs)}
                for f in as_completed(futs):
                    results[futs[f]] = f.result()
                    bar.update()
    finally:
        bar.close()
    return results


def _worker_init() -> None:
    # one BLAS thread per worker: the workers are the parallelism. (Environment variables set here
    # came too late: a forked worker has numpy's OpenBLAS loaded already, with a thread per core.)
    one_blas_thread()


def _run_dask(fn, specs, scheduler, results, bar) -> None:
    try:
        from dask.distributed import Client, as_completed as das_completed
    except ImportError as err:  # pragma: no cover - optional dependency
        raise RuntimeError("--scheduler needs dask.distributed: pip install 'ftc-companion[cluster]'") from err
    log.info("sending %d tasks to the Dask scheduler at %s", len(specs), scheduler)
    with Client(scheduler, timeout="20s") as client:
        futs = client.map(fn, specs, pure=False)
        index = {f.key: i for i, f in enumerate(futs)}
        for f in das_completed(futs):
            results[index[f.key]] = f.result()
            bar.update()
