"""Setpoints in, motor thrusts out: thrust curve, validation, the simulator's own controllers.

Pure numpy, no I/O. Frames: setpoints arrive in PX4's FRD/NED; the controllers work in the core's
z-up frame (:mod:`companion.core.model`), using the true plant state (the emulated PX4 estimator is
perfect). Allocation is the pseudo-inverse of :func:`companion.core.model.allocation_matrix`,
i.e. the same mixing PX4 does for the airframe geometry, followed by saturation.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pymavlink.dialects.v20 import common as mavlink

from companion.base.config import VehicleConfig
from companion.base.layout import PHI, PHID, POS_IDX, PSI, PSID, PX, PY, THETA, THETAD, VEL_IDX
from companion.core.frames import euler_to_body_rates, quaternion_to_euler
from companion.core.model import allocation_matrix
from sim_bridge.params import ParamStore

MAX_RATE_RADPS = 20.0  # |body rate| setpoints beyond this are rejected as out of range
MAX_TILT_RAD = math.radians(25.0)
# SET_ATTITUDE_TARGET type_mask bits
ATT_IGNORE_ROLL_RATE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
ATT_IGNORE_PITCH_RATE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
ATT_IGNORE_YAW_RATE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
ATT_IGNORE_RATES = ATT_IGNORE_ROLL_RATE | ATT_IGNORE_PITCH_RATE | ATT_IGNORE_YAW_RATE
ATT_IGNORE_THRUST = mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
ATT_IGNORE_ATTITUDE = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE


class SetpointError(ValueError):
    """A setpoint is malformed (NaN, inf, out of range, unsupported group): it is dropped."""


@dataclass(frozen=True)
class ActuatorSetpoint:
    controls: np.ndarray  # n normalised 0..1


@dataclass(frozen=True)
class AttitudeSetpoint:
    rates_frd: np.ndarray | None  # (p, q, r) rad/s, None when ignored
    euler_frd: tuple[float, float, float] | None  # roll, pitch, yaw when an attitude is given
    thrust: float  # normalised collective 0..1


def thrust_curve(c: np.ndarray, params: ParamStore) -> np.ndarray:
    """Normalised motor control 0..1 to thrust in newtons (THR_MDL_FAC, SIM_THR_MIN/MAX_N)."""
    k = params["THR_MDL_FAC"]
    lo, hi = params["SIM_THR_MIN_N"], params["SIM_THR_MAX_N"]
    return lo + (hi - lo) * ((1.0 - k) * c + k * c * c)


def parse_actuator_target(group: int, controls, n_motors: int) -> ActuatorSetpoint:
    """SET_ACTUATOR_CONTROL_TARGET: group 0, the first n controls each in [0, 1]."""
    if group != 0:
        raise SetpointError(f"actuator control group {group} not supported (only 0)")
    c = np.asarray(controls[:n_motors], dtype=float)
    if c.shape != (n_motors,) or not np.all(np.isfinite(c)):
        raise SetpointError(f"actuator controls not finite: {list(c)}")
    if np.any(c < 0.0) or np.any(c > 1.0):
        raise SetpointError(f"actuator controls out of [0, 1]: {list(c)}")
    return ActuatorSetpoint(c)


def parse_attitude_target(type_mask: int, q, rates, thrust: float) -> AttitudeSetpoint:
    """SET_ATTITUDE_TARGET: body rates and/or attitude quaternion, normalised thrust in [0, 1]."""
    if type_mask & ATT_IGNORE_THRUST:
        raise SetpointError("attitude target without thrust is not supported")
    if not math.isfinite(thrust) or not 0.0 <= thrust <= 1.0:
        raise SetpointError(f"thrust {thrust!r} not in [0, 1]")
    rates_ignored = (type_mask & ATT_IGNORE_RATES) == ATT_IGNORE_RATES
    att_ignored = bool(type_mask & ATT_IGNORE_ATTITUDE)
    if rates_ignored and att_ignored:
        raise SetpointError("attitude target ignores both attitude and rates")
    r = None
    if not rates_ignored:
        r = np.array([0.0 if type_mask & bit else float(rates[i])
                      for i, bit in enumerate((ATT_IGNORE_ROLL_RATE, ATT_IGNORE_PITCH_RATE, ATT_IGNORE_YAW_RATE))])
        if not np.all(np.isfinite(r)) or np.any(np.abs(r) > MAX_RATE_RADPS):
            raise SetpointError(f"body rates not finite or beyond {MAX_RATE_RADPS} rad/s: {list(r)}")
    e = None
    if not att_ignored:
        qa = np.asarray(q, dtype=float)
        nq = float(np.linalg.norm(qa)) if np.all(np.isfinite(qa)) else float("nan")
        if not math.isfinite(nq) or abs(nq - 1.0) > 0.1:
            raise SetpointError(f"attitude quaternion not a unit quaternion: {list(qa)}")
        e = quaternion_to_euler(qa / nq)
    return AttitudeSetpoint(r, e, float(thrust))


class FlightController:
    """Rate, attitude and velocity loops plus allocation, all on the true core-frame state."""

    def __init__(self, vehicle: VehicleConfig, params: ParamStore):
        self.v = vehicle
        self.params = params
        self.n = vehicle.n_motors
        self.A = allocation_matrix(vehicle)
        self.A_pinv = np.linalg.pinv(self.A)
        self.J = np.array([vehicle.inertia.jxx_kgm2, vehicle.inertia.jyy_kgm2, vehicle.inertia.jzz_kgm2])
        self.m, self.g = vehicle.mass_kg, vehicle.gravity_mps2
        self.hold_pos: np.ndarray | None = None
        self.hold_yaw = 0.0

    # -- lowest level: collective thrust [N] and body torques -> motor thrusts [N]
    def allocate(self, T: float, tau: np.ndarray) -> np.ndarray:
        u = self.A_pinv @ np.array([T, tau[0], tau[1], tau[2]])
        return np.clip(u, self.v.thrust_min_n, self.v.thrust_max_n)

    def body_rates_flu(self, X: np.ndarray) -> np.ndarray:
        return np.array(euler_to_body_rates(X[PHI], X[THETA], X[PHID], X[THETAD], X[PSID]))

    def rate_control(self, X: np.ndarray, w_des_flu: np.ndarray, T: float) -> np.ndarray:
        w = self.body_rates_flu(X)
        k = self.params["MC_RATE_K"]
        tau = self.J * k * (w_des_flu - w) + np.cross(w, self.J * w)
        return self.allocate(T, tau)

    def attitude_rates(self, X: np.ndarray, phi_d: float, theta_d: float, psi_d: float,
                       ff_flu: np.ndarray | None = None) -> np.ndarray:
        """Desired FLU body rates from a P law on core-frame Euler angles."""
        k = self.params["MC_ATT_K"]
        e_psi = (psi_d - X[PSI] + math.pi) % (2 * math.pi) - math.pi
        rates = np.array(euler_to_body_rates(X[PHI], X[THETA], k * (phi_d - X[PHI]), k * (theta_d - X[THETA]),
                                              k * e_psi))
        return rates if ff_flu is None else rates + ff_flu

    def collective(self, thrust_norm: float) -> float:
        return float(self.n * thrust_curve(np.array(thrust_norm), self.params))

    # -- setpoints
    def from_actuator(self, sp: ActuatorSetpoint) -> np.ndarray:
        return np.clip(thrust_curve(sp.controls, self.params), self.v.thrust_min_n, self.v.thrust_max_n)

    def from_attitude(self, X: np.ndarray, sp: AttitudeSetpoint) -> np.ndarray:
        T = self.collective(sp.thrust)
        ff = None if sp.rates_frd is None else np.array([sp.rates_frd[0], -sp.rates_frd[1], -sp.rates_frd[2]])
        if sp.euler_frd is not None:
            roll, pitch, yaw = sp.euler_frd
            w = self.attitude_rates(X, roll, -pitch, -yaw, ff)
        else:
            w = ff
        return self.rate_control(X, w, T)

    # -- internal modes (Hold, Land, Takeoff)
    def capture_hold(self, X: np.ndarray, z: float | None = None) -> None:
        self.hold_pos = X[POS_IDX].copy()
        if z is not None:
            self.hold_pos[2] = z
        self.hold_yaw = float(X[PSI])

    def velocity_control(self, X: np.ndarray, v_des: np.ndarray) -> np.ndarray:
        """Core-frame velocity setpoint -> tilt and thrust -> rates -> motors."""
        v = X[VEL_IDX]
        a = 2.0 * (v_des - v)
        a[2] += self.g
        a[2] = max(a[2], 0.3 * self.g)
        c, s = math.cos(X[PSI]), math.sin(X[PSI])
        ax_h, ay_h = c * a[0] + s * a[1], -s * a[0] + c * a[1]
        theta_d = max(-MAX_TILT_RAD, min(MAX_TILT_RAD, math.atan2(ax_h, a[2])))
        phi_d = max(-MAX_TILT_RAD, min(MAX_TILT_RAD, -math.atan2(ay_h, a[2])))
        T = self.m * a[2] / max(math.cos(X[PHI]) * math.cos(X[THETA]), 0.5)
        T = min(T, 0.9 * self.n * self.v.thrust_max_n)
        w = self.attitude_rates(X, phi_d, theta_d, self.hold_yaw)
        return self.rate_control(X, w, T)

    def hold(self, X: np.ndarray) -> np.ndarray:
        if self.hold_pos is None:
            self.capture_hold(X)
        e = self.hold_pos - X[POS_IDX]
        v_des = np.clip(1.0 * e, -2.0, 2.0)
        return self.velocity_control(X, v_des)

    def land(self, X: np.ndarray) -> np.ndarray:
        if self.hold_pos is None:
            self.capture_hold(X)
        e = self.hold_pos[:2] - X[[PX, PY]]
        v_des = np.array([*np.clip(e, -1.0, 1.0), -self.params["MPC_LAND_SPEED"]])
        return self.velocity_control(X, v_des)

    def idle(self) -> np.ndarray:
        return np.full(self.n, self.v.thrust_min_n)

    def off(self) -> np.ndarray:
        return np.full(self.n, self.v.thrust_min_n)
