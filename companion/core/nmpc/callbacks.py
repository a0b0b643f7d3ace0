"""NLopt's callbacks for :mod:`companion.core.nmpc.capi`: numba ``cfunc`` C functions over the
NMPC's data block (:class:`companion.core.nmpc.layout.Block`, NLopt's ``f_data``).

NLopt calls them with raw pointers; they view that memory as arrays and call the kernels the
Python path calls (:func:`companion.core.nmpc.kernels.block_objective`, ``block_constraints``).
This module needs numba itself (``cfunc``, an intrinsic for the pointers), so it is imported only
where numba compiles: in JIT mode, and by the ahead-of-time build (:mod:`companion.app.aot`),
which compiles the same two functions into its module and hands their C addresses to
:func:`companion.core.jit.callback_address`.
"""
from __future__ import annotations

from numba import carray, cfunc, njit, types
from numba.extending import intrinsic

from companion.core.nmpc.kernels import block_constraints, block_objective, gradient_sink, jacobian_sink
from companion.core.nmpc.layout import SLOT

_N = SLOT["n"]  # header slot of the motor count (more constraint rows than motors: the bound rows are in)

OBJECTIVE_SIG = types.float64(types.uint32, types.intp, types.intp, types.intp)
CONSTRAINTS_SIG = types.void(types.uint32, types.intp, types.uint32, types.intp, types.intp, types.intp)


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
def _block(dp):
    """The data block at address dp (its length is its first header slot)."""
    return carray(_ptr(dp), (int(carray(_ptr(dp), (1,))[0]),))


@cfunc(OBJECTIVE_SIG, cache=True)
def objective(nv, xp, gp, dp):
    D = _block(dp)
    want = gp != 0
    grad = carray(_ptr(gp), (nv,)) if want else gradient_sink(D, nv)
    return block_objective(carray(_ptr(xp), (nv,)), grad, want, D)


@cfunc(CONSTRAINTS_SIG, cache=True)
def constraints(m, rp, nv, xp, gp, dp):
    D = _block(dp)
    want = gp != 0
    res = carray(_ptr(rp), (m,))
    grad = carray(_ptr(gp), (m, nv)) if want else jacobian_sink(D, m)
    block_constraints(res, carray(_ptr(xp), (nv,)), grad, want, D, m > int(D[_N]))


#: the callbacks by their qualified names (what the AOT build exports and capi asks for)
CALLBACKS = {f"{__name__}.objective": (objective, OBJECTIVE_SIG), f"{__name__}.constraints": (constraints, CONSTRAINTS_SIG)}
