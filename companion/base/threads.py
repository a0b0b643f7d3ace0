"""One BLAS thread per process.

Every matrix this project factors or multiplies is small (the AEKF's 18 x 18 covariance, the NMPC's
12 x 12 preconditioner, the ESN's reservoir), far below the size at which a second BLAS thread
pays. But OpenBLAS starts a thread per core at import, and each one it wakes for a call spins
for a while after it before it sleeps: CPU taken from the control loop, from the other campaign
worker, from the simulator beside them. Measured on the 2-core development machine:

- a realistic-plant Fig. 3 flight in-process used 4.38 s of CPU in 4.23 s of wall time with
  OpenBLAS's default (the spinning threads: 6 % of the samples of a profile), 3.81 s in 3.94 s
  with one thread;
- the live loop against sim-bridge (``benchmarks/loop.py --pin 1 --rt-priority 50``, two pairs
  alternating): latency p99 2.09 / 2.34 ms with one thread against 2.55 / 2.89 ms, NMPC solve p99
  0.54 / 0.49 ms against 0.73 / 0.65 ms.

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
