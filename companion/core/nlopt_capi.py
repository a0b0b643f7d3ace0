"""NLopt's SLSQP through its C API, with numba ``cfunc`` callbacks: no Python call per evaluation.

The ``nlopt`` package's extension module is linked with the NLopt library and exports its C API
(``nlopt_create``, ``nlopt_optimize``, ...). We load that same shared object with ctypes, so this
is exactly the NLopt (and version) that ``import nlopt`` gives, driven without the SWIG layer.
Through the Python API every evaluation costs a Python callback, two temporary arrays and a numba
dispatch of some thirty arguments, about 25 us, three times the 8 us of the cost-and-gradient
kernel itself. Here NLopt calls compiled code directly.

The objective and the constraints are numba cfuncs. All their data lives in one float64 block
whose address is NLopt's ``f_data``: a header (sizes, scalars, segment offsets) and then the
segments in :data:`FIELDS`. :class:`SlsqpEpigraph` owns the block, exposes the segments as numpy
views for the caller to fill before each solve, and owns the ``nlopt_opt`` handle.

If the C symbols are missing (a build of the ``nlopt`` package that does not export them),
:func:`available` is False and the caller uses the Python API instead.
"""
from __future__ import annotations

import ctypes
import importlib.util
import math
from functools import lru_cache

import numpy as np
from numba import carray, cfunc, njit, types
from numba.extending import intrinsic

from companion.core.nmpc import epi_constraints, epi_objective

# header: [size, nz, nc, n, npred, horizon_soft, dt, r, rho, du_step, w_s, w_c, offsets...]
FIELDS = ("x0", "u_prev", "omt", "ref", "p", "A", "q", "sb", "M", "z0", "lb", "ub", "h", "zbuf", "g",
          "best_z", "stats", "X", "W", "cgrad", "Wn")
(X0, U_PREV, OMT, REF, P, A, Q, SB, M, Z0, LB, UB, H, ZBUF, G, BEST_Z, STATS, X, W, CGRAD, WN) = range(len(FIELDS))
_OFF = 12  # header index of the first segment offset
_HDR = _OFF + len(FIELDS) + 1

LD_SLSQP = 40  # nlopt_algorithm enum (nlopt.LD_SLSQP)
SUCCESS, STOPVAL, FTOL, XTOL, MAXEVAL, MAXTIME = 1, 2, 3, 4, 5, 6
FAILURE, INVALID_ARGS, OUT_OF_MEMORY, ROUNDOFF_LIMITED, FORCED_STOP = -1, -2, -3, -4, -5


@intrinsic
def _ptr(typingctx, addr):
    """An integer address as a ``double*`` (NLopt's pointers arrive as intp)."""
    if not isinstance(addr, types.Integer):
        return None
    ptr_t = types.CPointer(types.float64)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(ptr_t))

    return ptr_t(addr), codegen


@njit(cache=True)
def _seg(dp, D, k, n):
    return carray(_ptr(dp + 8 * int(D[_OFF + k])), (n,))


@njit(cache=True)
def _seg2(dp, D, k, rows, cols):
    return carray(_ptr(dp + 8 * int(D[_OFF + k])), (rows, cols))


@njit(cache=True)
def _put(D, k, a):
    o = int(D[_OFF + k])
    for i in range(a.shape[0]):
        D[o + i] = a[i]


@njit(cache=True)
def load(D, x0, u_prev, omt, ref, Mp, z0, lb, ub, margin, Wn):
    """Writes one solve's data into the block: x0, u_prev, omt, ref, M (``Mp``), z0, the slacks
    h = [ub - z0, z0 - lb], best_z = z0, the allocation weight Wn. Returns True when z0 is more
    than ``margin`` inside every bound (the bound rows may then be left out)."""
    nz = z0.shape[0]
    _put(D, WN, Wn.ravel())
    _put(D, X0, x0)
    _put(D, U_PREV, u_prev)
    _put(D, OMT, omt)
    _put(D, REF, ref.ravel())
    _put(D, M, Mp.ravel())
    _put(D, Z0, z0)
    _put(D, BEST_Z, z0)
    o = int(D[_OFF + H])
    clear = True
    for i in range(nz):
        D[o + i] = ub[i] - z0[i]
        D[o + nz + i] = z0[i] - lb[i]
        clear = clear and min(D[o + i], D[o + nz + i]) > margin
    return clear


@njit(cache=True)
def inside(D, x, tol):
    """Whether z0 + M v of the point x = [v, s] is within the bounds (slacks h) to ``tol``."""
    nz = int(D[1])
    om, oh = int(D[_OFF + M]), int(D[_OFF + H])
    for i in range(nz):
        dz = 0.0
        for j in range(nz):
            dz += D[om + i * nz + j] * x[j]
        if dz > D[oh + i] + tol or -dz > D[oh + nz + i] + tol:
            return False
    return True


@njit(cache=True)
def _head(dp):
    h = carray(_ptr(dp), (_HDR,))
    return h, int(h[1]), int(h[2]), int(h[3]), int(h[4])

@cfunc(types.float64(types.uint32, types.intp, types.intp, types.intp), cache=True)
def objective(nv, xp, gp, dp):
    D, nz, nc, n, npred = _head(dp)
    vs = carray(_ptr(xp), (nv,))
    want = gp != 0
    grad = carray(_ptr(gp), (nv,)) if want else _seg(dp, D, ZBUF, nv)
    return epi_objective(vs, grad, want, _seg2(dp, D, M, nz, nz), _seg(dp, D, Z0, nz),
                         _seg(dp, D, LB, nz), _seg(dp, D, UB, nz),
                         _seg(dp, D, ZBUF, nz), _seg(dp, D, G, nz),
                         _seg(dp, D, BEST_Z, nz), _seg(dp, D, STATS, 2), nc,
                         _seg(dp, D, X0, 12), _seg(dp, D, U_PREV, n),
                         _seg(dp, D, OMT, n), _seg2(dp, D, REF, npred, 4),
                         _seg(dp, D, P, 9), _seg2(dp, D, A, 4, n), D[6],
                         _seg(dp, D, Q, 4), D[7], D[8], _seg(dp, D, SB, 5), D[9], D[10],
                         D[11], D[5] != 0.0, _seg2(dp, D, WN, n, n), _seg2(dp, D, X, npred + 1, 12),
                         _seg2(dp, D, W, nc, 4))

@cfunc(types.void(types.uint32, types.intp, types.uint32, types.intp, types.intp, types.intp),
       cache=True)
def constraints(m, rp, nv, xp, gp, dp):
    D, nz, nc, n, npred = _head(dp)
    want = gp != 0
    grad = carray(_ptr(gp), (m, nv)) if want else _seg2(dp, D, CGRAD, m, nv)
    epi_constraints(carray(_ptr(rp), (m,)), carray(_ptr(xp), (nv,)), grad, want,
                    _seg2(dp, D, M, nz, nz), _seg(dp, D, Z0, nz), _seg(dp, D, H, 2 * nz),
                    _seg(dp, D, U_PREV, n), D[9], D[8], n, m > n)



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


def available() -> bool:
    """True when NLopt's C API can be driven from here (the nlopt package exports its symbols)."""
    try:
        _lib()
    except (OSError, AttributeError):
        return False
    return True


class SlsqpEpigraph:
    """The NMPC's preconditioned epigraph problem (see :func:`companion.core.nmpc.epi_objective`)
    as two ``nlopt_opt`` handles over one data block, built once per controller: one with the
    thrust bounds as linear constraints (2 nz + n rows) and one with the n epigraph rows only.

    Fill :attr:`v` (``x0``, ``u_prev``, ``omt``, ``ref``, ``M``, ``z0``, ``h``) before each
    :meth:`optimize`; the best iterate by the true cost is in ``v["best_z"]`` and ``v["stats"]``
    (``[cost, evaluations]``) afterwards, NLopt's final point in :attr:`x`.
    """

    def __init__(self, nz: int, nc: int, n: int, npred: int, *, horizon_soft: bool, dt: float, r: float,
                 rho: float, du_step: float, w_s: float, w_c: float, ftol_rel: float, xtol_rel: float,
                 max_eval: int, constraint_tol: float = 1e-8):
        self._lib = _lib()
        self.nv = nz + 1
        self.m = 2 * nz + n
        sizes = {"x0": 12, "u_prev": n, "omt": n, "ref": npred * 4, "p": 9, "A": 4 * n, "q": 4, "sb": 5,
                 "M": nz * nz, "z0": nz, "lb": nz, "ub": nz, "h": 2 * nz, "zbuf": self.nv, "g": nz,
                 "best_z": nz, "stats": 2, "X": (npred + 1) * 12, "W": nc * 4, "cgrad": self.m * self.nv,
                 "Wn": n * n}
        offs = np.cumsum([_HDR] + [sizes[f] for f in FIELDS])
        self.D = np.zeros(int(offs[-1]))
        D = self.D
        D[:_OFF] = [offs[-1], nz, nc, n, npred, float(horizon_soft), dt, r, rho, du_step, w_s, w_c]
        D[_OFF:_OFF + len(offs)] = offs
        shapes = {"ref": (npred, 4), "A": (4, n), "M": (nz, nz), "X": (npred + 1, 12), "W": (nc, 4),
                  "cgrad": (self.m, self.nv), "Wn": (n, n)}
        self.v = {f: D[offs[i]:offs[i + 1]].reshape(shapes.get(f, (-1,))) for i, f in enumerate(FIELDS)}
        self._tol = np.full(self.m, constraint_tol)
        self.x = np.zeros(self.nv)
        self._f = ctypes.c_double(0.0)
        self._fref = ctypes.byref(self._f)
        self._opts = {}
        lib = self._lib
        dp = D.ctypes.data
        for bounds, m in ((True, self.m), (False, n)):
            opt = lib.nlopt_create(LD_SLSQP, self.nv)
            if not opt:
                raise MemoryError("nlopt_create failed")
            self._opts[bounds] = opt
            codes = [lib.nlopt_set_min_objective(opt, objective.address, dp),
                     lib.nlopt_add_inequality_mconstraint(opt, m, constraints.address, dp, self._tol.ctypes.data),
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
        return self._lib.nlopt_optimize(opt, self.x.ctypes.data, self._fref)

    def __del__(self):
        opts, self._opts = getattr(self, "_opts", {}), {}
        for opt in opts.values():
            self._lib.nlopt_destroy(opt)
