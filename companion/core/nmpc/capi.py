"""NLopt's SLSQP through its C API, with numba ``cfunc`` callbacks: no Python call per evaluation.

The ``nlopt`` package's extension module is linked with the NLopt library and exports its C API
(``nlopt_create``, ``nlopt_optimize``, ...). We load that same shared object with ctypes, so this
is exactly the NLopt (and version) that ``import nlopt`` gives, driven without the SWIG layer.
Through the Python API every evaluation costs a Python callback, two temporary arrays and a numba
dispatch of some thirty arguments, about 25 us, three times the 8 us of the cost-and-gradient
kernel itself. Here NLopt calls compiled code directly.

The objective and the constraints are C functions (:mod:`companion.core.nmpc.callbacks`: numba
cfuncs, or the same compiled ahead of time, :mod:`companion.core.jit`). All their data lives in
one float64 block (:class:`companion.core.nmpc.layout.Block`) whose address is NLopt's
``f_data``; the callbacks view that memory as an array and call the kernels the Python path calls
(:func:`companion.core.nmpc.kernels.block_objective`, ``block_constraints``).
:class:`SlsqpEpigraph` owns the block and the ``nlopt_opt`` handles.

If the C symbols are missing (a build of the ``nlopt`` package that does not export them),
:func:`available` is False and the caller uses the Python API instead.
"""
from __future__ import annotations

import ctypes
import importlib.util
import math
from functools import lru_cache

import numpy as np

from companion.core.jit import callback_address
from companion.core.nmpc.layout import Block

LD_SLSQP = 40  # nlopt_algorithm enum (nlopt.LD_SLSQP)
SUCCESS, STOPVAL, FTOL, XTOL, MAXEVAL, MAXTIME = 1, 2, 3, 4, 5, 6
FAILURE, INVALID_ARGS, OUT_OF_MEMORY, ROUNDOFF_LIMITED, FORCED_STOP = -1, -2, -3, -4, -5


@lru_cache(maxsize=1)
def _lib():
    spec = importlib.util.find_spec("nlopt._nlopt")
    if spec is None or not spec.origin:
        raise OSError("nlopt._nlopt extension not found")
    lib = ctypes.CDLL(spec.origin)
    vp, d, i, u = ctypes.c_void_p, ctypes.c_double, ctypes.c_int, ctypes.c_uint
    for name, res, args in (("nlopt_create", vp, [i, u]), ("nlopt_destroy", None, [vp]),
                            ("nlopt_set_min_objective", i, [vp, vp, vp]),
                            ("nlopt_add_inequality_mconstraint", i, [vp, u, vp, vp, vp]),
                            ("nlopt_set_ftol_rel", i, [vp, d]), ("nlopt_set_xtol_rel", i, [vp, d]),
                            ("nlopt_set_maxeval", i, [vp, i]), ("nlopt_set_maxtime", i, [vp, d]),
                            ("nlopt_optimize", i, [vp, vp, vp])):
        fn = getattr(lib, name)  # AttributeError if not exported
        fn.restype, fn.argtypes = res, args
    return lib


def _callback(name: str) -> int:
    """The C address of the callback ``name`` (objective | constraints)."""
    def jit():
        from companion.core.nmpc import callbacks

        return getattr(callbacks, name)

    return callback_address(f"companion.core.nmpc.callbacks.{name}", jit)


def available() -> bool:
    """True when NLopt's C API can be driven from here (the nlopt package exports its symbols)."""
    try:
        _lib()
    except (OSError, AttributeError):
        return False
    return True


class SlsqpEpigraph:
    """The NMPC's preconditioned epigraph problem (see :func:`companion.core.nmpc.kernels.epi_objective`)
    as two ``nlopt_opt`` handles over one data block, built once per controller: one with the
    thrust bounds as linear constraints (2 nz + n rows) and one with the n epigraph rows only.

    Fill :attr:`v` (:func:`companion.core.nmpc.kernels.stage`) before each :meth:`optimize`; the best iterate by the true cost is in ``v["best_z"]`` and ``v["stats"]``
    (``[cost, evaluations]``) afterwards, NLopt's final point in :attr:`x`.
    """

    def __init__(self, nz: int, nc: int, n: int, npred: int, *, horizon_soft: bool, dt: float, r: float,
                 rho: float, du_step: float, w_s: float, w_c: float, ftol_rel: float, xtol_rel: float,
                 max_eval: int, constraint_tol: float = 1e-8):
        self._lib = _lib()
        self.block = Block(nz, nc, n, npred, horizon_soft=horizon_soft, dt=dt, r=r, rho=rho, du_step=du_step,
                           w_s=w_s, w_c=w_c)
        self.D, self.v, self.nv, self.m = self.block.D, self.block.v, self.block.nv, self.block.m
        D = self.D
        self._tol = np.full(self.m, constraint_tol)
        self.x = np.zeros(self.nv)
        self._xp = self.x.ctypes.data  # (x is only written in place; .ctypes makes an object per use)
        self._f = ctypes.c_double(0.0)
        self._fref = ctypes.byref(self._f)
        self._opts = {}
        lib = self._lib
        dp = D.ctypes.data
        f_addr, c_addr = _callback("objective"), _callback("constraints")
        for bounds, m in ((True, self.m), (False, n)):
            opt = lib.nlopt_create(LD_SLSQP, self.nv)
            if not opt:
                raise MemoryError("nlopt_create failed")
            self._opts[bounds] = opt
            codes = [lib.nlopt_set_min_objective(opt, f_addr, dp),
                     lib.nlopt_add_inequality_mconstraint(opt, m, c_addr, dp, self._tol.ctypes.data),
                     lib.nlopt_set_ftol_rel(opt, ftol_rel), lib.nlopt_set_xtol_rel(opt, xtol_rel),
                     lib.nlopt_set_maxeval(opt, int(max_eval))]
            if min(codes) < 0:
                raise RuntimeError(f"NLopt rejected the problem set-up (codes {codes})")

    def optimize(self, start: np.ndarray, maxtime_s: float, bounds: bool = True) -> int:
        """One SLSQP run from ``start`` (len nz + 1), with or without the thrust-bound rows;
        returns NLopt's result code. ``maxtime_s`` <= 0 or inf: no time limit."""
        self.x[:] = start
        st = self.v["stats"]
        st[0], st[1] = math.inf, 0.0
        opt = self._opts[bool(bounds)]
        self._lib.nlopt_set_maxtime(opt, maxtime_s if 0 < maxtime_s < math.inf else 0.0)
        return self._lib.nlopt_optimize(opt, self._xp, self._fref)

    def __del__(self):
        opts, self._opts = getattr(self, "_opts", {}), {}
        for opt in opts.values():
            self._lib.nlopt_destroy(opt)
