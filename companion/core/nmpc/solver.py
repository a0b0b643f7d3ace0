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
from dataclasses import replace as dc_replace
from enum import Enum

import nlopt
import numpy as np

from companion.base.config import NMPCConfig, deg
from companion.core.model import NX, PHI, PHID, PZ, THETA, THETAD, Model
from companion.core.nmpc.kernels import (_finish, _prepare, acting_wrench, block_constraints, block_objective,
                                         cost_grad, finish_block, inside, motor_lag_weights, null_weight,
                                         set_disturbance, stage)
from companion.core.nmpc.layout import Block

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


def _status_of(code: int) -> tuple[SolveStatus, str]:
    """NLopt result code (the C enum; the Python API's constants are the same numbers)."""
    if code in (nlopt.SUCCESS, nlopt.STOPVAL_REACHED, nlopt.FTOL_REACHED, nlopt.XTOL_REACHED):
        return SolveStatus.CONVERGED, f"nlopt code {code}"
    if code in (nlopt.MAXEVAL_REACHED, nlopt.MAXTIME_REACHED):
        return SolveStatus.BUDGET, f"nlopt code {code}"
    if code == nlopt.ROUNDOFF_LIMITED:
        return SolveStatus.CONVERGED, "roundoff limited (best iterate)"
    return SolveStatus.FAILED, f"nlopt failed, code {code}"


# _status_of of NLopt's codes, made once (a solve's result, every step)
_STATUS = {code: _status_of(code) for code in range(-5, 7)}
_NONE = np.zeros(0)  # an input not given (:func:`stage` reads it as absent)


def _vector(a) -> np.ndarray:
    """An optional vector input as :func:`stage` takes it: a 1-D float64 array, or empty for none."""
    if a is None:
        return _NONE
    a = np.asarray(a, float)
    return np.ascontiguousarray(a) if a.ndim == 1 else _NONE


def _clip_theta(theta: np.ndarray) -> np.ndarray:
    """theta within [0, 0.99], as :func:`_prepare` clips it."""
    return np.minimum(np.maximum(theta, 0.0), 0.99)


#: How much lower the recovery start's cost must be for its plan to be flown: two starts that find
#: the same minimum differ in the last digits, and the warm start's plan then stays (the flight is
#: the same as with one start).
_RECOVERY_MARGIN = 0.01


def _bad_inputs(bad: int) -> str:
    """The message of :func:`_prepare`'s bits for the non-finite inputs."""
    return "non-finite " + ", ".join(nm for bit, nm in enumerate(("state", "u_prev", "theta", "reference"))
                                     if bad >> bit & 1)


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
        self._X = np.empty((c.horizon_np + 1, NX))
        self._W = np.empty((c.horizon_nc, 4))
        self._g = np.empty(self.nz)
        self._Wn = np.zeros((self.n, self.n))
        self._Wn_omt = np.zeros(self.n)  # the 1 - theta _Wn was made for (null_weight)
        self._pd = np.zeros(9)  # parameters + disturbance (_params)
        self.motor_time_constant_s = 0.0  # the motor lag the prediction assumes (set_motor_lag)
        self._lag = motor_lag_weights(c.horizon_np, c.horizon_nc, m.dt, 0.0)
        self._w0 = np.zeros(4)  # wrench of the thrusts acting now (through the lag)
        self.lb = np.full(self.nz, m.u_min)
        self.ub = np.full(self.nz, m.u_max)
        self._z = np.tile(m.hover_thrust(), c.horizon_nc)
        self.n_solves = 0
        self.n_failed = 0
        self._pre = None
        self._pre_theta = np.zeros(self.n)
        self._capi = None  # capi.SlsqpEpigraph, built at the first solve (not copied)
        self._block = None  # layout.Block of the Python-NLopt path, built at its first solve
        self.lost = np.zeros(self.n, dtype=bool)  # rotors declared lost (set_lost)
        self._any_lost = False
        self.n_bound_resolves = 0  # C API: solves repeated with the thrust-bound rows
        self.n_multistarts = 0  # solves repeated from the recovery start (_solve_recovery)
        self.n_recovery_won = 0  # ... whose plan was flown
        self.nlopt_api = "python"
        if c.nlopt_api == "c" and c.precondition:
            from companion.core.nmpc import capi  # compiles (or loads) the callbacks

            if capi.available():
                self.nlopt_api = "c"
        # Compile (or load from numba's cache) now, not in the first control period: one solve
        # (NLopt hands the objective a read-only array, a signature of its own).
        hover = self.model.hover_thrust()
        self.solve(np.zeros(NX), hover, np.zeros(self.n), np.zeros(4))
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
        set_disturbance(pd, _vector(disturbance))
        return pd

    def _problem_sizes(self) -> dict:
        """The data block's sizes and settings (:class:`companion.core.nmpc.layout.Block`)."""
        c, m = self.cfg, self.model
        return dict(nz=self.nz, nc=c.horizon_nc, n=self.n, npred=c.horizon_np,
                    horizon_soft=c.state_constraint == "horizon", dt=m.dt, r=c.r_rate, rho=c.rho,
                    du_step=self.du_step, w_s=c.w_state_soft, w_c=c.w_rate_soft)

    def _fill_constants(self, v: dict) -> None:
        """The segments of a data block that change only with the controller (:meth:`set_lost`)."""
        m = self.model
        v["p"][:len(m.params)] = m.params  # [6:9]: the disturbance, written per solve
        for name, val in (("A", m.A), ("q", self.q), ("sb", self.sb), ("lb", self.lb), ("ub", self.ub),
                          ("lag", self._lag)):
            v[name][...] = val

    def _c_problem(self):
        """The :class:`companion.core.nmpc.capi.SlsqpEpigraph` of this controller."""
        if self._capi is None:
            from companion.core.nmpc import capi

            c = self.cfg
            P = capi.SlsqpEpigraph(**self._problem_sizes(), ftol_rel=c.ftol_rel, xtol_rel=c.xtol_rel,
                                   max_eval=c.max_eval)
            self._fill_constants(P.v)
            self._capi = P
        return self._capi

    def _python_block(self) -> Block:
        """The data block of the Python-NLopt path."""
        if self._block is None:
            self._block = Block(**self._problem_sizes())
            self._fill_constants(self._block.v)
        return self._block

    def _data_blocks(self) -> list[dict]:
        """The segment views of the data blocks built so far (C API, Python path): what a
        reconfiguration writes besides the NMPC's own arrays."""
        return [P.v for P in (self._capi, self._block) if P is not None]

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
        self._any_lost = bool(lost.any())
        m = self.model
        self.ub[:] = np.tile(np.where(lost, m.u_min, m.u_max), self.cfg.horizon_nc)
        self.q[0] = self.cfg.q_psi_rotor_lost if self._any_lost else self.cfg.q_tracking[0]
        self._z = np.minimum(self._z, self.ub)
        self._pre = None  # the Hessian changes with the yaw weight
        for v in self._data_blocks():
            v["q"][...] = self.q
            v["ub"][...] = self.ub

    def set_tilt_bound(self, degrees: float | None) -> None:
        """Bound the state soft constraint's roll and pitch at ``degrees`` (None: the configured
        ``roll_max_deg`` and ``pitch_max_deg``)."""
        c = self.cfg
        if degrees is None:
            roll, pitch = deg(c.roll_max_deg), deg(c.pitch_max_deg)
        else:
            d = float(degrees)
            if not (math.isfinite(d) and 0.0 < d < 90.0):
                raise ValueError(f"tilt bound must be a number of degrees in (0, 90), got {degrees!r}")
            roll = pitch = deg(d)
        self.sb[0], self.sb[1] = roll, pitch
        for v in self._data_blocks():
            v["sb"][...] = self.sb

    def set_motor_lag(self, tau_s: float) -> None:
        """Predict the thrusts through a first-order motor lag of time constant ``tau_s`` [s] (the
        one the estimator assumes of the vehicle; 0: none, the paper's model). The plan is then the
        command sequence, and the thrust acting over the horizon moves from the thrusts acting now
        (:meth:`solve`'s ``u_now``) towards it. Measured on the realistic plant after a rotor
        stopped: without it the NMPC's roll recovery overshot and flipped the vehicle in 2 of 18
        hover flights more (docs/rotor_loss.md)."""
        tau = float(tau_s)
        if not math.isfinite(tau) or tau < 0.0:
            raise ValueError(f"motor time constant must be a finite number >= 0 s, got {tau_s!r}")
        c = self.cfg
        self.motor_time_constant_s = tau
        self._lag = motor_lag_weights(c.horizon_np, c.horizon_nc, self.model.dt, tau)
        self._pre = None  # the Hessian changes with the lag
        for v in self._data_blocks():
            v["lag"][...] = self._lag

    def _acting_wrench(self, omt: np.ndarray, u_now, u_prev: np.ndarray) -> np.ndarray:
        """The wrench of the thrusts acting now (:func:`acting_wrench`): ``u_now`` (the estimator's
        thrust after the lag) when it is given and finite, else the last command."""
        m = self.model
        acting_wrench(m.A, omt, u_prev, _vector(u_now), m.u_min, m.u_max, self._w0)
        return self._w0

    def reset(self, u0: np.ndarray | None = None) -> None:
        u = self.model.hover_thrust() if u0 is None else np.asarray(u0, float)
        self._z = np.minimum(np.tile(np.clip(u, self.model.u_min, self.model.u_max), self.cfg.horizon_nc), self.ub)

    # ------------------------------------------------------------------ cost evaluation
    def cost(self, z, x0, u_prev, theta, ref, grad=None) -> float:
        """Cost at z (and gradient into ``grad`` if given). ``ref``: Np x 4 or a single [psi x y z]."""
        ref = self._ref_array(ref)
        g = self._g if grad is None else grad
        c = self.cfg
        u_prev = np.asarray(u_prev, float)
        omt = 1.0 - np.asarray(theta, float)
        return cost_grad(np.asarray(z, float), c.horizon_nc, np.asarray(x0, float), u_prev, omt, ref,
                         self.model.params, self.model.A, self.model.dt, self.q, c.r_rate, c.rho,
                         self.sb, self.du_step, c.w_state_soft, c.w_rate_soft,
                         c.state_constraint == "horizon", self._null_weight(theta), self._X, self._W, self._lag,
                         self._acting_wrench(omt, None, u_prev), g)

    def _null_weight(self, theta) -> np.ndarray:
        """Wn = w_allocation P_null for the fault estimate theta (see :func:`null_projector`); made
        again only when theta changed (bit for bit: a step without a new measurement, the EKF)."""
        omt = 1.0 - _clip_theta(np.asarray(theta, float))
        null_weight(self.model.A, omt, self.cfg.w_allocation, self._Wn, self._Wn_omt)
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
        x = np.zeros(NX)
        x[PZ] = 1.0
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

    def _allocate(self, wrench, theta) -> np.ndarray:
        """The fault-aware allocation of ``wrench`` on the rotors not lost (:meth:`Model.allocation`;
        theta within [0, 0.95], a lost rotor at its lower bound)."""
        th = np.where(self.lost, 1.0, np.clip(np.nan_to_num(np.asarray(theta, float)), 0.0, 0.95))
        return np.where(self.lost, self.model.u_min, self.model.allocation(wrench, th)[0])

    def fallback(self, theta) -> np.ndarray:
        if self._any_lost:  # the hover allocation on the rotors left
            return self._allocate([self.model.weight, 0.0, 0.0, 0.0], theta)
        return self.model.hover_thrust(theta)

    # ------------------------------------------------------------------ solve
    def solve(self, x0, u_prev, theta, ref, budget_ms: float | None = None,
              disturbance=None, u_now=None) -> NMPCResult:
        """One SLSQP solve from the shifted previous solution.

        ``disturbance`` (3,): an external acceleration [m/s^2] in the world frame (z up) held along
        the horizon (the estimator's disturbance: wind, drag, a mass error), so the plan cancels it
        and a steady one leaves no steady position error; None or non-finite: none.
        ``u_now`` (n,): the thrusts acting now, through the motor lag (:meth:`set_motor_lag`; the
        estimator's :attr:`~companion.core.estimation.AEKF.u_acting`); None or non-finite: ``u_prev``.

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
        if x0.shape != (NX,) or u_prev.shape != (self.n,) or theta.shape != (self.n,):
            return self._fail(SolveStatus.INVALID_INPUT, theta, t0,
                              f"mis-shaped input: state {x0.shape}, u_prev {u_prev.shape}, theta {theta.shape}")
        c = self.cfg
        budget = c.time_budget_ms if budget_ms is None else budget_ms
        # inf: no wall-clock guard (deterministic offline runs)
        maxtime = max(budget, 0.05) / 1000.0 if math.isfinite(budget) else math.inf
        res = self._solve_once(x0, u_prev, theta, refa, disturbance, u_now, maxtime, t0)
        if (self._recovery_wanted(x0) and res.status is not SolveStatus.INVALID_INPUT
                and (not res.usable or self._turns_away(res.u, x0, theta))):
            res = self._solve_recovery(res, x0, u_prev, theta, refa, disturbance, u_now, maxtime, t0)
        return res

    def _recovery_torque(self, x0: np.ndarray) -> tuple[float, float]:
        """The roll and pitch torques [N m] a critically damped attitude loop of
        ``multistart_bandwidth_radps`` asks for at x0: J (-w^2 angle - 2 w rate)."""
        m, w = self.model, self.cfg.multistart_bandwidth_radps
        tx = -float(m.params[2]) * (w * w * float(x0[PHI]) + 2.0 * w * float(x0[PHID]))
        ty = -float(m.params[3]) * (w * w * float(x0[THETA]) + 2.0 * w * float(x0[THETAD]))
        return tx, ty

    def _turns_away(self, u: np.ndarray, x0: np.ndarray, theta: np.ndarray) -> bool:
        """Whether the plan's first thrusts (with the fault estimate) make a roll and pitch torque
        against the attitude loop's, that is, turn the vehicle further from level."""
        tx, ty = self._recovery_torque(x0)
        w = self.model.A @ ((1.0 - _clip_theta(np.nan_to_num(np.asarray(theta, float)))) * u)
        return float(w[1]) * tx + float(w[2]) * ty < 0.0

    def _recovery_wanted(self, x0: np.ndarray) -> bool:
        """Whether the state is far enough from the hover for a second start (:meth:`_solve_recovery`):
        a roll or pitch rate beyond ``multistart_rate_radps`` or a tilt beyond ``multistart_tilt_deg``."""
        c = self.cfg
        rate, tilt = c.multistart_rate_radps, c.multistart_tilt_deg
        if rate is None and tilt is None:
            return False
        r = max(abs(float(x0[PHID])), abs(float(x0[THETAD])))
        a = max(abs(float(x0[PHI])), abs(float(x0[THETA])))
        return (rate is not None and r > rate) or (tilt is not None and a > math.radians(tilt))

    def recovery_start(self, x0: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """The thrusts of the second start: the fault-aware allocation (:meth:`Model.allocation`) of
        the weight and of the attitude loop's torques (:meth:`_recovery_torque`), within the thrust
        bounds (a lost rotor at its lower bound)."""
        tx, ty = self._recovery_torque(x0)
        return self._allocate([self.model.weight, tx, ty, 0.0], theta)

    def _solve_recovery(self, first: NMPCResult, x0, u_prev, theta, refa, disturbance, u_now, maxtime,
                        t0) -> NMPCResult:
        """Far from the hover the cost has more than one minimum, and the warm start (the last plan,
        made before the disturbance) can lead SLSQP into one that turns the vehicle further away:
        measured after a 0.2 s stall of the live loop on the realistic plant (roll -0.37 rad, roll
        rate -3.4 rad/s), the warm start converged to a roll torque of -0.3 N m at cost 1724 and
        the vehicle tumbled, a start from the attitude loop's torques to +4.2 N m at cost 443
        (docs/reliability.md, "A stalled companion"). So when the first plan turns the vehicle
        further from level (:meth:`_turns_away`), the problem is solved again from
        :meth:`recovery_start`, in the time left, and the plan of lower cost is flown."""
        left = maxtime - (time.perf_counter() - t0) if math.isfinite(maxtime) else math.inf
        if left <= 5e-5:
            return first
        self.n_multistarts += 1
        keep = self._z.copy()
        self._z = np.minimum(np.tile(self.recovery_start(x0, theta), self.cfg.horizon_nc), self.ub)
        second = self._solve_once(x0, u_prev, theta, refa, disturbance, u_now, left, t0)
        if second.usable and (not first.usable or second.cost < first.cost * (1.0 - _RECOVERY_MARGIN)):
            self.n_recovery_won += 1
            return second
        self._z = keep
        return dc_replace(first, solve_ms=(time.perf_counter() - t0) * 1e3)

    def _solve_once(self, x0, u_prev, theta, refa, disturbance, u_now, maxtime, t0) -> NMPCResult:
        """One SLSQP solve from the warm start ``self._z`` (the checked inputs of :meth:`solve`)."""
        c = self.cfg
        if c.precondition:
            return self._solve_preconditioned(x0, u_prev, theta, refa, disturbance, u_now, maxtime, t0)
        bad, theta, u_prev, omt, z0, dth = _prepare(x0, u_prev, theta, refa, self._z, self.n, self.model.u_min,
                                                    self.model.u_max, self._pre_theta)
        if bad:
            return self._fail(SolveStatus.INVALID_INPUT, theta, t0, _bad_inputs(bad))
        if self._any_lost:  # the warm start inside the pinned bounds
            z0 = np.minimum(z0, self.ub)
        params, A, dt, q, sb = self._params(disturbance), self.model.A, self.model.dt, self.q, self.sb
        horizon = c.state_constraint == "horizon"
        Wn = self._null_weight(theta)
        X, W, lag = self._X, self._W, self._lag
        w0 = self._acting_wrench(omt, u_now, u_prev)
        best = [math.inf, None]
        neval = [0]

        def f(z, grad):
            g = grad if grad.size else self._g
            # a slightly infeasible iterate (constraint tolerance) is evaluated inside the bounds
            z = np.minimum(np.maximum(z, self.lb), self.ub)
            J = cost_grad(z, c.horizon_nc, x0, u_prev, omt, refa, params, A, dt, q, c.r_rate, c.rho,
                          sb, self.du_step, c.w_state_soft, c.w_rate_soft, horizon, Wn, X, W, lag, w0, g)
            neval[0] += 1
            if J < best[0] and math.isfinite(J):
                best[0] = J
                best[1] = z.copy()
            return J

        opt = nlopt.opt(nlopt.LD_SLSQP, self.nz)
        opt.set_min_objective(f)
        opt.set_lower_bounds(self.lb)
        opt.set_upper_bounds(self.ub)
        status, msg = self._run_python(opt, z0, maxtime)
        zbest = best[1]
        if zbest is None:
            return self._fail(SolveStatus.FAILED, theta, t0, msg or "no finite iterate")
        ok, zbest, pred = _finish(zbest, x0, omt, A, params, dt, self.model.u_min, self.model.u_max, lag[0, 0],
                                  lag[0, c.horizon_nc], w0)
        return self._result(ok, zbest, pred, status, best[0], neval[0], msg, theta, t0)

    def _solve_preconditioned(self, x0, u_prev, theta, refa, disturbance, u_now, maxtime, t0) -> NMPCResult:
        """The solve in v with z = z0 + M v, M = H^-1/2 for the cost Hessian H at hover: the problem
        SLSQP sees is then near unit-conditioned (its BFGS starts from the identity), so it
        converges in fewer iterations. The thrust bounds become the linear constraints
        lb <= z0 + M v <= ub, which SLSQP handles exactly.

        The rate soft constraint w_c ||softplus(rho c_c(du))/rho||_inf is moved into its
        epigraph: an extra variable s >= softplus(rho c_i)/rho for each motor i, and w_c s in
        the cost. Same optimum, but smooth: the max-norm's kink between motors otherwise
        costs SLSQP 5-6x more iterations whenever the rate bound is active (measured: median
        65 -> 11 evaluations per solve with the AEKF in the loop).

        The solve's data go into the problem's block in one compiled call (:func:`stage`: a dozen
        numpy calls of the Python path before, each a few microseconds on a cold cache, the step's
        latency: docs/performance.md)."""
        c, m, n, nz = self.cfg, self.model, self.n, self.nz
        capi = self.nlopt_api == "c"
        P = self._c_problem() if capi else None
        blk = P.block if capi else self._python_block()
        D, v = blk.D, blk.v
        bad, dth, clear, soft0 = stage(D, x0, u_prev, theta, refa, self._z, self._pre_theta, _vector(disturbance),
                                       _vector(u_now), m.u_min, m.u_max, c.w_allocation, _BOUND_MARGIN * self.du_step)
        if bad:
            return self._fail(SolveStatus.INVALID_INPUT, _clip_theta(theta), t0, _bad_inputs(bad))
        M = self._pre
        if M is None or dth > 0.05:
            M = self._preconditioner(_clip_theta(theta), dth)
        if blk.m_source is not M:
            v["M"][...] = M
            blk.m_source = M
        start = np.zeros(nz + 1)
        start[nz] = soft0
        if capi:
            status, msg = self._solve_c(P, clear, start, maxtime, t0)
        else:
            no_grad = v["cgrad"]
            v["stats"][:] = [math.inf, 0.0]

            def fv(vs, grad):
                return block_objective(vs, grad, grad.size > 0, D)

            def cons(res, vs, grad):
                want = grad.size > 0
                block_constraints(res, vs, grad if want else no_grad, want, D, True)

            opt = nlopt.opt(nlopt.LD_SLSQP, nz + 1)
            opt.set_min_objective(fv)
            opt.add_inequality_mconstraint(cons, np.full(2 * nz + n, 1e-8))
            status, msg = self._run_python(opt, start, maxtime)
        cost, neval = v["stats"]
        if not math.isfinite(cost):
            return self._fail(SolveStatus.FAILED, _clip_theta(theta), t0, msg or "no finite iterate")
        ok, zbest, pred = finish_block(D, v["best_z"], m.u_min, m.u_max)
        return self._result(ok, zbest, pred, status, float(cost), int(neval), msg, theta, t0)

    def _result(self, ok, zbest, pred, status, cost, neval, msg, theta, t0) -> NMPCResult:
        """The solve's result from :func:`_finish`'s (ok, z within the bounds, X_1)."""
        if not ok:
            return self._fail(SolveStatus.FAILED, _clip_theta(theta), t0, msg or "no finite iterate")
        self._z = zbest
        return NMPCResult(u=zbest[:self.n].copy(), status=status, cost=cost, n_eval=neval,
                          solve_ms=(time.perf_counter() - t0) * 1e3, zeta=zbest.copy(), predicted=pred, message=msg)

    def _solve_c(self, P, clear: bool, start, maxtime, t0) -> tuple[SolveStatus, str]:
        """The preconditioned epigraph problem through NLopt's C API (compiled callbacks), on the
        data :func:`stage` wrote into ``P``'s block.

        While the warm start is clear of the thrust bounds (``clear``: by ``_BOUND_MARGIN`` rate
        steps) it is solved first without their 2 nz constraint rows, which makes SLSQP's QP
        subproblem about a third the size: an optimum that lies inside the bounds is the optimum
        with them. If NLopt's final point leaves the bounds (or the run fails), it is solved again
        with them, in the time that is left; if none is left the best iterate (always evaluated
        inside the bounds) stands.
        """
        v = P.v
        code = None
        if clear:
            code = P.optimize(start, maxtime, bounds=False)
            if (code < 0 and code != nlopt.ROUNDOFF_LIMITED) or not inside(P.D, P.x, 1e-9):
                left = maxtime - (time.perf_counter() - t0) if math.isfinite(maxtime) else math.inf
                if left > 5e-5:
                    self.n_bound_resolves += 1
                    code = None
                    maxtime = left
        if code is None:
            v["best_z"][:] = v["z0"]
            code = P.optimize(start, maxtime, bounds=True)
        return _STATUS.get(code) or _status_of(code)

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
