"""Fault-tolerant nonlinear MPC of the paper (section II-C, eq. 7-10), solved with NLopt SLSQP.

Rooms
    ``layout.py``  the problem data as one float64 block: header and ordered segment table, the
                   one definition both solver paths read;
    ``kernels.py`` numba kernels: cost and exact adjoint gradient, allocation weight, epigraph
                   objective and constraints (also over the block), input checks, final move;
    ``solver.py``  :class:`NMPC` (preconditioning, warm start, time guard, rotor loss),
                   :class:`NMPCResult`, :class:`SolveStatus`; drives NLopt's Python API itself;
    ``capi.py``    the same SLSQP through NLopt's C API with numba cfunc callbacks over the block
                   (imported by the solver when ``nlopt_api: c``).
"""
from __future__ import annotations

from companion.core.nmpc.kernels import SOFT_IDX, cost_grad, epi_constraints, epi_objective, null_projector
from companion.core.nmpc.solver import NMPC, NMPCResult, SolveStatus

__all__ = ["NMPC", "NMPCResult", "SolveStatus", "cost_grad", "epi_objective", "epi_constraints", "null_projector",
           "SOFT_IDX"]
