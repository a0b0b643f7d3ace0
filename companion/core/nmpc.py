"""Fault-tolerant nonlinear MPC of the paper (section II-C, eq. 7-10), solved with NLopt SLSQP.

Decision variables: the motor thrusts over the control horizon, zeta = [u_0 .. u_{Nc-1}]; the last
is held to the end of the prediction horizon Np. The cost (eq. 7a) is

    J = sum_{i=1}^{Np} 1/2 |gamma_i - gamma_ref,i|^2_Q                       tracking of [psi x y z]
      + w_s * sum_{i in S} || softplus(rho c_s(X_i)) / rho ||_inf             state soft constraint
      + sum_{j=0}^{Nc-1} 1/2 r |u_j - u_{j-1}|^2                               input rate
      + w_c * || softplus(rho c_c(u_0 - u_prev)) / rho ||_inf                 rate soft constraint

with c_s = [|phi|, |theta|, |xd|, |yd|, |zd|] / bounds - 1 and c_c = |du| / (du_max dt) - 1. The
constraints are normalised by their bounds, so one rho serves quantities of different units
(equivalent to the paper's form with a per-constraint rho). S is {1} in the paper (the first
predicted state; ``state_constraint: first``) or {1..Np} (``horizon``, our default: see README).
The fault estimate theta and the reference are held along the horizon as in eq. (7d); with
``reference_preview`` the reference is sampled along the horizon instead.

Gradients are exact: the rollout and its adjoint (reverse-mode sweep through the Euler steps) are
one numba kernel, so one objective call costs one forward and one backward pass.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import Enum

import nlopt
import numpy as np
from numba import njit

from companion.base.config import NMPCConfig, deg
from companion.core.model import Model, ang_acc, deriv, dyn_consts, lin_acc_drag, trig, vjp_c

_SOFT_IDX = np.array([0, 2, 7, 9, 11], dtype=np.int64)  # phi, theta, xd, yd, zd
_BOUND_MARGIN = 5.0  # rate steps (du_max dt) between warm start and a thrust bound to skip its rows


class SolveStatus(Enum):
    CONVERGED = "converged"  # NLopt reported ftol/xtol/stopval success
    BUDGET = "budget"  # hit max evaluations or the time budget: best iterate returned
    FAILED = "failed"  # NLopt error or non-finite cost: fallback returned
    INVALID_INPUT = "invalid_input"  # non-finite state, reference or fault: fallback returned


@dataclass
class NMPCResult:
    """One solve. ``u`` is always finite and within bounds; check ``usable`` before trusting it
    as an optimum (otherwise it is the fallback)."""

    u: np.ndarray
    status: SolveStatus
    cost: float
    n_eval: int
    solve_ms: float
    zeta: np.ndarray
    predicted: np.ndarray | None = None  # X_1 of the chosen input (for body-rate output)
    message: str = ""

    @property
    def success(self) -> bool:
        return self.status is SolveStatus.CONVERGED

    @property
    def usable(self) -> bool:
        return self.status in (SolveStatus.CONVERGED, SolveStatus.BUDGET)


@njit(cache=True)
def _softplus(z):
    if z > 0:
        return z + math.log1p(math.exp(-z))
    return math.log1p(math.exp(z))


@njit(cache=True)
def _sigmoid(z):
    if z >= 0:
        return 1.0 / (1.0 + math.exp(-z))
    e = math.exp(z)
    return e / (1.0 + e)


@njit(cache=True)
def _softplus_sigmoid(z):
    """(softplus(z), sigmoid(z)) with one exp: e = exp(-|z|), softplus = max(z, 0) + log1p(e).
    For e < 1e-5, log1p(e) is its series e - e^2/2 + e^3/3 (next term e^4/4, below 2.5e-16 e)."""
    e = math.exp(-abs(z))
    lp = e * (1.0 - e * (0.5 - e / 3.0)) if e < 1e-5 else math.log1p(e)
    if z >= 0:
        return z + lp, 1.0 / (1.0 + e)
    return lp, e / (1.0 + e)


@njit(cache=True)
def _euler_pairs(X, i, o, acc, dt):
    """Euler step of three (value, rate) pairs X[., o:o+6] from row i to i+1, rates' derivatives acc."""
    for j in range(3):
        k = o + 2 * j
        X[i + 1, k] = X[i, k] + dt * X[i, k + 1]
        X[i + 1, k + 1] = X[i, k + 1] + dt * acc[j]


@njit(cache=True)
def cost_grad(z, nc, x0, u_prev, omt, ref, p, A, dt, q, r, rho, sb, du_step, w_s, w_c,
              horizon_soft, Wn, X, W, grad):
    """Cost (eq. 7a as above) and its exact gradient in ``grad`` (len nc * n).

    ``ref`` is Np x 4 ([psi, x, y, z] per predicted step); ``Wn`` (n x n) weighs the allocation
    term 1/2 u_b' Wn u_b of every control block (:func:`null_projector`: the part of u that moves
    no force or torque); ``X`` (Np+1 x 12) and ``W`` (nc x 4) are work arrays. Returns J.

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
    X[0, :] = x0
    for i in range(npred):  # attitude and body rates
        b = i if i < nc else nc - 1
        _euler_pairs(X, i, 0, ang_acc(X[i, 1], X[i, 3], X[i, 5], W[b, 1], W[b, 2], W[b, 3], c), dt)
    TR = np.empty((npred, 6))  # trig of X_0..X_{Np-1}, reused by the backward sweep
    for i in range(npred):
        trig(X[i], TR[i])
    for i in range(npred):  # positions and velocities
        b = i if i < nc else nc - 1
        _euler_pairs(X, i, 6, lin_acc_drag(TR[i, 0], TR[i, 1], TR[i, 2], TR[i, 3], TR[i, 4], TR[i, 5], W[b, 0],
                                           X[i, 7], X[i, 9], X[i, 11], c), dt)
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
            cj = abs(X[i, _SOFT_IDX[j]]) / sb[j] - 1.0
            if cj > cb:
                cb = cj
                jb = j
        kk[i] = jb
        gk[i] = cb
    for i in range(1, last + 1):
        jb = kk[i]
        spv, sig = _softplus_sigmoid(rho * gk[i])
        J += w_s * spv / rho
        gk[i] = w_s * sig * (1.0 if X[i, _SOFT_IDX[jb]] >= 0 else -1.0) / sb[jb]
        kk[i] = _SOFT_IDX[jb]
    # backward (adjoint) sweep; lam holds dJ/dX_i
    lam = np.zeros(12)
    gx = np.empty(12)
    gw = np.empty(4)
    for i in range(npred, 0, -1):
        # stage cost at X_i: tracking
        e0 = X[i, 4] - ref[i - 1, 0]
        e1 = X[i, 6] - ref[i - 1, 1]
        e2 = X[i, 8] - ref[i - 1, 2]
        e3 = X[i, 10] - ref[i - 1, 3]
        J += 0.5 * (q[0] * e0 * e0 + q[1] * e1 * e1 + q[2] * e2 * e2 + q[3] * e3 * e3)
        lam[4] += q[0] * e0
        lam[6] += q[1] * e1
        lam[8] += q[2] * e2
        lam[10] += q[3] * e3
        if i <= last:
            lam[kk[i]] += gk[i]
        # propagate through X_i = X_{i-1} + dt f(X_{i-1}, w_b)
        b = (i - 1) if (i - 1) < nc else nc - 1
        vjp_c(X[i - 1], W[b, 0], c, TR[i - 1], lam, gx, gw)
        for k in range(n):
            gu = A[0, k] * gw[0] + A[1, k] * gw[1] + A[2, k] * gw[2] + A[3, k] * gw[3]
            grad[b * n + k] += dt * omt[k] * gu
        for k in range(12):
            lam[k] += dt * gx[k]
    return J


@njit(cache=True)
def _rate_soft_value(z, u_prev, du_step, rho, n):
    """||softplus(rho c_c)/rho||_inf of the first move (softplus of the largest c_c)."""
    cb = -1e300
    for i in range(n):
        c = abs(z[i] - u_prev[i]) / du_step - 1.0
        if c > cb:
            cb = c
    return _softplus(rho * cb) / rho


@njit(cache=True)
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


@njit(cache=True)
def epi_objective(vs, grad, want_grad, M, z0, lb, ub, zbuf, g, best_z, stats, nc, x0, u_prev, omt, ref,
                  p, A, dt, q, r, rho, sb, du_step, w_s, w_c, horizon_soft, Wn, X, W):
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
                   horizon_soft, Wn, X, W, g)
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


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
def _finish(z, x0, omt, A, p, dt, u_min, u_max):
    """(finite, z within the bounds, X_1 predicted for the first block: for body-rate outputs)."""
    for v in z:
        if not math.isfinite(v):
            return False, z, x0
    zc = np.minimum(np.maximum(z, u_min), u_max)
    n = omt.shape[0]
    w = A @ (omt * zc[:n])
    d = np.empty(12)
    deriv(x0, w, p, d)
    return True, zc, x0 + dt * d


def _status_of(code: int) -> tuple[SolveStatus, str]:
    """NLopt result code (the C enum; the Python API's constants are the same numbers)."""
    if code in (nlopt.SUCCESS, nlopt.STOPVAL_REACHED, nlopt.FTOL_REACHED, nlopt.XTOL_REACHED):
        return SolveStatus.CONVERGED, f"nlopt code {code}"
    if code in (nlopt.MAXEVAL_REACHED, nlopt.MAXTIME_REACHED):
        return SolveStatus.BUDGET, f"nlopt code {code}"
    if code == nlopt.ROUNDOFF_LIMITED:
        return SolveStatus.CONVERGED, "roundoff limited (best iterate)"
    return SolveStatus.FAILED, f"nlopt failed, code {code}"


@dataclass
class NMPC:
    """The optimal-control problem, built once; :meth:`solve` is one receding-horizon step."""

    model: Model
    cfg: NMPCConfig
    _z: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        c, m = self.cfg, self.model
        self.n = m.n_motors
        self.nz = c.horizon_nc * self.n
        self.q = np.asarray(c.q_tracking, float)
        self.sb = np.array([deg(c.roll_max_deg), deg(c.pitch_max_deg), c.vx_max_mps, c.vy_max_mps, c.vz_max_mps])
        self.du_step = c.du_max_n_per_s * m.dt
        self._X = np.empty((c.horizon_np + 1, 12))
        self._W = np.empty((c.horizon_nc, 4))
        self._g = np.empty(self.nz)
        self._Wn = np.zeros((self.n, self.n))
        self._pd = np.zeros(9)  # parameters + disturbance (_params)
        self.lb = np.full(self.nz, m.u_min)
        self.ub = np.full(self.nz, m.u_max)
        self._z = np.tile(m.hover_thrust(), c.horizon_nc)
        self.n_solves = 0
        self.n_failed = 0
        self._pre = None
        self._pre_theta = np.zeros(self.n)
        self._capi = None  # nlopt_capi.SlsqpEpigraph, built at the first solve (not copied)
        self.lost = np.zeros(self.n, dtype=bool)  # rotors declared lost (set_lost)
        self.n_bound_resolves = 0  # C API: solves repeated with the thrust-bound rows
        self.nlopt_api = "python"
        if c.nlopt_api == "c" and c.precondition:
            from companion.core import nlopt_capi  # imports this module; compiles the callbacks

            if nlopt_capi.available():
                self.nlopt_api = "c"
        # Compile (or load from numba's cache) now, not in the first control period: one solve
        # (NLopt hands the objective a read-only array, a signature of its own).
        hover = self.model.hover_thrust()
        self.solve(np.zeros(12), hover, np.zeros(self.n), np.zeros(4))
        self.reset()
        self.n_solves = 0

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_capi"] = None  # a C handle pointing at this instance's data block
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)

    def _params(self, disturbance) -> np.ndarray:
        """The model's parameters with the disturbance acceleration in entries 6..8
        (:func:`companion.core.model.dyn_consts`); zero when none is given or it is not finite."""
        pd = self._pd
        pd[:len(self.model.params)] = self.model.params
        d = None if disturbance is None else np.asarray(disturbance, float)
        pd[6:9] = d if d is not None and d.shape == (3,) and np.all(np.isfinite(d)) else 0.0
        return pd

    def _c_problem(self):
        """The :class:`companion.core.nlopt_capi.SlsqpEpigraph` of this controller."""
        if self._capi is None:
            from companion.core import nlopt_capi

            c, m = self.cfg, self.model
            P = nlopt_capi.SlsqpEpigraph(
                self.nz, c.horizon_nc, self.n, c.horizon_np, horizon_soft=c.state_constraint == "horizon",
                dt=m.dt, r=c.r_rate, rho=c.rho, du_step=self.du_step, w_s=c.w_state_soft, w_c=c.w_rate_soft,
                ftol_rel=c.ftol_rel, xtol_rel=c.xtol_rel, max_eval=c.max_eval)
            P.v["p"][:len(m.params)] = m.params  # [6:9]: the disturbance, written per solve
            for name, val in (("A", m.A), ("q", self.q), ("sb", self.sb), ("lb", self.lb),
                              ("ub", self.ub)):
                P.v[name][...] = val
            self._capi = P
        return self._capi

    def set_lost(self, lost) -> None:
        """Reconfigure for the rotors ``lost`` (bool per motor): their thrusts pinned at the lower
        bound, and yaw given up (its weight ``q_psi_rotor_lost``) while any rotor is lost, since a
        hexacopter with alternating spins cannot hold yaw and attitude on the rotors left (the
        remaining allocation couples yaw to roll or pitch: docs/rotor_loss.md). All False restores
        the configured problem."""
        lost = np.asarray(lost, dtype=bool)
        if lost.shape != (self.n,):
            raise ValueError(f"lost must be {self.n} booleans (one per motor), got shape {lost.shape}")
        self.lost = lost.copy()
        m = self.model
        self.ub[:] = np.tile(np.where(lost, m.u_min, m.u_max), self.cfg.horizon_nc)
        self.q[0] = self.cfg.q_psi_rotor_lost if lost.any() else self.cfg.q_tracking[0]
        self._z = np.minimum(self._z, self.ub)
        self._pre = None  # the Hessian changes with the yaw weight
        if self._capi is not None:
            self._capi.v["q"][...] = self.q
            self._capi.v["ub"][...] = self.ub

    def reset(self, u0: np.ndarray | None = None) -> None:
        u = self.model.hover_thrust() if u0 is None else np.asarray(u0, float)
        self._z = np.minimum(np.tile(np.clip(u, self.model.u_min, self.model.u_max), self.cfg.horizon_nc), self.ub)

    # ------------------------------------------------------------------ cost evaluation
    def cost(self, z, x0, u_prev, theta, ref, grad=None) -> float:
        """Cost at z (and gradient into ``grad`` if given). ``ref``: Np x 4 or a single [psi x y z]."""
        ref = self._ref_array(ref)
        g = self._g if grad is None else grad
        c = self.cfg
        return cost_grad(np.asarray(z, float), c.horizon_nc, np.asarray(x0, float),
                         np.asarray(u_prev, float), 1.0 - np.asarray(theta, float), ref,
                         self.model.params, self.model.A, self.model.dt, self.q, c.r_rate, c.rho,
                         self.sb, self.du_step, c.w_state_soft, c.w_rate_soft,
                         c.state_constraint == "horizon", self._null_weight(theta), self._X, self._W, g)

    def _null_weight(self, theta) -> np.ndarray:
        """Wn = w_allocation P_null for the fault estimate theta (see :func:`null_projector`)."""
        omt = 1.0 - np.clip(np.asarray(theta, float), 0.0, 0.99)
        null_projector(self.model.A, omt, self.cfg.w_allocation, self._Wn)
        return self._Wn

    def _ref_array(self, ref) -> np.ndarray:
        ref = np.asarray(ref, float)
        if ref.ndim == 1:
            return np.ascontiguousarray(np.broadcast_to(ref, (self.cfg.horizon_np, 4)))
        if ref.shape != (self.cfg.horizon_np, 4):
            raise ValueError(f"reference must be [psi x y z] or Np x 4 = ({self.cfg.horizon_np}, 4), got {ref.shape}")
        return np.ascontiguousarray(ref)

    def _preconditioner(self, theta: np.ndarray, dtheta: float | None = None) -> np.ndarray:
        """M = L^-T of the cost Hessian at a hover on the reference with fault theta.

        The Hessian is the central difference of the exact gradient (2 nz kernel calls), its
        eigenvalues floored at r_rate; recomputed only when theta moves by more than 0.05.
        """
        if dtheta is None:
            dtheta = float(np.max(np.abs(theta - self._pre_theta)))
        if self._pre is not None and dtheta <= 0.05:
            return self._pre
        m, nz = self.model, self.nz
        u = m.hover_thrust(theta)
        z = np.tile(u, self.cfg.horizon_nc)
        x = np.zeros(12)
        x[10] = 1.0
        ref = np.array([0.0, 0.0, 0.0, 1.0])
        H = np.empty((nz, nz))
        gp, gm = np.empty(nz), np.empty(nz)
        step = 1e-4
        for i in range(nz):
            d = np.zeros(nz)
            d[i] = step
            self.cost(z + d, x, u, theta, ref, gp)
            self.cost(z - d, x, u, theta, ref, gm)
            H[:, i] = (gp - gm) / (2 * step)
        H = 0.5 * (H + H.T)
        w, V = np.linalg.eigh(H)
        w = np.maximum(w, max(self.cfg.r_rate, 1e-3))
        # H = V diag(w) V^T; with M = V diag(w^-1/2), M^T H M = I
        self._pre = V / np.sqrt(w)
        self._pre_theta = theta.copy()
        return self._pre

    def fallback(self, theta) -> np.ndarray:
        if self.lost.any():  # the hover allocation on the rotors left
            th = np.where(self.lost, 1.0, np.clip(np.nan_to_num(np.asarray(theta, float)), 0.0, 0.95))
            return np.where(self.lost, self.model.u_min, self.model.hover_allocation(th)[0])
        return self.model.hover_thrust(theta)

    # ------------------------------------------------------------------ solve
    def solve(self, x0, u_prev, theta, ref, budget_ms: float | None = None,
              disturbance=None) -> NMPCResult:
        """One SLSQP solve from the shifted previous solution.

        ``disturbance`` (3,): an external acceleration [m/s^2] in the world frame (z up) held along
        the horizon (the estimator's disturbance: wind, drag, a mass error), so the plan cancels it
        and a steady one leaves no steady position error; None or non-finite: none.

        Never raises on bad numbers and never returns a non-finite or out-of-range ``u``: invalid
        inputs or a failed solve give the fallback (hover trim corrected by ``theta``).
        """
        t0 = time.perf_counter()
        self.n_solves += 1
        x0 = np.asarray(x0, float)
        u_prev = np.asarray(u_prev, float)
        theta = np.asarray(theta, float)
        try:
            refa = self._ref_array(ref)
        except ValueError as err:
            return self._fail(SolveStatus.INVALID_INPUT, theta, t0, str(err))
        if x0.shape != (12,) or u_prev.shape != (self.n,) or theta.shape != (self.n,):
            return self._fail(SolveStatus.INVALID_INPUT, theta, t0,
                              f"mis-shaped input: state {x0.shape}, u_prev {u_prev.shape}, theta {theta.shape}")
        c = self.cfg
        bad, theta, u_prev, omt, z0, dth = _prepare(x0, u_prev, theta, refa, self._z, self.n, self.model.u_min,
                                                    self.model.u_max, self._pre_theta)
        if bad:
            names = [nm for bit, nm in enumerate(("state", "u_prev", "theta", "reference")) if bad >> bit & 1]
            return self._fail(SolveStatus.INVALID_INPUT, theta, t0, "non-finite " + ", ".join(names))
        if self.lost.any():  # the warm start inside the pinned bounds
            z0 = np.minimum(z0, self.ub)
        params, A, dt, q, sb = self._params(disturbance), self.model.A, self.model.dt, self.q, self.sb
        horizon = c.state_constraint == "horizon"
        Wn = self._null_weight(theta)
        X, W = self._X, self._W
        best = [math.inf, None]
        neval = [0]

        def f(z, grad):
            g = grad if grad.size else self._g
            # a slightly infeasible iterate (constraint tolerance) is evaluated inside the bounds
            z = np.minimum(np.maximum(z, self.lb), self.ub)
            J = cost_grad(z, c.horizon_nc, x0, u_prev, omt, refa, params, A, dt, q, c.r_rate, c.rho,
                          sb, self.du_step, c.w_state_soft, c.w_rate_soft, horizon, Wn, X, W, g)
            neval[0] += 1
            if J < best[0] and math.isfinite(J):
                best[0] = J
                best[1] = z.copy()
            return J

        budget = c.time_budget_ms if budget_ms is None else budget_ms
        # inf: no wall-clock guard (deterministic offline runs)
        maxtime = max(budget, 0.05) / 1000.0 if math.isfinite(budget) else math.inf
        n = self.n
        if c.precondition:
            # Solve in v with z = z0 + M v, M = H^-1/2 for the cost Hessian H at hover: the problem
            # SLSQP sees is then near unit-conditioned (its BFGS starts from the identity), so it
            # converges in fewer iterations. The thrust bounds become the linear constraints
            # lb <= z0 + M v <= ub, which SLSQP handles exactly.
            #
            # The rate soft constraint w_c ||softplus(rho c_c(du))/rho||_inf is moved into its
            # epigraph: an extra variable s >= softplus(rho c_i)/rho for each motor i, and w_c s in
            # the cost. Same optimum, but smooth: the max-norm's kink between motors otherwise
            # costs SLSQP 5-6x more iterations whenever the rate bound is active (measured: median
            # 65 -> 11 evaluations per solve with the AEKF in the loop).
            M = self._preconditioner(theta, dth)
            nz = self.nz
            start = np.zeros(nz + 1)
            start[nz] = _rate_soft_value(z0, u_prev, self.du_step, c.rho, n)
            if self.nlopt_api == "c":
                self._c_problem().v["p"][6:9] = params[6:9]
                status, msg, best_z, stats = self._solve_c(x0, u_prev, omt, refa, M, z0, start, maxtime, t0)
            else:
                h = np.concatenate([self.ub - z0, z0 - self.lb])
                zbuf = np.empty(nz)
                best_z = z0.copy()
                stats = np.array([math.inf, 0.0])
                lb, ub, g = self.lb, self.ub, self._g

                def fv(vs, grad):
                    return epi_objective(vs, grad, grad.size > 0, M, z0, lb, ub, zbuf, g, best_z, stats,
                                         c.horizon_nc, x0, u_prev, omt, refa, params, A, dt, q, c.r_rate, c.rho,
                                         sb, self.du_step, c.w_state_soft, c.w_rate_soft, horizon, Wn, X, W)

                no_grad = np.empty((2 * nz + n, nz + 1))

                def cons(res, vs, grad):
                    want = grad.size > 0
                    epi_constraints(res, vs, grad if want else no_grad, want, M, z0, h, u_prev, self.du_step,
                                    c.rho, n)

                opt = nlopt.opt(nlopt.LD_SLSQP, nz + 1)
                opt.set_min_objective(fv)
                opt.add_inequality_mconstraint(cons, np.full(2 * nz + n, 1e-8))
                status, msg = self._run_python(opt, start, maxtime)
        else:
            opt = nlopt.opt(nlopt.LD_SLSQP, self.nz)
            opt.set_min_objective(f)
            opt.set_lower_bounds(self.lb)
            opt.set_upper_bounds(self.ub)
            status, msg = self._run_python(opt, z0, maxtime)
        if c.precondition:
            neval[0] = int(stats[1])
            if math.isfinite(stats[0]):
                best[:] = [float(stats[0]), best_z]
        zbest = best[1]
        if zbest is None:
            return self._fail(SolveStatus.FAILED, theta, t0, msg or "no finite iterate")
        ok, zbest, pred = _finish(zbest, x0, omt, A, params, dt, self.model.u_min, self.model.u_max)
        if not ok:
            return self._fail(SolveStatus.FAILED, theta, t0, msg or "no finite iterate")
        self._z = zbest
        return NMPCResult(u=zbest[:n].copy(), status=status, cost=best[0], n_eval=neval[0],
                          solve_ms=(time.perf_counter() - t0) * 1e3, zeta=zbest.copy(),
                          predicted=pred, message=msg)

    def _solve_c(self, x0, u_prev, omt, refa, M, z0, start, maxtime, t0):
        """The preconditioned epigraph problem through NLopt's C API (compiled callbacks).

        While the warm start is clear of the thrust bounds (by ``_BOUND_MARGIN`` rate steps) it is
        solved first without their 2 nz constraint rows, which makes SLSQP's QP subproblem about a
        third the size: an optimum that lies inside the bounds is the optimum with them. If NLopt's
        final point leaves the bounds (or the run fails), it is solved again with them, in the time
        that is left; if none is left the best iterate (always evaluated inside the bounds) stands.
        """
        from companion.core.nlopt_capi import inside, load

        P = self._c_problem()
        v = P.v
        code = None
        if load(P.D, x0, u_prev, omt, refa, M, z0, self.lb, self.ub, _BOUND_MARGIN * self.du_step, self._Wn):
            code = P.optimize(start, maxtime, bounds=False)
            if (code < 0 and code != nlopt.ROUNDOFF_LIMITED) or not inside(P.D, P.x, 1e-9):
                left = maxtime - (time.perf_counter() - t0) if math.isfinite(maxtime) else math.inf
                if left > 5e-5:
                    self.n_bound_resolves += 1
                    code = None
                    maxtime = left
        if code is None:
            v["best_z"][:] = z0
            code = P.optimize(start, maxtime, bounds=True)
        status, msg = _status_of(code)
        return status, msg, v["best_z"].copy(), v["stats"]

    def _run_python(self, opt, start, maxtime) -> tuple[SolveStatus, str]:
        c = self.cfg
        opt.set_maxeval(c.max_eval)
        opt.set_ftol_rel(c.ftol_rel)
        opt.set_xtol_rel(c.xtol_rel)
        if math.isfinite(maxtime):
            opt.set_maxtime(maxtime)
        try:
            opt.optimize(start)
        except nlopt.RoundoffLimited:
            return _status_of(nlopt.ROUNDOFF_LIMITED)
        except (RuntimeError, ValueError, nlopt.ForcedStop) as err:  # nlopt failure modes
            return SolveStatus.FAILED, f"nlopt: {err}"
        return _status_of(opt.last_optimize_result())

    def _fail(self, status, theta, t0, msg) -> NMPCResult:
        self.n_failed += 1
        th = np.asarray(theta, float)
        th = th if th.shape == (self.n,) else np.zeros(self.n)
        u = self.fallback(th)
        return NMPCResult(u=u, status=status, cost=math.nan, n_eval=0,
                          solve_ms=(time.perf_counter() - t0) * 1e3, zeta=np.tile(u, self.cfg.horizon_nc),
                          message=msg)
