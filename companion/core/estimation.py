"""State and actuator-fault estimation: EKF baseline and AEKF (paper section II-B).

One implementation, two modes. :class:`AEKF` runs the adaptive recursion of Zhang (2018) on the
model linearised at the estimate (the recursion is written out below), estimating the 12
states and the 6 loss-of-effectiveness faults theta jointly. :class:`EKF` is the same filter with
``adaptive=False``: theta stays fixed at 0 and the Zhang auxiliaries are not propagated.

Per step k (u = command applied over the previous period, y = measurement at k), the kernel
:func:`_filter_step` computes, in this order::

    x-     = f_d(x+, u, theta)                  prior (forward-Euler model of Model.step)
    F, Phi = d f_d / dX, d f_d / d theta       (Phi = E = -B_nom diag(u))
    P-     = F P+ F' + Q
    e      = y - C x-                           innovation (psi row wrapped to (-pi, pi])
    Sigma  = C P- C' + R                        rows in use only (finite y, finite r, mask)
    K      = P- C' Sigma^-1                     Cholesky solve, no inverse
    P+     = (I - K C) P- (I - K C)' + K R K'   Joseph form, then symmetrised
    -- adaptive only:
    Omega  = C (F Ups + Phi)
    Ups    = (I - K C) (F Ups + Phi)
    Lambda = (lambda Sigma + Omega S Omega')^-1           (Cholesky)
    Gamma  = S Omega' Lambda
    S      = [(I - Gamma Omega) S (I - Gamma Omega)' + lambda Gamma Sigma Gamma'] / lambda
             (Joseph-form equivalent of (S - S Omega' Lambda Omega S) / lambda)
    S      <- eigenvalues clipped to [s_min, s_max]        (anti wind-up, see below)
    theta  = clip(theta + Gamma e, theta_lo, theta_hi)     (internal box, wider than [0, 1])
    x+     = x- + K e + Ups Gamma e
    -- EKF:
    x+     = x- + K e

Numerical choices (measured figures in ``docs/estimation.md``):

* Joseph form for P and the Joseph-equivalent form for S, followed by symmetrisation. With a mix
  of tiny (1e-6) and huge (1e4, anomaly) variances the short form (I - K C) P loses symmetry and
  definiteness through cancellation; the Joseph form is a sum of two PSD terms.
* All inverses are Cholesky factorisations of the (at most 10 x 10) innovation matrices, written out
  in the kernel; a failed factorisation marks the filter diverged instead of producing NaN.
* Anti wind-up: with forgetting, S grows by 1 / lambda per step in every direction that the input
  does not excite (a saturated or idle motor, or the 2-dimensional null space of the 4 x 6
  allocation at constant thrusts): 1.02^100 = 7x per second. S's eigenvalues are capped at
  ``s_max`` (and floored at ``s_min``), checked cheaply through the trace first. When no
  measurement row is used, S is not forgotten at all (no information, no forgetting).
* Theta: the internal estimate is projected onto the box ``theta_internal`` (default [-0.5, 1.5]),
  the value handed out is clipped to ``clip`` ([0, 1]). Clipping the internal estimate to [0, 1]
  would bias it at a healthy motor (noise below 0 is cut off, above 0 kept) and stall the
  estimator in the null-space directions; the wider box only stops wandering.
* Yaw: the state psi is kept continuous (unwrapped); only the psi innovation is wrapped.

Robustness: a non-finite or masked measurement row, or a row with infinite variance, is simply not
used; with no rows the step is a prediction. A non-finite input is replaced by the last valid one
and adaptation is skipped for that step (status ``BAD_INPUT``). A non-finite result, a failed
factorisation or trace(P) above ``p_max_trace`` restores the previous estimate and marks the
filter unhealthy (status ``DIVERGED``) until :meth:`AEKF.reset`.
"""
from __future__ import annotations

import enum
import math
import sys
from typing import Annotated, Literal

import numpy as np
from companion.core.jit import kernel
from pydantic import Field, model_validator

from companion.base.config import FiniteFloat, NonNegFloat, PosFloat, Frozen
from companion.base.layout import VZ
from companion.core.model import MEAS_IDX, NX, NY, Model, discrete_jacobians, euler_step

__all__ = ["EstimatorConfig", "Status", "AEKF", "EKF", "make_estimator"]

PSI_ROW = 4  # row of psi in y


# ----------------------------------------------------------------------------- config
class IsolationConfig(Frozen):
    """Single-motor isolation at fault onset (:mod:`companion.core.isolation`)."""

    enabled: bool = False
    window_steps: int = Field(8, ge=3, le=200)
    threshold_nm: PosFloat = 0.03
    min_delta: PosFloat = 0.05
    max_misfit: float = Field(0.35, gt=0.0, le=1.0)
    holdoff_s: NonNegFloat = 0.5
    warmup_s: NonNegFloat = 1.0
    spike_sigmas: PosFloat = 10.0
    stopped_theta: float = Field(0.75, gt=0.0, le=1.0, description=(
        "an isolation at or above this loss is a stopped rotor: the pipeline declares it lost, pins its "
        "command and gives up yaw"))
    stopped_confirm_s: NonNegFloat = Field(0.05, description=(
        "the adaptive law's estimate of a motor held at or above stopped_theta this long also declares it "
        "lost (a loss first isolated at a lower level, while the onset window still held healthy samples)"))
    stopped_threshold_nm: PosFloat = Field(0.25, description=(
        "the unexplained torque a window must hold when the isolator looks for stopped rotors only "
        "(stopped_only): a stopped hover rotor of the hexacopter leaves 0.45-0.8 N m, the turbulence and "
        "model error of the realistic plant 0.02-0.07 N m"))
    stopped_warmup_s: NonNegFloat = Field(2.0, description=(
        "the hold-off after a restart when the isolator looks for stopped rotors only: the offset-free "
        "estimator's start transient on the realistic lemniscate tilts the vehicle up to 50 deg, and with the "
        "1 s hold-off a healthy rotor was named at 1.3 s in one of 24 flights"))

    spinup_thrust_n: NonNegFloat = Field(0.0, description=(
        "a rotor whose command or modelled thrust (the estimator's, through its motor lag) in the window was "
        "below this [N] is not a single-rotor candidate (0: every rotor is; the settings for stopped rotors "
        "only use stopped_spinup_thrust_n)"))
    stopped_spinup_thrust_n: NonNegFloat = Field(1.0, description=(
        "spinup_thrust_n when the isolator looks for stopped rotors only (stopped_only: the rotor-level "
        "plants and the real-time clock). A rotor spun down to a stop or up from one does not follow the "
        "first-order lag on thrust the model assumes (its thrust is k_T w^2, the speed lagging: measured on "
        "the realistic plant, 0.45 / 1.21 / 1.98 N in the first three steps after a step from 0 to 5 N where "
        "the model says 1.50 / 2.49 / 3.20), and a healthy rotor commanded from 7.8 N to 0 in the recovery "
        "after a stalled companion was named stopped 50 ms later (tests/data/isolation/stall_recovery.npz). "
        "A rotor commanded near 0 N has little thrust to lose anyway"))
    max_rate_radps: PosFloat | None = Field(None, description=(
        "no window is tested while the estimated roll, pitch or yaw rate in it exceeds this [rad/s] (None: "
        "always tested; the settings for stopped rotors only use stopped_max_rate_radps)"))
    stopped_max_rate_radps: PosFloat | None = Field(3.0, description=(
        "max_rate_radps when the isolator looks for stopped rotors only. The isolator's model is the "
        "controller's (Euler-angle rates, small-angle torques); in a tumble what it leaves out grows with the "
        "square of the rates: measured on the realistic plant, open loop with a rotor commanded from 6-8 N "
        "to 0, a healthy rotor was named stopped at 6-8 rad/s in 6 of 12 cases, and healthy rotors were named "
        "in the recoveries after a stalled companion. A rotor that stops at the hover is named 0.06-0.08 s "
        "after, at 1-2 rad/s"))
    pairs: bool = Field(False, description=(
        "also test the opposite-pair hypotheses (two rotors on opposite arms, spinning opposite ways, "
        "stopped together: no torque at equal thrusts, so the single-rotor bank cannot name them)"))
    pair_chi2: PosFloat = Field(20.0, description=(
        "the residual sum of squares (in rate-noise variances, over the window) a stopped pair's "
        "pattern must take out of the unexplained rates"))
    pair_min_fraction: float = Field(0.5, gt=0.0, le=1.0, description=(
        "the part of the window's unexplained rates (after a constant and a slope) a stopped pair's "
        "pattern must take out"))
    pair_confirm_steps: int = Field(5, ge=1, le=100, description=(
        "windows in a row that must choose the same pair (5: with 3, a single rotor stopped in a "
        "manoeuvre was named as its pair 0.04 s after the loss, from the kink of its onset, before "
        "its constant torque had grown: matched lemniscate, rotor 2 named as 1+2 in 2 seeds of 3)"))
    pair_quiet_s: NonNegFloat = Field(0.5, description=(
        "the pair test waits while the fault estimate's uniform part (its smallest entry) has risen by more "
        "than pair_quiet_rise within this long [s] (0: it never waits). The test is made against the "
        "estimate, and while the adaptive law is still learning a large uniform loss its split between the "
        "rotors is off by tenths, which leaves pair-like patterns: measured on the realistic plant, a uniform "
        "0.55 loss was named as pair 3+4 stopped 1.75 s after it (the estimates 0.38-0.60 against 0.57 true, "
        "their smallest entry up 0.19 in 0.5 s), while in 18 stopped-pair flights it rose by at most 0.05 "
        "before the pair was named"))
    pair_quiet_rise: PosFloat = Field(0.1, description=(
        "the rise of the fault estimate's smallest entry within pair_quiet_s that holds the pair test"))
    pair_drop_cusum: NonNegFloat | None = Field(6.0, description=(
        "a pair is tested only while the excitation's vertical-drop sum (its CUSUM of the measured vertical "
        "velocity's shortfall, drop_cusum in the controller's excitation) has reached this level or fired "
        "within pair_drop_memory_s (None: always tested; where no vertical velocity is measured, or the sum "
        "does not run, always). A stopped pair takes a third of the thrust, and the vertical velocity shows "
        "it: measured on the realistic plant, 18 stopped-pair flights (the three pairs, hover and "
        "lemniscate, 3 seeds) peaked at 13.4-20 (20: fired) in the second before the pair was named, "
        "healthy hover and lemniscates at most 2.8 in 120 s each; and at the eq. (15) 70 s change, a "
        "partial loss on several rotors (peak 2.4), the pair 1+2 was named stopped with the estimator's "
        "yaw torque on, and the vehicle was lost"))
    pair_drop_memory_s: PosFloat = Field(1.0, description=(
        "how long a vertical drop stays evidence for the pair test [s] (pair_drop_cusum)"))
    pair_window_steps: int = Field(0, ge=0, le=200, description=(
        "the pair test's own window [steps] (0: window_steps): a pair shows only through its thrust "
        "difference's course, which a longer window sees more of than the single-rotor test needs"))

    def stopped_only(self) -> "IsolationConfig":
        """These settings for stopped rotors only: a new loss of at least ``stopped_theta`` and an
        unexplained torque of at least ``stopped_threshold_nm`` (where partial faults cannot be told
        from what the model leaves out: a vehicle that is not its own model, or the real-time clock)."""
        return self.model_copy(update={"pairs": True, "min_delta": max(self.min_delta, self.stopped_theta),
                                       "threshold_nm": max(self.threshold_nm, self.stopped_threshold_nm),
                                       "warmup_s": max(self.warmup_s, self.stopped_warmup_s),
                                       **self.stopped_gates()})

    def off_grid(self, stopped_theta: float) -> "IsolationConfig":
        """These settings for the live real-time clock, whose samples are off the control grid:
        losses of at least ``stopped_theta`` only, the pair test over the single-rotor test's window,
        and the stopped-only settings' gates (:meth:`stopped_gates`; the reasons are in
        ``companion.app.session``'s ``_isolation_off_grid``)."""
        return self.model_copy(update={"min_delta": max(self.min_delta, stopped_theta), "pair_window_steps": 0,
                                       **self.stopped_gates()})

    def stopped_gates(self) -> dict:
        """The gates of the stopped-only settings (``spinup_thrust_n``, ``max_rate_radps``, from their
        ``stopped_`` values), as a model_copy update."""
        rates = [r for r in (self.max_rate_radps, self.stopped_max_rate_radps) if r is not None]
        return {"spinup_thrust_n": max(self.spinup_thrust_n, self.stopped_spinup_thrust_n),
                "max_rate_radps": min(rates) if rates else None}


class DisturbanceConfig(Frozen):
    """An external acceleration (world frame, z up) estimated with the faults by the same
    adaptive law, and used by the NMPC's prediction: a steady wind, drag or mass error then leaves
    no steady position error (docs/estimation.md, "Offset-free flight")."""

    enabled: bool = False
    # parameter scale [m/s^2 per unit]: the adaptive law's prior on the disturbance relative to a
    # motor fault (S is shared); larger lets the disturbance take what thrust alone cannot tell
    # from a uniform fault
    scale_mps2: PosFloat = 10.0
    max_mps2: PosFloat = 5.0  # bound of each axis
    # the motor faults can be held (only the disturbance adapts) for this long after a reset
    # (0: not held; measured on the realistic preset: 1 s cost 0.03 m of lemniscate RMSE and, with
    # the 0.2 s low-pass below, flipped seed 1000 of the sweep, which flies without it)
    fault_warmup_s: NonNegFloat = 0.0
    # the disturbance handed to the NMPC is the estimate through a first-order low-pass of this time
    # constant [s] (0: raw): the raw estimate swings by several m/s^2 in a take-over transient
    output_time_constant_s: NonNegFloat = 0.2
    # random walk of the disturbance [m/s^2 per sqrt(s)]: added to its block of S every step, so
    # the estimate follows a changing force (the drag along a manoeuvre, the slow turbulence)
    # faster than the forgetting alone lets it (0: forgetting only). Not while the motor faults
    # are held (after a stopped rotor): the disturbance, then the only parameter adapting, would
    # follow the recovery's own transient (measured: a realistic rotor-loss hover flipped)
    random_walk_mps2_per_sqrt_s: NonNegFloat = 0.0
    # a yaw torque about the body z axis [N m] estimated beside the force (0: not estimated), in
    # units of this scale, bounded to +-yaw_torque_max_nm, with its own random walk. What it is for:
    # rotor drag (the H force of each rotor, growing with its speed times the airspeed) acts at the
    # hubs, and when the rotors spin at different speeds (a fault, the excitation) the forces leave a
    # yaw moment the model does not have; without this term the adaptive law took it as a loss on the
    # rotors of one spin direction (docs/estimation.md). At a steady operating point it is the same
    # equation as that split; the excitation tells them apart (a loss scales each motor's multi-sine,
    # a torque does not), as it tells a uniform loss from a mass error.
    yaw_torque_scale_nm: NonNegFloat = 0.0
    yaw_torque_max_nm: PosFloat = 0.1
    yaw_torque_random_walk_nm_per_sqrt_s: NonNegFloat = 0.0


class OffsetFreeConfig(Frozen):
    """Estimator settings for a vehicle that is not the estimator's model (the rotor-level plants,
    a real vehicle: :func:`companion.assemble.offset_free`), beside the disturbance it turns on;
    ``configs/estimator.yaml`` says why each."""

    forgetting: float = Field(0.998, gt=0.0, le=1.0, allow_inf_nan=False)
    reset_on_change: bool = True


class EstimatorConfig(Frozen):
    """State/fault estimator settings (``configs/estimator.yaml`` documents every default)."""

    kind: Literal["truth", "ekf", "aekf"] = "aekf"
    q_diag: Annotated[list[NonNegFloat], Field(min_length=NX, max_length=NX)]
    r_diag: Annotated[list[PosFloat], Field(min_length=NY, max_length=NY)]
    p0_diag: Annotated[list[PosFloat], Field(min_length=NX, max_length=NX)]
    s0: PosFloat = 0.1
    theta0: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] = 0.0
    forgetting: float = Field(0.98, gt=0.0, le=1.0, allow_inf_nan=False)
    s_max: PosFloat = 1.0
    s_min: PosFloat = 1e-9
    theta_internal: Annotated[list[FiniteFloat], Field(min_length=2, max_length=2)] = [-0.5, 1.5]
    clip: Annotated[list[FiniteFloat], Field(min_length=2, max_length=2)] = [0.0, 1.0]
    p_max_trace: PosFloat = 1e8
    wrap_yaw: bool = True
    isolation: IsolationConfig = IsolationConfig()
    disturbance: DisturbanceConfig = DisturbanceConfig()
    # latency: the measurement is this many control steps old when it is fused (the autopilot's
    # sensor and telemetry delay); the estimate handed out is predicted to the present with the
    # commands applied since, then a further ``command_delay_steps`` (the command's transport
    # delay) so the NMPC plans from the state at the instant its command acts
    measurement_delay_steps: int = Field(0, ge=0, le=50)
    command_delay_steps: int = Field(0, ge=0, le=50)
    # first-order motor lag the estimator assumes between command and thrust [s] (0: none)
    motor_time_constant_s: NonNegFloat = 0.0
    # the measured vertical velocity fused as a tenth row where a step is given one, with this
    # variance per step [m^2/s^2] (the paper's nine rows have none: off)
    fuse_vz: bool = False
    r_vz: PosFloat = 2.5e-3
    # covariance resetting: S restarts at s0 when the pipeline sees the faults change (one of the
    # excitation's triggers, the estimate moving or the vertical drop, starting a burst while none
    # runs, outside the start-up; all of S for the first, the motor block for the second:
    # FTCPipeline._fault_change), so the law re-identifies at full gain while the forgetting's
    # memory stays long for steady faults
    reset_on_change: bool = False
    # the settings of a vehicle that is not the estimator's model (companion.assemble.offset_free)
    offset_free: OffsetFreeConfig = OffsetFreeConfig()

    @model_validator(mode="after")
    def _check(self) -> "EstimatorConfig":
        for name in ("theta_internal", "clip"):
            lo, hi = getattr(self, name)
            if lo >= hi:
                raise ValueError(f"{name}: lower bound {lo} must be below upper bound {hi}")
        if self.s_min >= self.s_max:
            raise ValueError(f"s_min ({self.s_min}) must be below s_max ({self.s_max})")
        if self.s0 > self.s_max:
            raise ValueError(f"s0 ({self.s0}) must not exceed s_max ({self.s_max})")
        return self


class Status(enum.IntEnum):
    OK = 0
    NO_MEASUREMENT = 1  # no usable row: prediction only
    BAD_INPUT = 2       # non-finite u: last valid u used, no adaptation this step
    DIVERGED = 3        # estimate restored to the previous one; call reset()


_STATUS = tuple(Status)  # by value (the filter kernel returns the value)


# ----------------------------------------------------------------------------- kernels
@kernel
def _chol(A, m, L):
    """Lower Cholesky factor of the leading m x m block of A into L; False if not PD."""
    for j in range(m):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not (s > 0.0) or not math.isfinite(s):
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, m):
            t = A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
        for i in range(j):
            L[i, j] = 0.0
    return True


@kernel
def _chol_solve(L, m, B, ncol):
    """Solve (L L') X = B in place for the leading m x ncol block of B."""
    for c in range(ncol):
        for i in range(m):
            t = B[i, c]
            for k in range(i):
                t -= L[i, k] * B[k, c]
            B[i, c] = t / L[i, i]
        for i in range(m - 1, -1, -1):
            t = B[i, c]
            for k in range(i + 1, m):
                t -= L[k, i] * B[k, c]
            B[i, c] = t / L[i, i]


@kernel
def _symmetrise(M):
    n = M.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            v = 0.5 * (M[i, j] + M[j, i])
            M[i, j] = v
            M[j, i] = v


@kernel
def _clip_eig(S, s_min, s_max):
    """Clip the eigenvalues of the symmetric S into [s_min, s_max] (in place). True if changed."""
    n = S.shape[0]
    tr = 0.0
    dmin = np.inf
    for i in range(n):
        tr += S[i, i]
        dmin = min(dmin, S[i, i])
    # max eig <= trace and min eig <= min diag: only decompose when a bound may be violated.
    if tr <= s_max and dmin >= 10.0 * s_min:
        return False
    w, V = np.linalg.eigh(S)
    changed = False
    for i in range(n):
        if w[i] > s_max:
            w[i] = s_max
            changed = True
        elif not (w[i] >= s_min):
            w[i] = s_min
            changed = True
    if changed:
        for i in range(n):
            for j in range(n):
                t = 0.0
                for k in range(n):
                    t += V[i, k] * w[k] * V[j, k]
                S[i, j] = t
        _symmetrise(S)
    return changed


@kernel
def _predict(x, th, P, u, Q, A, p, dt, d_scale, tau_scale, x_prior, P_prior, Fd, Ed):
    """The time update of :func:`_filter_step`: from (x, th, P) and the thrusts u, writes the prior
    (x_prior, P_prior), the discrete state Jacobian Fd and the parameters' Ed (Phi before Zhang's
    Upsilon; NX x npar), and the disturbance into p[6:9]. Needs no measurement: a live loop runs
    it for the next row after its setpoint is out (:meth:`AEKF.prepare`)."""
    n = u.shape[0]
    npar = th.shape[0]
    has_d = npar >= n + 3
    # ---- predict: x- = f_d(x, u, theta) (+ dt d), P- = F P F' + Q
    if has_d:
        for k in range(3):
            p[6 + k] = d_scale * th[n + k]
    ueff = np.empty(n)
    for j in range(n):
        ueff[j] = (1.0 - th[j]) * u[j]
    w = A @ ueff
    if tau_scale > 0.0:
        w[3] += tau_scale * th[npar - 1]  # the yaw torque: constant in the state, F unchanged
    euler_step(x, w, p, dt, x_prior)
    Bd = np.empty((NX, n))
    Em = np.empty((NX, n))
    discrete_jacobians(x, u, th[:n], A, p, dt, Fd, Bd, Em)
    Ed[:, :] = 0.0
    Ed[:, :n] = Em
    if has_d:
        Ed[7, n] = dt * d_scale
        Ed[9, n + 1] = dt * d_scale
        Ed[11, n + 2] = dt * d_scale
    if tau_scale > 0.0:
        Ed[5, npar - 1] = dt * tau_scale / p[4]
    FP = Fd @ P
    for i in range(NX):
        for j in range(NX):
            t = Q[i, j]
            for k in range(NX):
                t += FP[i, k] * Fd[j, k]
            P_prior[i, j] = t
    _symmetrise(P_prior)


@kernel
def _update(xp, Pp, Fd, Ed, th, S, Ups, y, r, use, midx, lam, adapt, s_min, s_max, th_lo, th_hi, wrap, p_max_trace,
            x_new, th_new, P_new, S_new, Ups_new, x_prior, P_prior, innov, sigma_full, K_out, Gamma_out):
    """The measurement update of :func:`_filter_step` from the prior (xp, Pp, Fd, Ed of
    :func:`_predict`), which it also writes to the logs x_prior and P_prior (they may be the same
    arrays). ``midx``: the state index each measurement row reads (the paper's nine, ``MEAS_IDX``,
    and the vertical velocity's where it is fused). Returns as :func:`_filter_step`."""
    npar = th.shape[0]
    ny = midx.shape[0]
    for i in range(NX):  # (element by element: the same arrays in _filter_step)
        x_prior[i] = xp[i]
        for j in range(NX):
            P_prior[i, j] = Pp[i, j]
    # ---- innovation e = y - C x- on every row (logged even for rows not used)
    for i in range(ny):
        e = y[i] - x_prior[midx[i]]
        if wrap and i == PSI_ROW and math.isfinite(e):
            e -= 2.0 * math.pi * math.floor(e / (2.0 * math.pi) + 0.5)
        innov[i] = e
    for i in range(ny):
        for j in range(ny):
            sigma_full[i, j] = P_prior[midx[i], midx[j]]
        sigma_full[i, i] += r[i]

    rows = np.empty(ny, np.int64)
    m = 0
    for i in range(ny):
        if use[i]:
            rows[m] = i
            m += 1
    K_out[:, :] = 0.0
    Gamma_out[:, :] = 0.0

    if m == 0:  # prediction only; S is not forgotten without information
        x_new[:] = x_prior
        P_new[:, :] = P_prior
        th_new[:] = th
        S_new[:, :] = S
        if adapt:
            FU = Fd @ Ups
            for i in range(NX):
                for j in range(npar):
                    Ups_new[i, j] = FU[i, j] + Ed[i, j]
        else:
            Ups_new[:, :] = Ups
        status = 1
    else:
        # ---- Sigma = C P- C' + R (used rows), K = P- C' Sigma^-1 via Cholesky
        Sig = np.empty((m, m))
        for a in range(m):
            for b in range(m):
                Sig[a, b] = sigma_full[rows[a], rows[b]]
        L = np.zeros((m, m))
        if not _chol(Sig, m, L):
            return 3
        Kt = np.empty((m, NX))  # K' = Sigma^-1 C P-
        for a in range(m):
            for j in range(NX):
                Kt[a, j] = P_prior[midx[rows[a]], j]
        _chol_solve(L, m, Kt, NX)
        ev = np.empty(m)
        for a in range(m):
            ev[a] = innov[rows[a]]
        # ---- Joseph form: P+ = (I - K C) P- (I - K C)' + K R K'
        IKC = np.eye(NX)
        for i in range(NX):
            for a in range(m):
                IKC[i, midx[rows[a]]] -= Kt[a, i]
        T = IKC @ P_prior
        for i in range(NX):
            for j in range(NX):
                t = 0.0
                for k in range(NX):
                    t += T[i, k] * IKC[j, k]
                for a in range(m):
                    t += Kt[a, i] * r[rows[a]] * Kt[a, j]
                P_new[i, j] = t
        _symmetrise(P_new)
        for i in range(NX):
            t = x_prior[i]
            for a in range(m):
                t += Kt[a, i] * ev[a]
                K_out[i, rows[a]] = Kt[a, i]
            x_new[i] = t

        if adapt:
            # ---- M = F Ups + Phi ; Omega = C M ; Ups = (I - K C) M
            M = Fd @ Ups
            for i in range(NX):
                for j in range(npar):
                    M[i, j] += Ed[i, j]
            Om = np.empty((m, npar))
            for a in range(m):
                for j in range(npar):
                    Om[a, j] = M[midx[rows[a]], j]
            for i in range(NX):
                for j in range(npar):
                    t = M[i, j]
                    for a in range(m):
                        t -= Kt[a, i] * Om[a, j]
                    Ups_new[i, j] = t
            # ---- Lambda^-1 = lam Sigma + Omega S Omega' ; Gamma' = Lambda Omega S
            OS = Om @ S  # m x n
            Li = np.empty((m, m))
            for a in range(m):
                for b in range(m):
                    t = lam * Sig[a, b]
                    for j in range(npar):
                        t += OS[a, j] * Om[b, j]
                    Li[a, b] = t
            _symmetrise(Li)
            L2 = np.zeros((m, m))
            if not _chol(Li, m, L2):
                return 3
            Gt = OS.copy()  # m x n -> Gamma'
            _chol_solve(L2, m, Gt, npar)
            # ---- S = [(I - G Om) S (I - G Om)' + lam G Sigma G'] / lam
            IGO = np.eye(npar)
            for i in range(npar):
                for j in range(npar):
                    for a in range(m):
                        IGO[i, j] -= Gt[a, i] * Om[a, j]
            TS = IGO @ S
            GS = np.empty((npar, m))  # Gamma Sigma
            for i in range(npar):
                for b in range(m):
                    t = 0.0
                    for a in range(m):
                        t += Gt[a, i] * Sig[a, b]
                    GS[i, b] = t
            for i in range(npar):
                for j in range(npar):
                    t = 0.0
                    for k in range(npar):
                        t += TS[i, k] * IGO[j, k]
                    g = 0.0
                    for b in range(m):
                        g += GS[i, b] * Gt[b, j]
                    S_new[i, j] = (t + lam * g) / lam
            _symmetrise(S_new)
            _clip_eig(S_new, s_min, s_max)
            # ---- theta += Gamma e ; x+ += Ups Gamma e
            ge = np.empty(npar)
            for j in range(npar):
                t = 0.0
                for a in range(m):
                    t += Gt[a, j] * ev[a]
                    Gamma_out[j, rows[a]] = Gt[a, j]
                ge[j] = t
                th_new[j] = min(max(th[j] + t, th_lo[j]), th_hi[j])
            for i in range(NX):
                t = 0.0
                for j in range(npar):
                    t += Ups_new[i, j] * ge[j]
                x_new[i] += t
        else:
            th_new[:] = th
            S_new[:, :] = S
            Ups_new[:, :] = Ups
        status = 0

    # ---- health: finite and bounded
    tr = 0.0
    for i in range(NX):
        tr += P_new[i, i]
        if not math.isfinite(x_new[i]) or not (P_new[i, i] > 0.0):
            return 3
    if not (tr < p_max_trace):
        return 3
    for j in range(npar):
        if not math.isfinite(th_new[j]) or not (S_new[j, j] > 0.0) or not math.isfinite(S_new[j, j]):
            return 3
    return status


@kernel
def _filter_step(x, th, P, S, Ups, y, u, r, use, midx, Q, A, p, dt, lam, adapt, s_min, s_max,
                 th_lo, th_hi, wrap, p_max_trace,
                 x_new, th_new, P_new, S_new, Ups_new,
                 x_prior, P_prior, innov, sigma_full, K_out, Gamma_out, d_scale, tau_scale):
    """One predict + update (:func:`_predict`, then :func:`_update`). Reads (x, th, P, S, Ups),
    writes the *_new buffers and the logs.

    ``th`` holds the n motor faults and, when it is longer (n + 3), the disturbance parameters:
    an external acceleration d_scale * th[n:n+3] [m/s^2] in the world frame (z up), estimated by
    the same adaptive law (Phi's extra columns: dt d_scale on the velocity rows). ``p`` then has
    nine entries; entries 6..8 are overwritten with that acceleration. With ``tau_scale`` > 0 the
    last parameter is a yaw torque tau_scale * th[-1] [N m] about the body z axis, added to the
    wrench (Phi's column: dt tau_scale / Jzz on the yaw-rate row). ``th_lo``/``th_hi`` are
    per-parameter bounds.

    Returns 0 ok, 1 no measurement row used, 3 diverged (the *_new buffers are then garbage).
    """
    Fd = np.empty((NX, NX))
    Ed = np.empty((NX, th.shape[0]))
    _predict(x, th, P, u, Q, A, p, dt, d_scale, tau_scale, x_prior, P_prior, Fd, Ed)
    return _update(x_prior, P_prior, Fd, Ed, th, S, Ups, y, r, use, midx, lam, adapt, s_min, s_max, th_lo, th_hi, wrap,
                   p_max_trace, x_new, th_new, P_new, S_new, Ups_new, x_prior, P_prior, innov, sigma_full, K_out,
                   Gamma_out)


# ----------------------------------------------------------------------------- filter
class AEKF:
    """Joint state / actuator-fault estimator (``adaptive=True``) or EKF baseline (``False``).

    ``est = AEKF(model, cfg); est.reset(x0); x_hat, theta_hat = est.step(y, u_applied)``.

    After each :meth:`step` the filter keeps, for logging and for the anomaly detector:
    ``x_prior``, ``P_prior``, ``x_post`` (= ``x``), ``P_post`` (= ``P``), ``innovation`` (9, every
    row against the prior, NaN where y is not finite), ``innovation_cov`` (9 x 9, C P- C' + R with
    the R of that step), ``used`` (bool 9, rows that entered the update), ``K`` (12 x 9, zero
    columns for unused rows), ``Gamma`` (6 x 9), ``S`` and ``Upsilon`` (Zhang's auxiliaries),
    ``status`` (:class:`Status`).
    """

    def __init__(self, model: Model, cfg: EstimatorConfig, adaptive: bool | None = None):
        if cfg.kind == "truth":
            raise ValueError("kind 'truth' has no estimator: the pipeline passes the plant state")
        self.model = model
        self.cfg = cfg
        self.adaptive = (cfg.kind == "aekf") if adaptive is None else bool(adaptive)
        self.n = model.n_motors
        self.Q = np.diag(np.asarray(cfg.q_diag, float))
        self.R_diag = np.asarray(cfg.r_diag, float)
        self._A = np.ascontiguousarray(model.A, dtype=float)
        self._p = np.zeros(9)  # the model's parameters; [6:9] the disturbance (the kernel writes it)
        self._p[:len(model.params)] = model.params
        dc = cfg.disturbance
        self.n_dist = 3 if (dc.enabled and self.adaptive) else 0
        self._d_scale = float(dc.scale_mps2)
        # the yaw torque beside the force (last parameter), only with the force
        self.n_tau = 1 if (self.n_dist and dc.yaw_torque_scale_nm > 0) else 0
        self._tau_scale = float(dc.yaw_torque_scale_nm) if self.n_tau else 0.0
        npar = model.n_motors + self.n_dist + self.n_tau
        self._lo = np.full(npar, float(cfg.theta_internal[0]))
        self._hi = np.full(npar, float(cfg.theta_internal[1]))
        nd = model.n_motors + self.n_dist
        self._lo[model.n_motors:nd] = -dc.max_mps2 / dc.scale_mps2
        self._hi[model.n_motors:nd] = dc.max_mps2 / dc.scale_mps2
        if self.n_tau:
            self._lo[nd] = -dc.yaw_torque_max_nm / dc.yaw_torque_scale_nm
            self._hi[nd] = dc.yaw_torque_max_nm / dc.yaw_torque_scale_nm
        self._delay = int(cfg.measurement_delay_steps)
        self._lead = int(cfg.command_delay_steps)
        td = dc.output_time_constant_s
        self._d_alpha = 1.0 if td <= 0 else 1.0 - math.exp(-model.dt / td)
        tau = cfg.motor_time_constant_s
        self._alpha = 1.0 if tau <= 0 else 1.0 - math.exp(-model.dt / tau)
        # the lagged thrust's mean over a step, T0 + beta (u - T0), while its end is T0 + alpha (u - T0)
        self._beta = 1.0 if tau <= 0 else 1.0 - (tau / model.dt) * self._alpha
        # the disturbance's random walk: its variance grows by rw^2 dt per step (parameter units)
        self._d_walk = (dc.random_walk_mps2_per_sqrt_s / dc.scale_mps2) ** 2 * model.dt if self.n_dist else 0.0
        # the diagonal of S that walks: the force's three entries and the torque's
        self._walk = np.zeros(npar)
        self._walk[model.n_motors:nd] = self._d_walk
        if self.n_tau:
            self._walk[nd] = (dc.yaw_torque_random_walk_nm_per_sqrt_s / dc.yaw_torque_scale_nm) ** 2 * model.dt
        self._walk_idx = np.flatnonzero(self._walk)
        # the walk's diagonal entries of S as flat indices (S is npar x npar, C order), and their steps
        self._walk_flat = self._walk_idx * (npar + 1)
        self._walk_step = self._walk[self._walk_idx]
        self._dt = float(model.dt)
        self._lam = float(cfg.forgetting)
        self._clip_lo, self._clip_hi = map(float, cfg.clip)
        self._th_lo, self._th_hi = map(float, cfg.theta_internal)
        n = self.n
        # Two buffer sets, swapped after an accepted step (no copies on the hot path).
        self._buf = [
            dict(x=np.zeros(NX), th=np.zeros(npar), P=np.eye(NX), S=np.eye(npar), Ups=np.zeros((NX, npar)))
            for _ in range(2)]
        self.x_prior = np.zeros(NX)
        self.P_prior = np.eye(NX)
        # the rows fused: the paper's nine, and the vertical velocity as a tenth with ``fuse_vz``
        # (not screened: the anomaly detector watches the nine); the logs (``innovation``, ``K``,
        # ``Gamma``, ``used``) are of the nine
        self.fuse_vz = bool(cfg.fuse_vz)
        ny = NY + int(self.fuse_vz)
        self._midx = np.ascontiguousarray(np.append(MEAS_IDX, [VZ] if self.fuse_vz else []), dtype=np.int64)
        self._y_all, self._r_all = np.zeros(ny), np.zeros(ny)
        self._innov_all, self._sig_all = np.full(ny, np.nan), np.full((ny, ny), np.nan)
        self._K_all, self._G_all = np.zeros((NX, ny)), np.zeros((npar, ny))
        self._use_all = np.zeros(ny, dtype=np.bool_)  # the rows the last step used (:attr:`used`)
        self.n_vz_fused = 0
        # the next step's time update, made ahead by prepare(): its prior, Jacobians and parameters,
        # and what it was made for, (generation, command bytes); None: none made
        self._prep_x, self._prep_P = np.zeros(NX), np.eye(NX)
        self._prep_F, self._prep_E = np.zeros((NX, NX)), np.zeros((NX, npar))
        self._prep_p = self._p.copy()
        self._prep_key: tuple[int, bytes] | None = None
        self._gen = 0  # counts the changes of the filter's state (steps, resets, seeded estimates)
        self.reset(np.zeros(NX))

    # -- state access ---------------------------------------------------------------
    # (the logs of the paper's nine rows are views made on access, not kept: a copied filter,
    # deepcopy or pickle, would keep a view detached from the array its update writes)
    @property
    def innovation(self) -> np.ndarray:
        """The last step's innovation of the nine rows against the prior (NaN where y was not finite)."""
        return self._innov_all[:NY]

    @property
    def innovation_cov(self) -> np.ndarray:
        """The last step's C P- C' + R of the nine rows (with that step's R)."""
        return self._sig_all[:NY, :NY]

    @property
    def K(self) -> np.ndarray:
        """The last step's Kalman gain (12 x 9; zero columns for rows not used)."""
        return self._K_all[:, :NY]

    @property
    def Gamma(self) -> np.ndarray:
        """The last step's adaptive gain (parameters x 9; zero columns for rows not used)."""
        return self._G_all[:, :NY]

    @property
    def x(self) -> np.ndarray:
        return self._buf[0]["x"]

    x_post = x

    @property
    def P(self) -> np.ndarray:
        return self._buf[0]["P"]

    P_post = P

    @property
    def theta_internal(self) -> np.ndarray:
        """The unclipped internal estimate (box ``cfg.theta_internal``)."""
        return self._buf[0]["th"][:self.n]

    @property
    def theta(self) -> np.ndarray:
        """Fault estimate for the controller, clipped to ``cfg.clip`` ([0, 1])."""
        return self._buf[0]["th"][:self.n].clip(self._clip_lo, self._clip_hi)

    @property
    def disturbance(self) -> np.ndarray | None:
        """The estimated external acceleration [m/s^2], world frame z up (None when not estimated);
        times the believed mass it is the force."""
        if not self.n_dist:
            return None
        return self._d_out.copy()

    @property
    def disturbance_raw(self) -> np.ndarray | None:
        """The adaptive law's own disturbance estimate [m/s^2] (before the output low-pass)."""
        if not self.n_dist:
            return None
        return self._d_scale * self._buf[0]["th"][self.n:self.n + self.n_dist]

    @property
    def yaw_torque(self) -> float | None:
        """The estimated yaw torque about the body z axis [N m] (None when not estimated)."""
        if not self.n_tau:
            return None
        return self._tau_scale * float(self._buf[0]["th"][-1])

    @property
    def u_acting(self) -> np.ndarray:
        """The thrusts acting now [N]: the last command through the assumed motor lag
        (``motor_time_constant_s``; without one, the last command)."""
        return self._u_eff

    @property
    def u_measured(self) -> np.ndarray:
        """The thrusts that acted over the step the last measurement closed [N]: :attr:`u_acting`
        as many steps back as the measurement is delayed (``measurement_delay_steps``). What a
        model of that measurement must be driven with (the onset isolator)."""
        return self._u_hist[0]

    @property
    def S(self) -> np.ndarray:
        return self._buf[0]["S"]

    @property
    def Upsilon(self) -> np.ndarray:
        return self._buf[0]["Ups"]

    @property
    def healthy(self) -> bool:
        return self._healthy

    # -- lifecycle ------------------------------------------------------------------
    def reset(self, x0: np.ndarray, theta0: np.ndarray | None = None) -> None:
        """Restart at state x0 (12,) with P0, S0, Upsilon = 0 and theta0 (default cfg.theta0)."""
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (NX,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"x0 must be {NX} finite numbers, got {x0!r}")
        cfg = self.cfg
        th0 = np.full(self.n, cfg.theta0) if theta0 is None else np.asarray(theta0, float)
        if th0.shape != (self.n,) or not np.all(np.isfinite(th0)):
            raise ValueError(f"theta0 must be {self.n} finite numbers, got {theta0!r}")
        if not self.adaptive:
            th0 = np.zeros(self.n) if theta0 is None else th0
        self._gen += 1
        b = self._buf[0]
        b["x"][:] = x0
        b["th"][:] = 0.0
        b["th"][:self.n] = th0
        b["P"][:, :] = np.diag(np.asarray(cfg.p0_diag, float))
        b["S"][:, :] = cfg.s0 * np.eye(len(b["th"]))
        b["Ups"][:, :] = 0.0
        self._x_out = x0.copy()  # the estimate handed out (predicted over the latency)
        self._u_hist = [self.model.hover_thrust()] * (self._delay + 1)  # commands, oldest first
        self._u_eff = self.model.hover_thrust()  # thrust after the assumed motor lag
        self._warm_steps = int(round(cfg.disturbance.fault_warmup_s / self.model.dt)) if self.n_dist else 0
        self._d_out = np.zeros(3)
        self.x_prior[:] = x0
        self.P_prior[:, :] = b["P"]
        self._u_last = self.model.hover_thrust()
        self._healthy = True
        self._held = False  # adaptation held (hold_adaptation: the vehicle rests on the ground)
        self.status = Status.OK
        self.k = 0
        self.n_prepared = 0  # steps that used the time update prepare() had made
        self.n_rejected_rows = 0
        self.n_bad_input = 0

    def seed_fault(self, theta: np.ndarray, hold_s: float = 0.0) -> None:
        """Restart the adaptive law from the fault estimate ``theta`` (a single-motor isolation at
        onset): the internal estimate set, Zhang's Upsilon cleared (its history described the old
        fault), S back to its initial value so the law can refine the new estimate and learn what
        else changed; the state and its covariance are kept. (Measured alternatives: S kept for
        every motor slowed the eq. (15) convergence to 4.6 s in the worst trial; S kept for the
        isolated motor only, with the fit confirmed over half a window, flipped 12 of 54 single-motor
        hover flights at 0.5-0.8 against 1 of 54.)

        ``hold_s``: the motor faults are then held at ``theta`` for that long (only the disturbance,
        if estimated, adapts), as after a reset; for a stopped rotor, whose sudden loss the law would
        otherwise spread over the rotors left while the vehicle recovers (docs/rotor_loss.md)."""
        th = np.asarray(theta, float)
        if th.shape != (self.n,) or not np.all(np.isfinite(th)):
            raise ValueError(f"theta must be {self.n} finite numbers, got {theta!r}")
        if not hold_s >= 0.0:
            raise ValueError(f"hold_s must be >= 0 s (math.inf: for good), got {hold_s!r}")
        if not self.adaptive:
            return
        self._gen += 1
        b = self._buf[0]
        n = self.n
        b["th"][:n] = np.clip(th, self._th_lo, self._th_hi)
        b["Ups"][:, :n] = 0.0
        self._set_fault_gain(b, self.cfg.s0)
        self._warm_steps = max(0, int(round(hold_s / self.model.dt))) if math.isfinite(hold_s) else sys.maxsize

    def restart_fault_gain(self, disturbance: bool = False) -> None:
        """Covariance resetting after a detected change of the faults: S's motor block back to s0,
        its cross terms with the disturbance cleared; with ``disturbance`` the disturbance's block
        too (all of S at s0, as at the start). The estimates, Upsilon and the state are kept.
        Under a long memory (forgetting 0.998: 5 s) S has shrunk to what seconds of steady data
        justify, and the law would take a new fault in as slowly as that memory forgets the old one
        (docs/estimation.md, "Covariance resetting").

        Why the disturbance may be restarted too: a uniform loss and a vertical force look the same
        in hover, and the split between them that the old S carries (made under the old faults, the
        start-up's included) is kept by the fault block's restart alone; on the matched plant two of
        five Fig. 4 trials then kept a uniform 0.03-0.07 excess on every motor, paired with a 0.3-0.4
        m/s^2 upward force that is not there, for up to 19 s after the change."""
        if self.adaptive:
            if disturbance:
                b = self._buf[0]
                b["S"][:, :] = self.cfg.s0 * np.eye(len(b["th"]))
            else:
                self._set_fault_gain(self._buf[0], self.cfg.s0)

    def hold_adaptation(self, on: bool) -> None:
        """Hold the adaptive law (``on``) or let it run again: while held, the fault and disturbance
        estimates, S and Upsilon stay as they are and only the state is filtered, with the faults
        last estimated (for a vehicle resting on the ground, whose reaction the law takes for lost
        thrust: :meth:`FTCPipeline.set_ground_contact <companion.core.pipeline.FTCPipeline.set_ground_contact>`).
        Let go, Upsilon restarts at zero: it describes how the state moved with the parameters, and
        was not propagated meanwhile. No-op for the EKF."""
        on = bool(on)
        if not self.adaptive or on == self._held:
            return
        self._held = on
        self._gen += 1
        if not on:
            self._buf[0]["Ups"][:, :] = 0.0

    @property
    def adaptation_held(self) -> bool:
        return self._held

    def _set_fault_gain(self, b, s: float) -> None:
        """S's motor block of buffer set ``b`` to s I (the disturbance keeps its own block)."""
        n = self.n
        b["S"][:n, :] = 0.0
        b["S"][:, :n] = 0.0
        b["S"][:n, :n] = s * np.eye(n)

    def seed_disturbance(self, d: np.ndarray) -> None:
        """Set the disturbance estimate (and what the NMPC is handed) to ``d`` [m/s^2, world, z
        up]: after a stopped rotor is named, the disturbance it was taken for in the meantime is
        given back (the loss is now in the fault). No-op without a disturbance estimate."""
        if not self.n_dist:
            return
        d = np.asarray(d, float)
        if d.shape != (3,) or not np.all(np.isfinite(d)):
            raise ValueError(f"disturbance must be 3 finite numbers, got {d!r}")
        self._gen += 1
        self._buf[0]["th"][self.n:self.n + self.n_dist] = d / self._d_scale
        self._d_out = d.copy()

    # -- the step -------------------------------------------------------------------
    def prepare(self, u: np.ndarray) -> None:
        """Make the time update of the next :meth:`step` now, for the command ``u`` it will be given
        (the prior, its Jacobians: everything :func:`_predict` does, which needs no measurement).
        That step uses it if it is given the same command (bit for bit) and the filter did not
        change in between (no step, reset or seeded estimate); otherwise it makes its own. So it
        never changes a result: a live loop calls it between steps, taking the time
        update out of the time from telemetry to setpoint (:meth:`FTCPipeline.prepare
        <companion.core.pipeline.FTCPipeline.prepare>`)."""
        self._prep_key = None
        u = np.asarray(u, dtype=float)
        if not self._healthy or u.shape != (self.n,) or not np.isfinite(u).all():
            return  # (the step handles these itself)
        # the thrust that will act, as step() derives it: through the lag, then the delay
        u_step = self._lagged_mean(u)
        u_act = self._u_hist[1] if self._delay else u_step
        cur = self._buf[0]
        self._prep_p[:] = self._p
        _predict(cur["x"], cur["th"], cur["P"], u_act, self.Q, self._A, self._prep_p, self._dt, self._d_scale,
                 self._tau_scale, self._prep_x, self._prep_P, self._prep_F, self._prep_E)
        self._prep_key = (self._gen, u.tobytes())

    def step(self, y: np.ndarray, u: np.ndarray, r_diag: np.ndarray | None = None,
             mask: np.ndarray | None = None, vz: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Advance one period: ``u`` (n,) applied over the last dt, ``y`` (9,) measured now.

        ``r_diag`` (9,) overrides the measurement variances for this step (``inf`` drops a row);
        ``mask`` (bool 9) marks rows to use (False = rejected). Non-finite y rows are never used.
        ``vz``: the vertical velocity measured with y (up, m/s), fused with variance ``r_vz`` when
        the config's ``fuse_vz`` is on (None or not finite: not measured; ignored otherwise).
        Returns copies of ``(x_hat, theta_hat_clipped)``. A diverged filter keeps returning its
        last good estimate with ``healthy`` False until :meth:`reset`.
        """
        if not self._healthy:
            self.status = Status.DIVERGED
            return self._x_out.copy(), self.theta
        y = np.asarray(y, dtype=float)
        u = np.asarray(u, dtype=float)
        if y.shape != (NY,):
            raise ValueError(f"y must have {NY} entries, got shape {y.shape}")
        if u.shape != (self.n,):
            raise ValueError(f"u must have {self.n} entries, got shape {u.shape}")
        if r_diag is None:
            r = self.R_diag
        else:
            r = np.asarray(r_diag, dtype=float)
            if r.shape != (NY,) or not r.min() > 0.0:  # a NaN's min is NaN, not > 0 either
                raise ValueError(f"r_diag must be {NY} positive variances (inf drops a row), got {r_diag!r}")
        use = use9 = self._use_all[:NY]
        np.isfinite(y, out=use)
        use &= np.isfinite(r)
        if mask is not None:
            use &= np.asarray(mask, dtype=bool)
        if self.fuse_vz:  # the tenth row: y and r copied in beside it (use is a view of its rows)
            self._y_all[:NY] = y
            self._r_all[:NY] = r
            vz = math.nan if vz is None else float(vz)
            self._y_all[NY] = vz
            self._r_all[NY] = self.cfg.r_vz
            self._use_all[NY] = math.isfinite(vz)
            self.n_vz_fused += int(self._use_all[NY])
            y, r, use = self._y_all, self._r_all, self._use_all
        adapt = self.adaptive and not self._held
        key = self._prep_key
        prepared = key is not None and key[0] == self._gen and key[1] == u.tobytes()
        self._prep_key = None
        self._gen += 1
        bad_u = not np.isfinite(u).all()
        if bad_u:
            u = self._u_last
            adapt = False
            self.n_bad_input += 1
        else:
            self._u_last = u.copy()
        # the thrust that acted: the command through the assumed motor lag; the model is driven
        # with its mean over the step (what the velocities integrate), the lag's state is its end
        u_step = self._lagged_mean(u)
        self._u_eff = self._u_eff + self._alpha * (u - self._u_eff)
        hist = self._u_hist
        hist.append(u_step)
        del hist[0]
        u = hist[0]  # with a measurement delay the filter runs that many steps behind
        cur, new = self._buf
        if self._warm_steps and not self._held:  # (a hold pauses the warm-up's count)
            self._hold_faults(cur)
        if self._walk_idx.size and adapt and not self._warm_steps:
            cur["S"].reshape(-1)[self._walk_flat] += self._walk_step  # (a view: S is contiguous)
        if prepared:  # the time update made by prepare() for this command and this state
            self.n_prepared += 1
            self._p[:] = self._prep_p
            st = _update(self._prep_x, self._prep_P, self._prep_F, self._prep_E, cur["th"], cur["S"], cur["Ups"],
                         y, r, use, self._midx, self._lam, adapt, self.cfg.s_min, self.cfg.s_max, self._lo, self._hi,
                         self.cfg.wrap_yaw, self.cfg.p_max_trace,
                         new["x"], new["th"], new["P"], new["S"], new["Ups"],
                         self.x_prior, self.P_prior, self._innov_all, self._sig_all, self._K_all, self._G_all)
        else:
            st = _filter_step(cur["x"], cur["th"], cur["P"], cur["S"], cur["Ups"], y, u, r, use, self._midx, self.Q,
                              self._A, self._p, self._dt, self._lam, adapt, self.cfg.s_min,
                              self.cfg.s_max, self._lo, self._hi, self.cfg.wrap_yaw,
                              self.cfg.p_max_trace,
                              new["x"], new["th"], new["P"], new["S"], new["Ups"],
                              self.x_prior, self.P_prior, self._innov_all, self._sig_all,
                              self._K_all, self._G_all, self._d_scale, self._tau_scale)
        self.k += 1
        self.n_rejected_rows += NY - int(np.count_nonzero(use9))
        if st == 3:
            self._healthy = False
            self.status = Status.DIVERGED
        else:
            self._buf.reverse()
            self.status = Status.BAD_INPUT if bad_u else _STATUS[st]
            self._x_out = self._predict_out()
            if self.n_dist:
                self._d_out += self._d_alpha * (self.disturbance_raw - self._d_out)
        return self._x_out.copy(), self.theta

    @property
    def used(self) -> np.ndarray:
        """The measurement rows the last step fused (a copy; all False before the first)."""
        return self._use_all[:NY].copy()

    def _lagged_mean(self, u: np.ndarray) -> np.ndarray:
        """The mean over the next step of the thrust that command ``u`` makes through the assumed
        motor lag, from the lag's state now (what the model is driven with)."""
        return self._u_eff + self._beta * (u - self._u_eff)

    def _hold_faults(self, b) -> None:
        """During the fault warm-up: the motor block of S at s_min (the law leaves theta where it
        is, the disturbance adapts); at its end S's motor block restarts at s0."""
        self._warm_steps -= 1
        self._set_fault_gain(b, self.cfg.s_min if self._warm_steps > 0 else self.cfg.s0)
        if self._warm_steps == 0:
            b["Ups"][:, :self.n] = 0.0

    def _predict_out(self) -> np.ndarray:
        """The filter's estimate (at the measurement's time) predicted over the latency: the
        measurement delay with the thrusts that acted since, then the command delay with the
        newest (the command in flight); the estimate itself without latency."""
        k = self._delay + self._lead
        x = self.x
        if k == 0:
            return x.copy()
        b = self._buf[0]
        omt = 1.0 - b["th"][:self.n].clip(self._clip_lo, self._clip_hi)
        w = np.empty(4)
        out = np.empty(NX)
        x = x.copy()
        for j in range(k):
            u = self._u_hist[min(1 + j, self._delay)]
            np.dot(self._A, omt * u, out=w)
            if self.n_tau:
                w[3] += self._tau_scale * b["th"][-1]
            euler_step(x, w, self._p, self._dt, out)
            x, out = out, x
        return x


class EKF(AEKF):
    """The EKF baseline: the same filter with theta fixed (at 0 unless reset says otherwise)."""

    def __init__(self, model: Model, cfg: EstimatorConfig):
        super().__init__(model, cfg, adaptive=False)


def make_estimator(model: Model, cfg: EstimatorConfig) -> AEKF | None:
    """The estimator ``cfg.kind`` names; ``None`` for ``truth`` (the pipeline uses the plant state)."""
    if cfg.kind == "truth":
        return None
    return AEKF(model, cfg, adaptive=(cfg.kind == "aekf"))
