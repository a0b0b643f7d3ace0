"""The NMPC's problem data in one float64 block: defined once here, read by both solver paths.

The block is a header (:data:`HEADER`: sizes and scalar settings, then the offset of every
segment) followed by the segments of :data:`FIELDS` in that order. The Python-NLopt path hands
the block (a numpy array) to :func:`companion.core.nmpc.kernels.block_objective`; the C-API path
hands its address to compiled callbacks that view the same memory as an array and call the same
kernel. A new input of the cost is one row of :data:`FIELDS` (and its use in the kernel).

Sizes: ``nz`` decision thrusts (``nc`` blocks of ``n`` motors), ``npred`` predicted steps, and the
epigraph problem's ``nv = nz + 1`` variables and ``m = 2 nz + n`` constraint rows.
"""
from __future__ import annotations

import numpy as np

from companion.core.model import NX

#: Header slots, in order: the block's length, the sizes, the scalar settings of the cost.
HEADER = ("size", "nz", "nc", "n", "npred", "horizon_soft", "dt", "r", "rho", "du_step", "w_s", "w_c")

#: Segments after the header, in order: (name, shape as a function of the sizes). Written once per
#: controller: p (its [6:9] per solve: the disturbance), A, q, sb, lb, ub, lag; per solve: x0, u_prev,
#: omt, ref, z0, h, best_z, w0 (:func:`companion.core.nmpc.kernels.stage`); when theta has moved:
#: Wn (with wn_omt) and M; work arrays of the kernels: zbuf, g, stats, X, W, cgrad.
FIELDS = (
    ("x0", lambda s: (NX,)),                       # state at the start of the horizon
    ("u_prev", lambda s: (s["n"],)),               # thrusts applied last
    ("omt", lambda s: (s["n"],)),                  # 1 - theta: motor effectiveness
    ("ref", lambda s: (s["npred"], 4)),            # [psi x y z] per predicted step
    ("p", lambda s: (9,)),                         # model parameters + disturbance acceleration
    ("A", lambda s: (4, s["n"])),                  # allocation (thrust -> force and torques)
    ("q", lambda s: (4,)),                         # tracking weights
    ("sb", lambda s: (5,)),                        # state soft-constraint bounds
    ("M", lambda s: (s["nz"], s["nz"])),           # preconditioner: z = z0 + M v
    ("z0", lambda s: (s["nz"],)),                  # warm start
    ("lb", lambda s: (s["nz"],)),                  # thrust bounds
    ("ub", lambda s: (s["nz"],)),
    ("h", lambda s: (2 * s["nz"],)),               # slacks [ub - z0, z0 - lb]
    ("zbuf", lambda s: (s["nz"] + 1,)),            # z of the current iterate (and a gradient sink)
    ("g", lambda s: (s["nz"],)),                   # gradient in z
    ("best_z", lambda s: (s["nz"],)),              # best iterate by the true cost
    ("stats", lambda s: (2,)),                     # [its cost, evaluations]
    ("X", lambda s: (s["npred"] + 1, NX)),         # predicted states
    ("W", lambda s: (s["nc"], 4)),                 # wrench of each control block
    ("cgrad", lambda s: (2 * s["nz"] + s["n"], s["nz"] + 1)),  # constraint Jacobian sink
    ("Wn", lambda s: (s["n"], s["n"])),            # allocation weight (null-space projector)
    ("lag", lambda s: (s["npred"], s["nc"] + 1)),  # thrust weights of each predicted step (motor lag)
    ("w0", lambda s: (4,)),                        # wrench of the thrusts acting now (motor lag)
    ("wn_omt", lambda s: (s["n"],)),               # the 1 - theta that Wn was made for (0: none yet)
)

#: Header index of a slot / of the first segment offset; the block's data start after them.
SLOT = {name: i for i, name in enumerate(HEADER)}
FIELD = {name: i for i, (name, _) in enumerate(FIELDS)}
OFFSETS = len(HEADER)
HEADER_LEN = OFFSETS + len(FIELDS) + 1


class Block:
    """One block for the given sizes and settings: :attr:`D` (the float64 array) and :attr:`v`
    (a numpy view of every segment, by name, in its shape)."""

    def __init__(self, nz: int, nc: int, n: int, npred: int, *, horizon_soft: bool, dt: float, r: float,
                 rho: float, du_step: float, w_s: float, w_c: float):
        sizes = {"nz": nz, "nc": nc, "n": n, "npred": npred}
        shapes = [shape(sizes) for _, shape in FIELDS]
        offs = np.cumsum([HEADER_LEN] + [int(np.prod(s)) for s in shapes])
        self.D = D = np.zeros(int(offs[-1]))
        values = dict(size=offs[-1], horizon_soft=float(horizon_soft), dt=dt, r=r, rho=rho, du_step=du_step,
                      w_s=w_s, w_c=w_c, **sizes)
        D[:OFFSETS] = [values[name] for name in HEADER]
        D[OFFSETS:HEADER_LEN] = offs
        self.v = {name: D[offs[i]:offs[i + 1]].reshape(shapes[i]) for i, (name, _) in enumerate(FIELDS)}
        self.nv = nz + 1
        self.m = 2 * nz + n
        self.m_source = None  # the preconditioner last copied into M (copied again only when it changes)
