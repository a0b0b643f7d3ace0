"""One BLAS thread per process.

Every matrix this project factors or multiplies is small (the AEKF's 18 x 18 covariance, the NMPC's
12 x 12 preconditioner, the ESN's reservoir), far below the size at which a second BLAS thread
pays. But OpenBLAS starts a thread per core at import, and the threads it wakes for a call spin
for a while after it before they sleep: CPU taken from whatever shares the machine (the other
campaign worker, the simulator, a camera pipeline on a companion board). Measured on the 2-core
development machine, a realistic-plant Fig. 3 flight in-process, three pairs alternating in one
process: 1.88 / 2.38 / 2.10 s of CPU in 1.77 / 2.28 / 2.00 s of wall time with two threads (the
excess is the spinning: 6 % of a profile's samples), CPU time equal to wall time with one. What
it did not measurably change: the Fig. 3 sweep's wall time (its two workers are CPU-bound on the
NMPC's solves) and the live loop's latency (``benchmarks/loop.py``, within the run-to-run
spread; docs/performance.md).

``threadpoolctl`` sets the limit at run time in every BLAS and OpenMP library already loaded
(numpy's OpenBLAS), which an environment variable cannot do once numpy is imported; the
environment variables are for the libraries loaded later (scipy's OpenBLAS, which numba's linear
algebra loads at its first call) and for child processes.
"""
from __future__ import annotations

import os

_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def one_blas_thread() -> str:
    """Limit every loaded BLAS / OpenMP library of this process to one thread; returns what was
    limited (for the logs), e.g. ``"openblas 2 -> 1, openblas 2 -> 1"``."""
    from threadpoolctl import threadpool_info, threadpool_limits

    for name in _VARS:
        os.environ[name] = "1"
    before = [(lib.get("internal_api", "?"), lib.get("num_threads")) for lib in threadpool_info()]
    threadpool_limits(limits=1)
    return ", ".join(f"{api} {n} -> 1" for api, n in before) or "no BLAS library loaded"
