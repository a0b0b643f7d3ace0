"""Per-step cost of the EKF and the AEKF (``python benchmarks/aekf.py --json``).

Drives each filter with a recorded hover-with-excitation sequence (plant noise on), times every
``step`` call with ``perf_counter_ns`` after a warm-up, and prints median and p99 in microseconds.

``--convergence`` also measures the open-loop convergence time of theta after a step fault (the
estimator is not in the loop: a PD hold on the plant's true state keeps the vehicle up) for several
excitation amplitudes and kinds (per-motor sinusoids; sinusoids in the null space of the allocation
matrix, which move no force or torque), and the hover-only identifiability failure.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.base.config import FaultStep, PlantConfig, SensorNoise, load  # noqa: E402
from companion.core.estimation import AEKF  # noqa: E402
from companion.core.model import NX, PHI, PHID, PSI, PSID, PZ, THETA, THETAD, VZ, Model  # noqa: E402
from sim_bridge.physics import FaultSchedule, Plant  # noqa: E402


def record(n: int, seed: int = 0):
    veh = load("vehicle")
    model = Model.from_config(veh)
    theta = np.array([0.10, 0.05, 0.20, 0.15, 0.10, 0.07])
    x0 = np.zeros(NX)
    x0[PZ] = 1000.0
    pc = PlantConfig(sensor_noise=SensorNoise(angle_rad=0.002, rate_radps=0.005, position_m=0.01))
    plant = Plant(veh, pc, FaultSchedule([FaultStep(t_s=1.0, theta=list(theta))], 6), seed=seed, x0=x0)
    rng = np.random.default_rng(seed)
    Y = np.empty((n, 9))
    U = np.empty((n, 6))
    for k in range(n):
        u = model.hover_thrust(plant.theta) + 0.05 * rng.standard_normal(6)
        plant.step(u, model.dt)
        Y[k], U[k] = plant.measure(), u
    return model, x0, Y, U


def time_filter(model, cfg, adaptive, x0, Y, U, warmup=200):
    est = AEKF(model, cfg, adaptive=adaptive)
    est.reset(x0)
    for k in range(warmup):
        est.step(Y[k], U[k])
    ts = np.empty(len(Y) - warmup)
    for i, k in enumerate(range(warmup, len(Y))):
        t0 = time.perf_counter_ns()
        est.step(Y[k], U[k])
        ts[i] = time.perf_counter_ns() - t0
    ts /= 1e3
    return {"median_us": round(float(np.median(ts)), 2), "p99_us": round(float(np.percentile(ts, 99)), 2),
            "mean_us": round(float(ts.mean()), 2), "steps": int(len(ts)), "healthy": est.healthy}


def _hold(model, x, theta_true, z_ref, A_pinv):
    m, g = model.params[0], model.params[1]
    J = model.params[2:5]
    T = m * (g + 4 * (z_ref - x[PZ]) - 3 * x[VZ]) / max(np.cos(x[PHI]) * np.cos(x[THETA]), 0.5)
    tau = [J[0] * (-36 * x[PHI] - 12 * x[PHID]), J[1] * (-36 * x[THETA] - 12 * x[THETAD]),
           J[2] * (-16 * x[PSI] - 8 * x[PSID])]
    return (A_pinv @ np.r_[T, tau]) / (1.0 - theta_true)


def convergence(amp: float, kind: str, seed: int, t_fault=2.0, t_end=12.0, tol=0.02, **cfg_over):
    """Time from a step fault (healthy -> TH1) until max |theta_hat - theta| <= tol for good."""
    veh = load("vehicle")
    model = Model.from_config(veh)
    th1 = [0.10, 0.05, 0.20, 0.15, 0.10, 0.07]
    sched = FaultSchedule([FaultStep(t_s=t_fault, theta=th1)], 6)
    pc = PlantConfig(sensor_noise=SensorNoise(angle_rad=0.002, rate_radps=0.005, position_m=0.01))
    x0 = np.zeros(NX)
    x0[PZ] = 10.0
    plant = Plant(veh, pc, sched, seed=seed, x0=x0)
    est = AEKF(model, load("estimator", **cfg_over))
    est.reset(x0)
    A_pinv = np.linalg.pinv(model.A)
    N = np.linalg.svd(model.A)[2][4:].T  # 6 x 2 null-space basis of the allocation
    rng = np.random.default_rng(seed)
    freq = np.array([1.3, 1.7, 2.3, 2.9, 3.1, 3.7])
    ph = rng.uniform(0, 2 * np.pi, 6)
    n = int(round(t_end / model.dt))
    err = np.empty(n)
    for k in range(n):
        t = k * model.dt
        s = np.sin(2 * np.pi * freq * t + ph)
        exc = amp * s if kind == "motor" else amp * np.sqrt(3.0) * (N @ s[:2])
        u = np.clip(_hold(model, plant.state, sched(t), 10.0, A_pinv) + exc, 0.0, 8.0)
        plant.step(u, model.dt)
        _, th = est.step(plant.measure(), u)
        err[k] = np.abs(th - sched(plant.t)).max()
    k0 = int(round(t_fault / model.dt))
    bad = np.nonzero(err[k0:] > tol)[0]
    conv = None if len(bad) and bad[-1] == n - k0 - 1 else (0.0 if not len(bad) else (bad[-1] + 1) * model.dt)
    theta_end = est.theta_internal.copy()
    u_h = model.hover_thrust(np.array(th1))
    wrench_err = model.A @ ((theta_end - np.array(th1)) * u_h)
    return {"conv_s": None if conv is None else round(float(conv), 2),
            "final_err": round(float(err[-100:].max()), 4),
            "wrench_err_hover": [round(float(v), 4) for v in wrench_err]}


def convergence_table(seeds=(1, 2, 3)):
    rows = []
    for kind, amp in [("motor", 0.0), ("motor", 0.05), ("motor", 0.1), ("motor", 0.3), ("motor", 0.5),
                      ("nullspace", 0.1), ("nullspace", 0.3), ("nullspace", 0.5)]:
        runs = [convergence(amp, kind, s) for s in seeds]
        cs = [r["conv_s"] for r in runs]
        rows.append({"excitation": kind, "amp_n": amp, "conv_s": cs,
                     "final_err_max": max(r["final_err"] for r in runs),
                     "wrench_err_hover": runs[0]["wrench_err_hover"]})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--convergence", action="store_true",
                    help="also measure open-loop theta convergence after a step fault")
    a = ap.parse_args(argv)
    model, x0, Y, U = record(a.steps + 200)
    cfg = load("estimator")
    out = {"benchmark": "estimator_step", "dt_s": model.dt,
           "ekf": time_filter(model, cfg, False, x0, Y, U),
           "aekf": time_filter(model, cfg, True, x0, Y, U),
           "target_median_us": 150.0}
    if a.convergence:
        out["convergence"] = convergence_table()
    if a.json:
        print(json.dumps(out))
    else:
        for k in ("ekf", "aekf"):
            print(f"{k}: median {out[k]['median_us']} us, p99 {out[k]['p99_us']} us")
        for r in out.get("convergence", []):
            print(r)


if __name__ == "__main__":
    main()
