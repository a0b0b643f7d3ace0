"""The AEKF open loop on a real log: the log's attitude, rates and position as measurements, the
log's motor outputs converted to thrust as the input; does it report a fault on a healthy vehicle?

Thrust curve (stated): PX4's PWM output ``pwm`` of motor i maps to a normalised command
``c = (pwm - PWM_MIN) / (PWM_MAX - PWM_MIN)`` clipped to [0, 1] (an output at or below PWM_MIN,
e.g. PWM_DISARMED, gives no thrust), and to thrust ``F = T_max ((1 - f) c + f c^2)`` with
``f = THR_MDL_FAC`` (0, linear, when the log does not carry it; PX4's thrust model parameter).
``T_max = m g / (n MPC_THR_HOVER)``: at PX4's hover throttle the n motors carry the weight. PWM_MIN,
PWM_MAX, MPC_THR_HOVER and THR_MDL_FAC come from the log's initial parameters when present (else
the vehicle YAML's ``thrust_max_n`` and PWM 1000..2000, said in the summary); the mass, geometry
and inertia are the vehicle YAML's (``configs/vehicles/auav_x21_quad.yaml``, every number there
marked as assumed).

The filter runs on the 100 Hz grid: each slot's measurement row is the log's (NaN where no sample
fell into it, the filter predicts), the input over a slot is the latest motor-output sample at or
before it (the autopilot holds its output between updates). Reported: the largest theta estimate
per motor after ``settle_s``, the filter's health, and the checks that decide whether the run
says anything: were the motors spinning, was the vehicle airborne.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.base.config import load
from companion.core.estimation import AEKF
from companion.core.model import MEAS_IDX, NX, NY, PZ, VZ, Y_POS, Model
from companion.experiments.figures import pyplot
from companion.sources.ulog import FlightLog, ULogError, zero_order_hold

DEFAULT_VEHICLE = "vehicles/auav_x21_quad.yaml"
SETTLE_S = 5.0
YZ = int(Y_POS[2])  # the measured altitude's row of y
FAULT_REPORT = 0.1  # a theta estimate above this on a healthy vehicle is a false fault report


def thrust_curve(params: dict, mass_kg: float, gravity: float, n: int, fallback_t_max: float) -> dict:
    """The stated curve's numbers and where each came from (log parameter or assumption)."""
    src = {}

    def get(name, default):
        if name in params:
            src[name] = "log"
            return float(params[name])
        src[name] = f"not in the log: {default}"
        return float(default)

    pwm_min, pwm_max = get("PWM_MIN", 1000.0), get("PWM_MAX", 2000.0)
    fac = get("THR_MDL_FAC", 0.0)
    if "MPC_THR_HOVER" in params and float(params["MPC_THR_HOVER"]) > 0:
        hover = float(params["MPC_THR_HOVER"])
        t_max = mass_kg * gravity / (n * hover)
        src["MPC_THR_HOVER"] = "log"
    else:
        hover, t_max = float("nan"), fallback_t_max
        src["MPC_THR_HOVER"] = "not in the log: T_max from the vehicle YAML"
    if pwm_max <= pwm_min:
        raise ULogError(f"PWM_MAX ({pwm_max}) must be above PWM_MIN ({pwm_min})")
    return {"pwm_min": pwm_min, "pwm_max": pwm_max, "thr_mdl_fac": fac, "hover_throttle": hover,
            "t_max_n": t_max, "sources": src}


def pwm_to_thrust(pwm: np.ndarray, curve: dict) -> np.ndarray:
    c = np.clip((np.asarray(pwm, float) - curve["pwm_min"]) / (curve["pwm_max"] - curve["pwm_min"]), 0.0, 1.0)
    f = curve["thr_mdl_fac"]
    return curve["t_max_n"] * ((1.0 - f) * c + f * c * c)


def run(log: FlightLog, vehicle: str | None = None, settle_s: float = SETTLE_S) -> dict:
    """The open-loop run. Returns ``{"summary": {...}, arrays...}`` (arrays prefixed ``est_``)."""
    if log.motors is None:
        raise ULogError(f"{log.path}: the estimator needs the motor outputs (actuator_outputs); load with motors=True")
    veh = load("vehicle", vehicle or DEFAULT_VEHICLE)
    n = veh.n_motors
    if log.motors.values.shape[1] < n:
        raise ULogError(f"{log.path}: actuator_outputs has {log.motors.values.shape[1]} outputs, "
                        f"the vehicle {veh.name} has {n} motors")
    model = Model.from_config(veh)
    if abs(model.dt - log.dt) > 1e-12:
        raise ULogError(f"vehicle dt {model.dt} s differs from the log grid {log.dt} s")
    curve = thrust_curve(log.params, veh.mass_kg, veh.gravity_mps2, n, veh.thrust_max_n)
    pwm = log.motors.values[:, :n]
    thrust = pwm_to_thrust(pwm, curve)
    idx = np.searchsorted(log.motors.t_s, log.t, side="right") - 1
    u = np.where(idx[:, None] >= 0, thrust[np.clip(idx, 0, None)], 0.0)
    est = AEKF(model, load("estimator", kind="aekf"))
    y = log.y
    first = [np.flatnonzero(np.isfinite(y[:, c]))[0] for c in range(NY)]
    x0 = np.zeros(NX)
    x0[MEAS_IDX] = [y[f, c] for c, f in enumerate(first)]
    est.reset(x0)
    T = y.shape[0]
    xs, ths = np.empty((T, NX)), np.empty((T, n))
    healthy_until = None
    for k in range(T):
        x, th = est.step(y[k], u[k - 1] if k else u[0])
        xs[k], ths[k] = x, est.theta_internal
        if healthy_until is None and not est.healthy:
            healthy_until = float(log.t[k])
    after = log.t >= settle_s
    pwm_lo = curve["pwm_min"]
    spinning = float(np.mean(np.any(pwm > pwm_lo, axis=1)))
    z = y[np.isfinite(y[:, YZ]), YZ]
    z_err = xs[:, PZ] - zero_order_hold(np.nan_to_num(y[:, [YZ]]), np.isfinite(y[:, [YZ]]))[:, 0]
    summary = {
        "vehicle": veh.name, "vehicle_yaml": str(vehicle or DEFAULT_VEHICLE), "thrust_curve": curve,
        "settle_s": settle_s,
        "theta_max_after_settle": ths[after].max(axis=0).tolist() if after.any() else None,
        "theta_clipped_max_after_settle": np.clip(ths[after], 0, 1).max(axis=0).tolist() if after.any() else None,
        "theta_final": ths[-1].tolist(),
        "healthy": bool(est.healthy), "diverged_at_s": healthy_until,
        "pwm_range": [float(pwm.min()), float(pwm.max())],
        "share_of_samples_with_a_motor_above_pwm_min": spinning,
        "thrust_max_n_seen": float(thrust.max()),
        "z_measured_range_m": [float(z.min()), float(z.max())] if z.size else None,
        "z_estimate_minus_measured_max_abs_m": float(np.nanmax(np.abs(z_err))),
        "z_estimate_minus_measured_median_m": float(np.nanmedian(z_err)),
        "zd_estimate_median_mps": float(np.median(xs[:, VZ])),
    }
    fault = summary["theta_clipped_max_after_settle"]
    reports = fault is not None and max(fault) > FAULT_REPORT
    if spinning == 0.0:
        finding = (f"cannot be judged: every motor output stays at or below PWM_MIN {pwm_lo:.0f} us "
                   f"(range {pwm.min():.0f}-{pwm.max():.0f} us) for the whole log, so the stated curve gives 0 N on "
                   "every motor: the vehicle never flew (a fault, a loss of a share of thrust, is unobservable "
                   "at zero thrust, and the model's free flight does not describe a vehicle resting on the ground)")
    elif reports:
        finding = f"reports a fault on a vehicle flown as healthy: theta up to {max(fault):.2f} after {settle_s:.0f} s"
    else:
        finding = f"no fault reported: theta at most {max(fault):.3f} after {settle_s:.0f} s"
    summary["finding"] = finding
    return {"summary": summary, "est_t": log.t, "est_theta": ths, "est_x": xs, "est_u": u}


def plot(d: str | Path) -> Path:
    """The open loop's fault estimates, thrusts and altitude (drawn into an ``esn-real`` result)."""
    plt = pyplot()
    d = Path(d)
    with np.load(d / "arrays.npz") as z:
        t, th, u, x, y = z["est_t"], z["est_theta"], z["est_u"], z["est_x"], z["y"]
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True, constrained_layout=True)
    for i in range(th.shape[1]):
        axes[0].plot(t, th[:, i], lw=0.8, label=f"motor {i + 1}")
        axes[1].plot(t, u[:, i], lw=0.8)
    axes[0].set_ylabel("theta estimate (internal)")
    axes[0].legend(ncol=4, fontsize=7)
    axes[1].set_ylabel("thrust from the log [N]")
    k = np.isfinite(y[:, YZ])
    axes[2].plot(t[k], y[k, YZ], ".", ms=2, label="z measured")
    axes[2].plot(t, x[:, PZ], lw=0.8, label="z estimate")
    axes[2].set_ylabel("z [m]")
    axes[2].legend(fontsize=7)
    axes[-1].set_xlabel("time [s]")
    png = d / "aekf_real.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png
