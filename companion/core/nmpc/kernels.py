"""The NMPC's numba kernels: the cost of eq. (7a) with its exact adjoint gradient
(:func:`cost_grad`), the fault-aware allocation weight (:func:`null_projector`), the
preconditioned epigraph objective and constraints, input checks and the final move; and the same
objective and constraints over the data block of :mod:`companion.core.nmpc.layout`
(:func:`block_objective`, :func:`block_constraints`), which both solver paths call.
"""
from __future__ import annotations

import math

import numpy as np
from companion.core.jit import kernel

from companion.core.model import (NX, PHI, PHID, PSI, PSID, PX, PY, PZ, THETA, THETAD, VX, VY, VZ, ang_acc,
                                  deriv, dyn_consts, lin_acc_drag, trig, vjp_c)
from companion.core.nmpc.layout import FIELD, OFFSETS, SLOT

SOFT_IDX = np.array([PHI, THETA, VX, VY, VZ], dtype=np.int64)  # the states of the soft constraint


@kernel
def _softplus(z):
    if z > 0:
        return z + math.log1p(math.exp(-z))
    return math.log1p(math.exp(z))


@kernel
def _sigmoid(z):
    if z >= 0:
        return 1.0 / (1.0 + math.exp(-z))
    e = math.exp(z)
    return e / (1.0 + e)


@kernel
def _softplus_sigmoid(z):
    """(softplus(z), sigmoid(z)) with one exp: e = exp(-|z|), softplus = max(z, 0) + log1p(e).
    For e < 1e-5, log1p(e) is its series e - e^2/2 + e^3/3 (next term e^4/4, below 2.5e-16 e)."""
    e = math.exp(-abs(z))
    lp = e * (1.0 - e * (0.5 - e / 3.0)) if e < 1e-5 else math.log1p(e)
    if z >= 0:
        return z + lp, 1.0 / (1.0 + e)
    return lp, e / (1.0 + e)


@kernel
def _euler_pairs(X, i, o, acc, dt):
    """Euler step of three (value, rate) pairs X[., o:o+6] from row i to i+1, rates' derivatives acc
    (the state is ordered in such pairs: PHI, PHID, ... and PX, VX, ...)."""
    for j in range(3):
        k = o + 2 * j
        X[i + 1, k] = X[i, k] + dt * X[i, k + 1]
        X[i + 1, k + 1] = X[i, k + 1] + dt * acc[j]


@kernel
def cost_grad(z, nc, x0, u_prev, omt, ref, p, A, dt, q, r, rho, sb, du_step, w_s, w_c,
              horizon_soft, Wn, X, W, lag, w0, grad):
    """Cost (eq. 7a as above) and its exact gradient in ``grad`` (len nc * n).

    ``ref`` is Np x 4 ([psi, x, y, z] per predicted step); ``Wn`` (n x n) weighs the allocation
    term 1/2 u_b' Wn u_b of every control block (:func:`null_projector`: the part of u that moves
    no force or torque); ``X`` (Np+1 x 12) and ``W`` (nc x 4) are work arrays. Returns J.

    The wrench acting over predicted step i is ``sum_b lag[i, b] W_b + lag[i, nc] w0``: the
    thrusts through the motors' first-order lag (:func:`motor_lag_weights`), ``w0`` the wrench of
    the thrusts acting now. Without a lag ``lag[i]`` selects the step's own block (a one and zeros),
    which reproduces the held-block rollout exactly.

    The forward rollout is three passes, same Euler steps: the attitude subsystem (no trig), the
    trig of every predicted attitude (independent calls, so they pipeline), the translational
    subsystem. The state soft constraint's softplus/sigmoid are likewise batched before the
    backward (adjoint) sweep, which is then pure arithmetic.
    """
    n = omt.shape[0]
    npred = ref.shape[0]
    c = dyn_consts(p)
    # wrench of each control block
    for b in range(nc):
        for k in range(4):
            acc = 0.0
            for i in range(n):
                acc += A[k, i] * omt[i] * z[b * n + i]
            W[b, k] = acc
    WI = np.empty((npred, 4))  # the wrench acting over each predicted step
    for i in range(npred):
        for k in range(4):
            acc = lag[i, nc] * w0[k]
            for b in range(nc):
                acc += lag[i, b] * W[b, k]
            WI[i, k] = acc
    X[0, :] = x0
    for i in range(npred):  # attitude and body rates
        _euler_pairs(X, i, PHI, ang_acc(X[i, PHID], X[i, THETAD], X[i, PSID], WI[i, 1], WI[i, 2], WI[i, 3], c), dt)
    TR = np.empty((npred, 6))  # trig of X_0..X_{Np-1}, reused by the backward sweep
    for i in range(npred):
        trig(X[i], TR[i])
    for i in range(npred):  # positions and velocities
        _euler_pairs(X, i, PX, lin_acc_drag(TR[i, 0], TR[i, 1], TR[i, 2], TR[i, 3], TR[i, 4], TR[i, 5], WI[i, 0],
                                           X[i, VX], X[i, VY], X[i, VZ], c), dt)
    J = 0.0
    for g in range(nc * n):
        grad[g] = 0.0
    # input-rate terms
    for b in range(nc):
        for i in range(n):
            prev = u_prev[i] if b == 0 else z[(b - 1) * n + i]
            du = z[b * n + i] - prev
            J += 0.5 * r * du * du
            grad[b * n + i] += r * du
            if b > 0:
                grad[(b - 1) * n + i] -= r * du
    # allocation: the null-space part of each block, 1/2 u' Wn u with Wn = w_a P_null
    for b in range(nc):
        o = b * n
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += Wn[i, j] * z[o + j]
            J += 0.5 * z[o + i] * acc
            grad[o + i] += acc
    # rate soft constraint on the first move (max-norm of softplus = softplus of the max)
    cbest = -1e300
    ib = 0
    for i in range(n):
        cc = abs(z[i] - u_prev[i]) / du_step - 1.0
        if cc > cbest:
            cbest = cc
            ib = i
    spv, sig = _softplus_sigmoid(rho * cbest)
    J += w_c * spv / rho
    grad[ib] += w_c * sig * (1.0 if z[ib] >= u_prev[ib] else -1.0) / du_step
    # state soft constraint at X_i (i in S): ||softplus(rho c)/rho||_inf is the softplus of the
    # largest c = |x_k| / sb_k - 1, since softplus is increasing: one exp per state.
    last = npred if horizon_soft else 1
    kk = np.empty(last + 1, dtype=np.int64)
    gk = np.empty(last + 1)
    for i in range(1, last + 1):
        cb = -1e300
        jb = 0
        for j in range(5):
            cj = abs(X[i, SOFT_IDX[j]]) / sb[j] - 1.0
            if cj > cb:
                cb = cj
                jb = j
        kk[i] = jb
        gk[i] = cb
    for i in range(1, last + 1):
        jb = kk[i]
        spv, sig = _softplus_sigmoid(rho * gk[i])
        J += w_s * spv / rho
        gk[i] = w_s * sig * (1.0 if X[i, SOFT_IDX[jb]] >= 0 else -1.0) / sb[jb]
        kk[i] = SOFT_IDX[jb]
    # backward (adjoint) sweep; lam holds dJ/dX_i
    lam = np.zeros(NX)
    gx = np.empty(NX)
    gw = np.empty(4)
    for i in range(npred, 0, -1):
        # stage cost at X_i: tracking
        e0 = X[i, PSI] - ref[i - 1, 0]
        e1 = X[i, PX] - ref[i - 1, 1]
        e2 = X[i, PY] - ref[i - 1, 2]
        e3 = X[i, PZ] - ref[i - 1, 3]
        J += 0.5 * (q[0] * e0 * e0 + q[1] * e1 * e1 + q[2] * e2 * e2 + q[3] * e3 * e3)
        lam[PSI] += q[0] * e0
        lam[PX] += q[1] * e1
        lam[PY] += q[2] * e2
        lam[PZ] += q[3] * e3
        if i <= last:
            lam[kk[i]] += gk[i]
        # propagate through X_i = X_{i-1} + dt f(X_{i-1}, w_{i-1}), w_{i-1} = sum_b lag[i-1, b] W_b + ...
        vjp_c(X[i - 1], WI[i - 1, 0], c, TR[i - 1], lam, gx, gw)
        for k in range(n):
            gu = A[0, k] * gw[0] + A[1, k] * gw[1] + A[2, k] * gw[2] + A[3, k] * gw[3]
            for b in range(nc):
                a = lag[i - 1, b]
                if a != 0.0:
                    grad[b * n + k] += dt * a * omt[k] * gu
        for k in range(NX):
            lam[k] += dt * gx[k]
    return J


@kernel
def _rate_soft_value(z, u_prev, du_step, rho, n):
    """||softplus(rho c_c)/rho||_inf of the first move (softplus of the largest c_c)."""
    cb = -1e300
    for i in range(n):
        c = abs(z[i] - u_prev[i]) / du_step - 1.0
        if c > cb:
            cb = c
    return _softplus(rho * cb) / rho


@kernel
def null_projector(A, omt, w, out):
    """out = w (I - Ae' (Ae Ae')^-1 Ae), Ae = A diag(omt): w times the projector onto the thrusts
    that the fault-aware allocation Ae maps to no force or torque. 1/2 u' out u is then w/2 times
    the squared distance of u from the minimum-norm command giving the same wrench (Ae u)."""
    n = omt.shape[0]
    Ae = np.empty((4, n))
    for k in range(4):
        for i in range(n):
            Ae[k, i] = A[k, i] * omt[i]
    G = Ae @ Ae.T
    tr = G[0, 0] + G[1, 1] + G[2, 2] + G[3, 3]
    for k in range(4):
        G[k, k] += 1e-12 * tr  # rank-deficient Ae (too many rotors lost): a pseudo-inverse limit
    X = np.linalg.solve(G, Ae)
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(4):
                acc += Ae[k, i] * X[k, j]
            out[i, j] = w * ((1.0 if i == j else 0.0) - acc)


@kernel
def epi_objective(vs, grad, want_grad, M, z0, lb, ub, zbuf, g, best_z, stats, nc, x0, u_prev, omt, ref,
                  p, A, dt, q, r, rho, sb, du_step, w_s, w_c, horizon_soft, Wn, X, W, lag, w0):
    """Objective in the preconditioned epigraph variables vs = [v, s]: z = z0 + M v,
    J = cost without the rate soft term + w_c s. Tracks the best iterate by the true cost in
    best_z / stats[0]; stats[1] counts evaluations."""
    nz = z0.shape[0]
    for i in range(nz):
        acc = z0[i]
        for j in range(nz):
            acc += M[i, j] * vs[j]
        zbuf[i] = min(max(acc, lb[i]), ub[i])
    J0 = cost_grad(zbuf, nc, x0, u_prev, omt, ref, p, A, dt, q, r, rho, sb, du_step, w_s, 0.0,
                   horizon_soft, Wn, X, W, lag, w0, g)
    stats[1] += 1.0
    n = omt.shape[0]
    j_true = J0 + w_c * _rate_soft_value(zbuf, u_prev, du_step, rho, n)
    if j_true < stats[0] and math.isfinite(j_true):
        stats[0] = j_true
        best_z[:] = zbuf
    if want_grad:
        for j in range(nz):
            acc = 0.0
            for i in range(nz):
                acc += M[i, j] * g[i]
            grad[j] = acc
        grad[nz] = w_c
    return J0 + w_c * vs[nz]


@kernel
def epi_constraints(res, vs, grad, want_grad, M, z0, h, u_prev, du_step, rho, n, bounds=True):
    """Rows: with ``bounds``, z0 + M v <= ub and -(z0 + M v) <= -lb (as M v - h, 2 nz rows); then
    the rate epigraph softplus(rho c_i)/rho - s <= 0 for each motor i of the first move (n rows)."""
    nz = z0.shape[0]
    s = vs[nz]
    e0 = 2 * nz if bounds else 0
    for i in range(nz):
        if not bounds and i >= n:
            break
        dz = 0.0
        for j in range(nz):
            dz += M[i, j] * vs[j]
        if bounds:
            res[i] = dz - h[i]
            res[nz + i] = -dz - h[nz + i]
            if want_grad:
                for j in range(nz):
                    grad[i, j] = M[i, j]
                    grad[nz + i, j] = -M[i, j]
                grad[i, nz] = 0.0
                grad[nz + i, nz] = 0.0
        if i < n:
            du = z0[i] + dz - u_prev[i]
            cc = rho * (abs(du) / du_step - 1.0)
            res[e0 + i] = _softplus(cc) / rho - s
            if want_grad:
                fac = _sigmoid(cc) * (1.0 if du >= 0 else -1.0) / du_step
                for j in range(nz):
                    grad[e0 + i, j] = fac * M[i, j]
                grad[e0 + i, nz] = -1.0


@kernel
def _prepare(x0, u_prev, theta, ref, z_last, n, u_min, u_max, theta_pre):
    """Checks and conditions one solve's inputs. Returns (bad, theta, u_prev, 1 - theta, z0,
    max |theta - theta_pre|): bad
    has bit 0..3 set for a non-finite state, u_prev, theta, reference; theta is clipped to
    [0, 0.99], u_prev to the thrust bounds; z0 is the warm start (the last solution shifted by
    one block, the last block repeated, within the bounds)."""
    bad = 0
    for k, a in enumerate((x0, u_prev, theta)):
        for v in a:
            if not math.isfinite(v):
                bad |= 1 << k
                break
    for v in ref.ravel():
        if not math.isfinite(v):
            bad |= 8
            break
    th = np.minimum(np.maximum(theta, 0.0), 0.99)
    up = np.minimum(np.maximum(u_prev, u_min), u_max)
    nz = z_last.shape[0]
    z0 = np.empty(nz)
    for i in range(nz):
        zi = z_last[i + n] if i + n < nz else z_last[i]
        z0[i] = min(max(zi, u_min), u_max)
    return bad, th, up, 1.0 - th, z0, np.max(np.abs(th - theta_pre))


@kernel
def _finish(z, x0, omt, A, p, dt, u_min, u_max, a0, d0, w0):
    """(finite, z within the bounds, X_1 predicted for the first block: for body-rate outputs)."""
    for v in z:
        if not math.isfinite(v):
            return False, z, x0
    zc = np.minimum(np.maximum(z, u_min), u_max)
    n = omt.shape[0]
    w = a0 * (A @ (omt * zc[:n])) + d0 * w0  # the first step's wrench (through the motor lag)
    d = np.empty(NX)
    deriv(x0, w, p, d)
    return True, zc, x0 + dt * d


def motor_lag_weights(npred: int, nc: int, dt: float, tau_s: float) -> np.ndarray:
    """The rollout's thrust weights through a first-order motor lag of time constant ``tau_s``
    (the one the estimator assumes): row i gives the thrust acting over predicted step i as
    ``sum_b lag[i, b] u_b + lag[i, nc] f0``, from the blocks u_b (held from step b, the last to the
    end) and the thrusts f0 acting now, with f_i = f_{i-1} + alpha (u_{b(i)} - f_{i-1}),
    alpha = 1 - exp(-dt / tau), f_{-1} = f0 (the estimator's discretisation). ``tau_s`` 0: no lag,
    each row selects its step's block."""
    lag = np.zeros((npred, nc + 1))
    if tau_s <= 0.0:
        for i in range(npred):
            lag[i, min(i, nc - 1)] = 1.0
        return lag
    alpha = 1.0 - math.exp(-dt / tau_s)
    f = np.zeros(nc + 1)
    f[nc] = 1.0  # f_{-1} = f0
    for i in range(npred):
        f *= 1.0 - alpha
        f[min(i, nc - 1)] += alpha
        lag[i] = f
    return lag


# ----------------------------------------------------------------------------- the data block
# Header slots and segments the kernels read (companion.core.nmpc.layout defines them).
_NZ, _NC, _N, _NPRED = SLOT["nz"], SLOT["nc"], SLOT["n"], SLOT["npred"]
_HSOFT, _DT, _R, _RHO, _DU, _WS, _WC = (SLOT["horizon_soft"], SLOT["dt"], SLOT["r"], SLOT["rho"], SLOT["du_step"],
                                        SLOT["w_s"], SLOT["w_c"])
(_X0, _UPREV, _OMT, _REF, _P, _A, _Q, _SB, _M, _Z0, _LB, _UB, _H, _ZBUF, _G, _BESTZ, _STATS, _X, _W, _CGRAD,
 _WN, _LAG, _W0, _WNOMT) = (FIELD[f] for f in ("x0", "u_prev", "omt", "ref", "p", "A", "q", "sb", "M", "z0", "lb", "ub",
                                              "h", "zbuf", "g", "best_z", "stats", "X", "W", "cgrad", "Wn", "lag", "w0",
                                              "wn_omt"))


@kernel
def seg(D, k, n):
    """Segment k of the block D (its first n entries)."""
    o = int(D[OFFSETS + k])
    return D[o:o + n]


@kernel
def seg2(D, k, rows, cols):
    """Segment k of the block D as a rows x cols matrix."""
    o = int(D[OFFSETS + k])
    r, c = np.int64(rows), np.int64(cols)  # one integer type for the shape (NLopt's sizes arrive as uint32)
    return D[o:o + r * c].reshape((r, c))


@kernel
def set_disturbance(p, dist):
    """The disturbance acceleration ``dist`` into the parameters' entries 6..8
    (:func:`companion.core.model.dyn_consts`): zero unless it is 3 finite numbers."""
    finite = dist.shape[0] == 3
    for v in dist:
        finite = finite and math.isfinite(v)
    for k in range(3):
        p[6 + k] = dist[k] if finite else 0.0


@kernel
def acting_wrench(A, omt, u_last, u_now, u_min, u_max, out):
    """out = A (omt * f0), the wrench of the thrusts acting now: f0 = ``u_now`` within the thrust
    bounds if it is n finite numbers (the estimator's thrusts after the motor lag), else ``u_last``."""
    n = omt.shape[0]
    f0 = u_last
    if u_now.shape[0] == n:
        finite = True
        for v in u_now:
            finite = finite and math.isfinite(v)
        if finite:
            f0 = np.minimum(np.maximum(u_now, u_min), u_max)
    out[:] = A @ (omt * f0)  # (numba's @ is numpy's BLAS product, bit for bit)


@kernel
def null_weight(A, omt, w, Wn, key):
    """Wn = :func:`null_projector` (A, omt, w), made again only when omt differs from ``key`` (the
    omt it was made for, which it then holds; zeros: none yet, as omt >= 0.01)."""
    n = omt.shape[0]
    same = True
    for i in range(n):
        same = same and key[i] == omt[i]
    if not same:
        null_projector(A, omt, w, Wn)
        key[:] = omt


@kernel
def stage(D, x0, u_prev, theta, ref, z_last, theta_pre, dist, u_now, u_min, u_max, w_alloc, margin):
    """One solve's inputs checked, conditioned and written into the block D, in one call: the
    checks and the warm start of :func:`_prepare` (the warm start also inside the bounds in D,
    which pin a lost rotor), x0, u_prev, omt, ref, z0, best_z = z0, the slacks
    h = [ub - z0, z0 - lb], the disturbance acceleration ``dist`` into p[6:9] (zero unless it is
    3 finite numbers), the wrench w0 of the thrusts acting now (``u_now`` within the thrust bounds
    if it is n finite numbers, else u_prev), and the allocation weight Wn made again only when
    1 - theta changed (bit for bit). The preconditioner M is not written (the caller copies it in
    when it changes). Returns (bad, max |theta - theta_pre|, clear, the epigraph variable's start):
    ``bad`` as :func:`_prepare`'s (nothing written then), ``clear`` True when z0 is more than
    ``margin`` inside every bound (the bound rows may then be left out)."""
    nz, n = int(D[_NZ]), int(D[_N])
    bad, th, up, omt, z0, dth = _prepare(x0, u_prev, theta, ref, z_last, n, u_min, u_max, theta_pre)
    if bad:
        return bad, dth, False, 0.0
    lb, ub = seg(D, _LB, nz), seg(D, _UB, nz)
    for i in range(nz):
        z0[i] = min(z0[i], ub[i])
    set_disturbance(seg(D, _P, 9), dist)
    A = seg2(D, _A, 4, n)
    acting_wrench(A, omt, up, u_now, u_min, u_max, seg(D, _W0, 4))
    null_weight(A, omt, w_alloc, seg2(D, _WN, n, n), seg(D, _WNOMT, n))
    seg(D, _X0, NX)[:] = x0
    seg(D, _UPREV, n)[:] = up
    seg(D, _OMT, n)[:] = omt
    seg2(D, _REF, ref.shape[0], 4)[:, :] = ref
    seg(D, _Z0, nz)[:] = z0
    seg(D, _BESTZ, nz)[:] = z0
    h = seg(D, _H, 2 * nz)
    clear = True
    for i in range(nz):
        h[i] = ub[i] - z0[i]
        h[nz + i] = z0[i] - lb[i]
        clear = clear and min(h[i], h[nz + i]) > margin
    return bad, dth, clear, _rate_soft_value(z0, up, D[_DU], D[_RHO], n)


@kernel
def finish_block(D, z, u_min, u_max):
    """:func:`_finish` of the iterate z on the solve's data in block D (after :func:`stage`)."""
    nc, n, npred = int(D[_NC]), int(D[_N]), int(D[_NPRED])
    lag = seg2(D, _LAG, npred, nc + 1)
    return _finish(z, seg(D, _X0, NX), seg(D, _OMT, n), seg2(D, _A, 4, n), seg(D, _P, 9), D[_DT], u_min, u_max,
                   lag[0, 0], lag[0, nc], seg(D, _W0, 4))


@kernel
def inside(D, x, tol):
    """Whether z0 + M v of the point x = [v, s] is within the bounds (slacks h) to ``tol``."""
    nz = int(D[_NZ])
    M, h = seg2(D, _M, nz, nz), seg(D, _H, 2 * nz)
    for i in range(nz):
        dz = 0.0
        for j in range(nz):
            dz += M[i, j] * x[j]
        if dz > h[i] + tol or -dz > h[nz + i] + tol:
            return False
    return True


@kernel
def block_objective(vs, grad, want_grad, D):
    """:func:`epi_objective` on the data of block D; ``grad`` is ignored unless ``want_grad``."""
    nz, nc, n, npred = int(D[_NZ]), int(D[_NC]), int(D[_N]), int(D[_NPRED])
    return epi_objective(vs, grad, want_grad, seg2(D, _M, nz, nz), seg(D, _Z0, nz), seg(D, _LB, nz),
                         seg(D, _UB, nz), seg(D, _ZBUF, nz), seg(D, _G, nz), seg(D, _BESTZ, nz),
                         seg(D, _STATS, 2), nc, seg(D, _X0, NX), seg(D, _UPREV, n), seg(D, _OMT, n),
                         seg2(D, _REF, npred, 4), seg(D, _P, 9), seg2(D, _A, 4, n), D[_DT], seg(D, _Q, 4),
                         D[_R], D[_RHO], seg(D, _SB, 5), D[_DU], D[_WS], D[_WC], D[_HSOFT] != 0.0,
                         seg2(D, _WN, n, n), seg2(D, _X, npred + 1, NX), seg2(D, _W, nc, 4),
                         seg2(D, _LAG, npred, nc + 1), seg(D, _W0, 4))


@kernel
def block_constraints(res, vs, grad, want_grad, D, bounds):
    """:func:`epi_constraints` on the data of block D, with or without the thrust-bound rows
    (``bounds``: ``res`` has 2 nz + n rows, else n)."""
    nz, n = int(D[_NZ]), int(D[_N])
    epi_constraints(res, vs, grad, want_grad, seg2(D, _M, nz, nz), seg(D, _Z0, nz), seg(D, _H, 2 * nz),
                    seg(D, _UPREV, n), D[_DU], D[_RHO], n, bounds)


@kernel
def gradient_sink(D, nv):
    """An array of nv in the block to pass as the gradient of an objective call without one."""
    return seg(D, _ZBUF, nv)


@kernel
def jacobian_sink(D, m):
    """An m x nv array in the block to pass as the Jacobian of a constraint call without one."""
    return seg2(D, _CGRAD, m, int(D[_NZ]) + 1)
