"""One BLAS thread in every process the project starts (companion.base.threads)."""
from __future__ import annotations

import json
import os
import subprocess
import sys

from companion.experiments.execution import run_tasks

_PROBE = """
import json, numpy
from companion.base.threads import one_blas_thread
one_blas_thread()
import scipy.linalg  # loaded after the call: the environment must limit it
from threadpoolctl import threadpool_info
print(json.dumps([[i["filepath"], i["num_threads"]] for i in threadpool_info()]))
"""


def _threads_of(code: str, env_threads: str = "2") -> list:
    # a user's 2 threads to start from (OpenBLAS takes at most one per core)
    env = dict(os.environ, OPENBLAS_NUM_THREADS=env_threads, OMP_NUM_THREADS=env_threads)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_every_blas_library_loaded_before_or_after_runs_one_thread():
    libs = _threads_of(_PROBE)
    assert len(libs) >= 2, f"numpy's and scipy's BLAS should both be loaded, saw {libs}"
    assert all(n == 1 for _, n in libs), f"BLAS threads after one_blas_thread: {libs}"
    if len(os.sched_getaffinity(0)) >= 2:  # without the call the probe sees 2: the check above can fail
        base = _threads_of(_PROBE.replace("one_blas_thread()\n", ""))
        assert any(n == 2 for _, n in base), f"the probe's baseline did not show 2 threads: {base}"


def _worker_threads(_spec: dict) -> list:
    from threadpoolctl import threadpool_info

    return [i["num_threads"] for i in threadpool_info()]


def test_campaign_workers_run_one_blas_thread():
    import threadpoolctl

    with threadpoolctl.threadpool_limits(limits=2):  # the parent as a user might have set it
        res = run_tasks(_worker_threads, [{}, {}], workers=2, progress=False)
    assert all(n == [1] * len(n) and n for n in res), f"BLAS threads in the workers: {res}"
