"""A PX4-style cascaded multicopter controller: the baseline a user would fly instead of the NMPC.

The structure is PX4's (mc_pos_control, mc_att_control, mc_rate_control, control_allocator), in
this vehicle's units and the core's z-up frame (state as in :mod:`companion.core.model`)::

    position P --> velocity PID --> thrust vector --> attitude P --> body-rate PID --> allocation
    (MPC_XY_P)    (MPC_*_VEL_*_ACC)  (tilt limit,     (MC_*_P,       (MC_*RATE_P/I/D,  (pseudo-inverse,
                   integrator with    thrust limits,   yaw last)      integrators with   PX4's sequential
                   anti-windup)       yaw setpoint)                   saturation-aware   desaturation)
                                                                      anti-windup)

It is fault-unaware, as stock PX4 is: no fault estimate enters it; its integrators are what
absorbs a weak motor. Everything is plain arrays; :class:`PX4Cascade` keeps the integrator and
filter states between calls of :meth:`PX4Cascade.update`, one call per control period ``dt``.

Units. PX4's position and velocity gains are already physical (1/s, m/s^2 per m/s...). Its rate
gains produce *normalised* torque: 1 is the full authority of the mixer about that axis. Here a
normalised torque of 1 about axis k is ``tau_max[k] = sum_i max(A[k, i], 0) u_max`` (every rotor
that pushes that way at full thrust, the others off): 4.29 N m in roll, 3.71 N m in pitch and
0.24 N m in yaw for the shipped hexacopter. So a rate gain ``P`` gives an angular acceleration of
``P tau_max / J`` per rad/s of rate error, which is how the same PX4 number means the same
bandwidth on a vehicle of another size (for roll here: 0.15 x 156 = 23 rad/s, PX4's usual rate
loop crossover). Collective thrust limits (MPC_THR_MIN / MAX) are fractions of ``n u_max``.

Rates: the model integrates the Euler-angle rates with Euler's equations (paper eq. 1), i.e. it
treats them as body rates; the rate loop uses them as such, as the NMPC's model does.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np
from pydantic import Field, model_validator

from companion.base.config import NonNegFloat, PosFloat, Frozen
from companion.core.model import ATT_IDX, NX, POS_IDX, RATE_IDX, VEL_IDX, Model


# --------------------------------------------------------------------------- configuration
_Gain = NonNegFloat
_Pos = PosFloat


class PositionGains(Frozen):
    """PX4 mc_pos_control (names lower-cased; units in the comments of configs/cascade.yaml)."""

    mpc_xy_p: _Pos
    mpc_z_p: _Pos
    mpc_xy_vel_p_acc: _Pos
    mpc_xy_vel_i_acc: _Gain
    mpc_xy_vel_d_acc: _Gain
    mpc_z_vel_p_acc: _Pos
    mpc_z_vel_i_acc: _Gain
    mpc_z_vel_d_acc: _Gain
    mpc_xy_vel_max_mps: _Pos
    mpc_z_vel_max_up_mps: _Pos
    mpc_z_vel_max_dn_mps: _Pos
    mpc_tiltmax_air_deg: float = Field(gt=0.0, le=89.0, allow_inf_nan=False)
    mpc_thr_min: float = Field(ge=0.0, lt=1.0, allow_inf_nan=False)
    mpc_thr_max: float = Field(gt=0.0, le=1.0, allow_inf_nan=False)
    mpc_veld_lp_hz: _Pos
    feedforward: bool = True

    @model_validator(mode="after")
    def _check(self) -> "PositionGains":
        if self.mpc_thr_min >= self.mpc_thr_max:
            raise ValueError(f"mpc_thr_min ({self.mpc_thr_min}) must be below mpc_thr_max ({self.mpc_thr_max})")
        return self


class AttitudeGains(Frozen):
    """PX4 mc_att_control: rad/s of rate setpoint per rad of attitude error, rate limits."""

    mc_roll_p: _Pos
    mc_pitch_p: _Pos
    mc_yaw_p: _Pos
    mc_rollrate_max_degps: _Pos
    mc_pitchrate_max_degps: _Pos
    mc_yawrate_max_degps: _Pos


class RateGains(Frozen):
    """PX4 mc_rate_control: normalised torque per rad/s (P), per rad (I), per rad/s^2 (D)."""

    mc_rollrate_p: _Gain
    mc_rollrate_i: _Gain
    mc_rollrate_d: _Gain
    mc_pitchrate_p: _Gain
    mc_pitchrate_i: _Gain
    mc_pitchrate_d: _Gain
    mc_yawrate_p: _Gain
    mc_yawrate_i: _Gain
    mc_yawrate_d: _Gain
    mc_rr_int_lim: _Gain
    mc_pr_int_lim: _Gain
    mc_yr_int_lim: _Gain
    dterm_cutoff_hz: _Pos
    mc_yaw_tq_cutoff_hz: _Gain = 0.0  # low-pass of the yaw torque setpoint; 0: off


class AllocationConfig(Frozen):
    """PX4's sequential desaturation: extra headroom above u_max granted to yaw (fraction of the range)."""

    yaw_headroom: float = Field(0.15, ge=0.0, le=1.0, allow_inf_nan=False)


class CascadeConfig(Frozen):
    name: str = "px4-cascade"
    position: PositionGains
    attitude: AttitudeGains
    rate: RateGains
    allocation: AllocationConfig = AllocationConfig()


# --------------------------------------------------------------------------- allocation
class Allocator:
    """Pseudo-inverse allocation with PX4's sequential desaturation (airmode off).

    1. thrust, roll and pitch through the pseudo-inverse;
    2. if a rotor leaves [u_min, u_max]: shift along the thrust direction, reducing thrust only;
       then scale roll, then pitch, down as far as needed (PX4's ``desaturateActuators``);
    3. add yaw, desaturate along the yaw direction alone (roll and pitch are kept), with
       ``yaw_headroom`` of extra room above u_max so some yaw survives at full thrust;
    4. reduce thrust once more if a rotor is still above u_max; clip.
    """

    def __init__(self, A: np.ndarray, u_min: float, u_max: float, yaw_headroom: float = 0.15):
        self.A = np.asarray(A, float)
        self.P = np.linalg.pinv(self.A)  # n x 4, columns: thrust, roll, pitch, yaw directions
        self.u_min, self.u_max = float(u_min), float(u_max)
        self.yaw_headroom = float(yaw_headroom)

    @staticmethod
    def _gain(u, v, lo, hi):
        """PX4 computeDesaturationGain: the k that brings u + k v back into [lo, hi] (sum of the
        most negative and most positive needed)."""
        k_min = k_max = 0.0
        for ui, vi in zip(u, v):
            if abs(vi) < 1e-9:
                continue
            for bound, out in ((lo, ui < lo), (hi, ui > hi)):
                if out:
                    k = (bound - ui) / vi
                    k_min, k_max = min(k_min, k), max(k_max, k)
        return k_min + k_max

    def _desaturate(self, u, v, lo, hi, k_min=-math.inf):
        """Move u by k v, k in [k_min, 0], to bring it into [lo, hi] (only ever removing v).
        PX4 applies the gain, then half of the gain still needed."""
        total = 0.0
        for frac in (1.0, 0.5):
            k = min(frac * self._gain(u, v, lo, hi), 0.0)
            k = max(k, k_min - total)
            total += k
            u = u + k * v
        return u

    def allocate(self, wrench: np.ndarray) -> np.ndarray:
        """Motor thrusts for the demanded [T, tau_phi, tau_theta, tau_psi] (always within bounds)."""
        w = np.asarray(wrench, float)
        lo, hi = self.u_min, self.u_max
        P = self.P
        u = P[:, :3] @ w[:3]
        u = self._desaturate(u, P[:, 0], lo, hi)  # reduce thrust only
        u = self._desaturate(u, P[:, 1] * w[1], lo, hi, k_min=-1.0)  # then scale roll down
        u = self._desaturate(u, P[:, 2] * w[2], lo, hi, k_min=-1.0)  # then pitch
        u = u + P[:, 3] * w[3]
        yaw_hi = hi + (hi - lo) * self.yaw_headroom
        u = self._desaturate(u, P[:, 3] * w[3], lo, yaw_hi, k_min=-1.0)  # yaw only, roll/pitch kept
        u = self._desaturate(u, P[:, 0], lo, hi)  # reduce thrust only
        return np.clip(u, lo, hi)


# --------------------------------------------------------------------------- controller
class CascadeStatus(Enum):
    OK = "ok"
    INVALID_INPUT = "invalid_input"  # non-finite or mis-shaped state or setpoint: hover trim returned


@dataclass
class CascadeOutput:
    u: np.ndarray  # motor thrusts [N], finite, within bounds
    status: CascadeStatus
    wrench: np.ndarray  # demanded [T, tau_phi, tau_theta, tau_psi]
    attitude_sp: np.ndarray  # [phi, theta, psi] setpoint [rad]
    rate_sp: np.ndarray  # body-rate setpoint [rad/s]
    message: str = ""  # what was wrong with the input, or which axes the allocation could not meet


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class PX4Cascade:
    """The cascade with its states (velocity and rate integrators, D-term filters)."""

    def __init__(self, model: Model, cfg: CascadeConfig):
        self.model, self.cfg = model, cfg
        self.dt = model.dt
        self.mass, self.g = float(model.params[0]), float(model.params[1])
        self.J = np.asarray(model.params[2:5], float)
        A = model.A
        self.n = A.shape[1]
        self.tau_max = np.array([np.sum(np.maximum(A[k], 0.0)) * model.u_max for k in (1, 2, 3)])
        self.alloc = Allocator(A, model.u_min, model.u_max, cfg.allocation.yaw_headroom)
        r = cfg.rate
        self.kp = np.array([r.mc_rollrate_p, r.mc_pitchrate_p, r.mc_yawrate_p])
        self.ki = np.array([r.mc_rollrate_i, r.mc_pitchrate_i, r.mc_yawrate_i])
        self.kd = np.array([r.mc_rollrate_d, r.mc_pitchrate_d, r.mc_yawrate_d])
        self.i_lim = np.array([r.mc_rr_int_lim, r.mc_pr_int_lim, r.mc_yr_int_lim])
        a = cfg.attitude
        self.att_p = np.array([a.mc_roll_p, a.mc_pitch_p, a.mc_yaw_p])
        self.rate_max = np.radians([a.mc_rollrate_max_degps, a.mc_pitchrate_max_degps, a.mc_yawrate_max_degps])
        self.a_d = 1.0 - math.exp(-2 * math.pi * r.dterm_cutoff_hz * self.dt)
        self.a_v = 1.0 - math.exp(-2 * math.pi * cfg.position.mpc_veld_lp_hz * self.dt)
        fc = r.mc_yaw_tq_cutoff_hz
        self.a_yaw = 1.0 if fc <= 0 else 1.0 - math.exp(-2 * math.pi * fc * self.dt)
        self.t_total_max = self.n * model.u_max
        self.reset()

    def reset(self) -> None:
        self.vel_int = np.zeros(3)  # m/s^2 (acceleration the integrator supplies)
        self.rate_int = np.zeros(3)  # normalised torque
        self.sat_pos = np.zeros(3, bool)
        self.sat_neg = np.zeros(3, bool)
        self._rate_prev: np.ndarray | None = None
        self._rate_dot = np.zeros(3)
        self._vel_prev: np.ndarray | None = None
        self._vel_dot = np.zeros(3)
        self._yaw_tq = 0.0

    def hover_trim(self) -> np.ndarray:
        return self.model.hover_thrust()

    # -------------------------------------------------------------- position and velocity
    def _velocity_setpoint(self, pos, pos_sp, vel_ff):
        p = self.cfg.position
        e = pos_sp - pos
        v = np.array([p.mpc_xy_p * e[0], p.mpc_xy_p * e[1], p.mpc_z_p * e[2]]) + vel_ff
        h = math.hypot(v[0], v[1])
        if h > p.mpc_xy_vel_max_mps:
            v[:2] *= p.mpc_xy_vel_max_mps / h
        v[2] = min(max(v[2], -p.mpc_z_vel_max_dn_mps), p.mpc_z_vel_max_up_mps)
        return v

    def _thrust_vector(self, vel, vel_sp, acc_ff):
        """PX4 PositionControl::_velocityControl + _accelerationControl + thrust limits, in N
        (world frame, z up). Returns the saturated thrust vector."""
        p, m, dt = self.cfg.position, self.mass, self.dt
        if self._vel_prev is None:
            self._vel_prev = vel.copy()
        self._vel_dot += self.a_v * ((vel - self._vel_prev) / dt - self._vel_dot)
        self._vel_prev = vel.copy()
        kp = np.array([p.mpc_xy_vel_p_acc, p.mpc_xy_vel_p_acc, p.mpc_z_vel_p_acc])
        ki = np.array([p.mpc_xy_vel_i_acc, p.mpc_xy_vel_i_acc, p.mpc_z_vel_i_acc])
        kd = np.array([p.mpc_xy_vel_d_acc, p.mpc_xy_vel_d_acc, p.mpc_z_vel_d_acc])
        ev = vel_sp - vel
        acc = kp * ev + self.vel_int - kd * self._vel_dot + acc_ff
        # vertical first: collective within [thr_min, thr_max] of n u_max
        t_min, t_max = p.mpc_thr_min * self.t_total_max, p.mpc_thr_max * self.t_total_max
        fz_unsat = m * (acc[2] + self.g)
        fz = min(max(fz_unsat, t_min), t_max)
        # horizontal: within the tilt limit and what is left of the collective
        fxy = m * acc[:2]
        lim = min(fz * math.tan(math.radians(p.mpc_tiltmax_air_deg)), math.sqrt(max(t_max ** 2 - fz ** 2, 0.0)))
        h = math.hypot(fxy[0], fxy[1])
        fxy_sat = fxy * (lim / h) if h > lim else fxy
        # integrators: vertical stops in the saturated direction; horizontal tracking anti-windup
        ez = ev[2]
        if (fz_unsat >= t_max and ez > 0) or (fz_unsat <= t_min and ez < 0):
            ez = 0.0
        exy = ev[:2].copy()
        if h > lim and kp[0] > 0:
            exy -= (fxy - fxy_sat) / m / kp[0]
        self.vel_int[:2] += ki[:2] * exy * dt
        self.vel_int[2] += ki[2] * ez * dt
        # PX4 bounds the vertical integrator to gravity (it cannot supply more than 1 g)
        self.vel_int[2] = min(max(self.vel_int[2], -self.g), self.g)
        return np.array([fxy_sat[0], fxy_sat[1], fz])

    # -------------------------------------------------------------- attitude and rates
    @staticmethod
    def attitude_from_thrust(F: np.ndarray, yaw_sp: float) -> tuple[float, float, float]:
        """(phi, theta, |F|) whose body z axis is along F, at yaw yaw_sp (ZYX, z up)."""
        Tn = float(np.linalg.norm(F))
        b = F / Tn
        s, c = math.sin(yaw_sp), math.cos(yaw_sp)
        phi = math.asin(min(max(b[0] * s - b[1] * c, -1.0), 1.0))
        theta = math.atan2(b[0] * c + b[1] * s, b[2])
        return phi, theta, Tn

    def _rate_torque(self, rate, rate_sp):
        """PX4 RateControl::update: P on the error, D on the (filtered) measured rate's
        derivative, integrator with saturation-aware anti-windup; normalised torque out."""
        dt = self.dt
        if self._rate_prev is None:
            self._rate_prev = rate.copy()
        self._rate_dot += self.a_d * ((rate - self._rate_prev) / dt - self._rate_dot)
        self._rate_prev = rate.copy()
        e = rate_sp - rate
        tn = self.kp * e + self.rate_int - self.kd * self._rate_dot
        self._yaw_tq += self.a_yaw * (tn[2] - self._yaw_tq)  # PX4's MC_YAW_TQ_CUTOFF
        tn[2] = self._yaw_tq
        ei = e.copy()
        ei[self.sat_pos] = np.minimum(ei[self.sat_pos], 0.0)
        ei[self.sat_neg] = np.maximum(ei[self.sat_neg], 0.0)
        i_factor = np.maximum(0.0, 1.0 - (ei / math.radians(400.0)) ** 2)  # less integration on big errors
        self.rate_int = np.clip(self.rate_int + i_factor * self.ki * ei * dt, -self.i_lim, self.i_lim)
        return tn

    # -------------------------------------------------------------- one period
    def update(self, x: np.ndarray, pos_sp: np.ndarray, yaw_sp: float, vel_ff: np.ndarray | None = None,
               acc_ff: np.ndarray | None = None) -> CascadeOutput:
        """One control period from the state x (12, z up) to the position setpoint (3,) and yaw.

        Never raises on numbers: a non-finite or mis-shaped input gives the hover trim with
        status INVALID_INPUT and leaves the integrators untouched.
        """
        try:
            x = np.asarray(x, float).reshape(-1)
            pos_sp = np.asarray(pos_sp, float).reshape(-1)
            vel_ff = np.zeros(3) if vel_ff is None or not self.cfg.position.feedforward else np.asarray(vel_ff, float).reshape(-1)
            acc_ff = np.zeros(3) if acc_ff is None or not self.cfg.position.feedforward else np.asarray(acc_ff, float).reshape(-1)
            yaw_sp = float(yaw_sp)
        except (TypeError, ValueError) as err:
            return self._invalid(f"unusable input: {err}")
        shapes = (x.shape, pos_sp.shape, vel_ff.shape, acc_ff.shape)
        if shapes != ((NX,), (3,), (3,), (3,)):
            return self._invalid(f"mis-shaped input: state {x.shape}, position setpoint {pos_sp.shape}, "
                                 f"velocity feedforward {vel_ff.shape}, acceleration feedforward {acc_ff.shape}")
        bad = [name for name, v in (("state", x), ("position setpoint", pos_sp), ("velocity feedforward", vel_ff),
                                    ("acceleration feedforward", acc_ff), ("yaw setpoint", np.array([yaw_sp])))
               if not np.all(np.isfinite(v))]
        if bad:
            return self._invalid("non-finite " + ", ".join(bad))
        pos, vel = x[POS_IDX], x[VEL_IDX]
        vel_sp = self._velocity_setpoint(pos, pos_sp, vel_ff)
        F = self._thrust_vector(vel, vel_sp, acc_ff)
        phi_sp, theta_sp, T = self.attitude_from_thrust(F, yaw_sp)
        return self.attitude_step(x, np.array([phi_sp, theta_sp, yaw_sp]), T)

    def attitude_step(self, x: np.ndarray, att_sp: np.ndarray, thrust: float) -> CascadeOutput:
        """The inner loops alone: attitude setpoint [phi, theta, psi] and collective [N] to motors
        (what PX4's attitude controller does in stabilised flight; used by the tuning steps)."""
        att = x[ATT_IDX]
        e_att = np.array([att_sp[0] - att[0], att_sp[1] - att[1], _wrap(att_sp[2] - att[2])])
        rate_sp = np.clip(self.att_p * e_att, -self.rate_max, self.rate_max)
        out = self.rate_step(x, rate_sp, thrust)
        out.attitude_sp = np.asarray(att_sp, float)
        return out

    def rate_step(self, x: np.ndarray, rate_sp: np.ndarray, thrust: float) -> CascadeOutput:
        """The rate loop and allocation alone: body-rate setpoint [rad/s] and collective [N]."""
        tn = self._rate_torque(x[RATE_IDX], np.asarray(rate_sp, float))
        wrench = np.array([thrust, *(tn * self.tau_max)])
        u = self.alloc.allocate(wrench)
        miss = wrench[1:] - (self.model.A @ u)[1:]
        tol = 1e-6 * self.tau_max
        self.sat_pos = miss > tol
        self.sat_neg = miss < -tol
        achieved_t = float(np.sum(self.model.A[0] * u))
        cut = [name for name, c in zip(("roll", "pitch", "yaw"), self.sat_pos | self.sat_neg) if c]
        if achieved_t < thrust - 1e-6 * self.t_total_max:
            cut.insert(0, "thrust")
        msg = ("allocation saturated: " + ", ".join(cut) + " reduced") if cut else ""
        return CascadeOutput(u=u, status=CascadeStatus.OK, wrench=wrench, attitude_sp=np.full(3, np.nan),
                             rate_sp=np.asarray(rate_sp, float), message=msg)

    def _invalid(self, msg: str) -> CascadeOutput:
        nan3 = np.full(3, np.nan)
        return CascadeOutput(u=self.hover_trim(), status=CascadeStatus.INVALID_INPUT,
                             wrench=np.full(4, np.nan), attitude_sp=nan3, rate_sp=nan3, message=msg)


__all__ = ["PX4Cascade", "CascadeConfig", "CascadeOutput", "CascadeStatus", "Allocator"]
