"""Setpoint encoders: motor thrusts [N] -> MAVLink, never NaN and never out of range.

- ``motors``: SET_ACTUATOR_CONTROL_TARGET group 0, controls 0..n-1 in [0, 1] through the inverse of
  PX4's thrust model (THR_MDL_FAC: F = min + (max - min) ((1 - k) c + k c^2)). PX4 <= 1.13 with a
  pass-through mixer and the bundled simulator; stock PX4 >= 1.14 ignores message 139.
- ``rates``: SET_ATTITUDE_TARGET with FRD body rates from the NMPC's first predicted state X_1 and
  the normalised collective thrust (mean motor thrust through the same inverse curve); what stock
  PX4 >= 1.14 accepts in offboard mode.

``stamp_ms`` (``send``): the autopilot time [ms] of the state the setpoint answers, in the
message's own time field (``time_usec`` in us, ``time_boot_ms``), or 0 (none; PX4 reads neither).
A lockstep simulator steps its plant on a setpoint that answers its newest state and takes an
older answer as the held command without a step (docs/sim_bridge.md, clocks).
"""
from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.base.mavwire import FrameEncoder

from companion.core.frames import euler_to_body_rates
from companion.app.settings import ThrustCurve
from companion.core.model import PHI, PHID, PSID, THETA, THETAD

MAX_RATE_RADPS = 6.0
# type_mask: ignore the attitude quaternion, use body rates and thrust
ATT_IGNORE_ATTITUDE = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE


def thrust_to_control(f_n, curve: ThrustCurve) -> np.ndarray:
    """Inverse thrust curve: control c in [0, 1] giving thrust F [N] (clipped, NaN -> 0)."""
    f = np.asarray(f_n, float)
    if not np.isfinite(f).all():  # (nan_to_num costs more than the rest of the step's encoding)
        f = np.nan_to_num(f, nan=curve.min_n, posinf=curve.max_n, neginf=curve.min_n)
    r = np.clip((f - curve.min_n) / (curve.max_n - curve.min_n), 0.0, 1.0)
    k = curve.k
    if k < 1e-9:
        c = r
    else:
        c = (-(1.0 - k) + np.sqrt((1.0 - k) ** 2 + 4.0 * k * r)) / (2.0 * k)
    return np.clip(c, 0.0, 1.0)


def thrust_to_control_list(f_n, curve: ThrustCurve) -> list[float]:
    """:func:`thrust_to_control` of a few thrusts as a list, in plain floats: the same operations
    in the same order, so the same numbers (a test compares them), without numpy's per-call cost
    (on six motors most of the encoding's time was numpy dispatch)."""
    lo, hi, k = curve.min_n, curve.max_n, curve.k
    span = hi - lo
    quad = k >= 1e-9
    a, b, d = -(1.0 - k), (1.0 - k) ** 2, 2.0 * k
    k4 = 4.0 * k
    out = []
    for f in (f_n.tolist() if isinstance(f_n, np.ndarray) else [float(v) for v in f_n]):
        if f != f:
            f = lo
        elif f == math.inf:
            f = hi
        elif f == -math.inf:
            f = lo
        r = min(max((f - lo) / span, 0.0), 1.0)
        c = (a + math.sqrt(b + k4 * r)) / d if quad else r
        out.append(min(max(c, 0.0), 1.0))
    return out


def control_to_thrust(c, curve: ThrustCurve) -> np.ndarray:
    c = np.clip(np.asarray(c, float), 0.0, 1.0)
    return curve.min_n + (curve.max_n - curve.min_n) * ((1.0 - curve.k) * c + curve.k * c * c)


_ACTUATOR_TARGET = FrameEncoder("SET_ACTUATOR_CONTROL_TARGET")  # wire order: time_usec, controls[8], group, ids


class MotorOutput:
    kind = "motors"

    def __init__(self, link, target, curve: ThrustCurve, n_motors: int):
        self.link, self.target, self.curve, self.n = link, target, curve, n_motors

    def controls(self, u) -> list[float]:
        c = thrust_to_control_list(u, self.curve)
        return c[: self.n] + [0.0] * (8 - min(self.n, 8))

    def send(self, u, predicted=None, x_now=None, stamp_ms: int = 0) -> list[float]:
        c = self.controls(u)
        t_us = stamp_ms * 1000
        if not self.link.send_fields(_ACTUATOR_TARGET, t_us, *c, 0, self.target[0], self.target[1]):
            self.link.send(self.link.mav.set_actuator_control_target_encode(t_us, 0, self.target[0], self.target[1], c))
        return c

    def idle(self, control: float = 0.0) -> None:
        c = [float(min(max(control, 0.0), 1.0))] * self.n + [0.0] * (8 - self.n)
        self.link.send(self.link.mav.set_actuator_control_target_encode(0, 0, self.target[0], self.target[1], c))


class RatesOutput:
    kind = "rates"

    def __init__(self, link, target, curve: ThrustCurve, n_motors: int):
        self.link, self.target, self.curve, self.n = link, target, curve, n_motors

    lead = 1.0  # set from the config: 1 / (rate-loop gain x dt)

    def rates_thrust(self, u, predicted, x_now=None) -> tuple[float, float, float, float]:
        """FRD body rates and normalised thrust. The rate setpoint leads the NMPC's X_1 by the
        autopilot's rate loop: w_sp = w_0 + lead (w_1 - w_0), with lead = 1 / (K dt) for a
        proportional rate loop of gain K [1/s], so that the loop's torque over the period is the
        torque of the NMPC's own thrusts (lead 1: X_1's rates as they are)."""
        u = np.nan_to_num(np.asarray(u, float), nan=0.0)
        thrust = float(thrust_to_control(np.array([np.mean(u)]), self.curve)[0])
        p = q = r = 0.0
        if predicted is not None and np.all(np.isfinite(predicted)):
            X = predicted
            w1 = np.array(euler_to_body_rates(X[PHI], X[THETA], X[PHID], X[THETAD], X[PSID]))  # FLU
            if x_now is not None and np.all(np.isfinite(x_now)):
                w0 = np.array(euler_to_body_rates(x_now[PHI], x_now[THETA], x_now[PHID], x_now[THETAD],
                                                 x_now[PSID]))
                w1 = w0 + self.lead * (w1 - w0)
            p, q, r = w1[0], -w1[1], -w1[2]  # FRD
        rates = [min(max(v, -MAX_RATE_RADPS), MAX_RATE_RADPS) if math.isfinite(v) else 0.0 for v in (p, q, r)]
        return rates[0], rates[1], rates[2], thrust

    def send(self, u, predicted=None, x_now=None, stamp_ms: int = 0):
        p, q, r, thrust = self.rates_thrust(u, predicted, x_now)
        self.link.send(self.link.mav.set_attitude_target_encode(stamp_ms, self.target[0], self.target[1], ATT_IGNORE_ATTITUDE,
                                                                [1.0, 0.0, 0.0, 0.0], p, q, r, thrust))
        return [p, q, r, thrust]

    def idle(self, control: float = 0.0) -> None:
        self.link.send(self.link.mav.set_attitude_target_encode(0, self.target[0], self.target[1], ATT_IGNORE_ATTITUDE,
                                                                [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                                                float(min(max(control, 0.0), 1.0))))


def make_output(kind: str, link, target, curve: ThrustCurve, n_motors: int):
    return {"motors": MotorOutput, "rates": RatesOutput}[kind](link, target, curve, n_motors)


__all__ = ["thrust_to_control", "thrust_to_control_list", "control_to_thrust", "MotorOutput", "RatesOutput", "make_output"]
