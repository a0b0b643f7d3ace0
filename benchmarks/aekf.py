"""Per-step cost of the EKF and the AEKF (``python benchmarks/aekf.py --json``).

Drives each filter with a recorded hover-with-excitation sequence (plant noise on), times every
``step`` call with ``perf_counter_ns`` after a warm-up, and prints median and p99 in microseconds.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.config import FaultStep, PlantConfig, SensorNoise, load_vehicle  # noqa: E402
from companion.core.estimation import AEKF, load_estimator_config  # noqa: E402
from companion.core.model import Model  # noqa: E402
from sim_bridge.physics import FaultSchedule, Plant  # noqa: E402


def record(n: int, seed: int = 0):
    veh = load_vehicle()
    model = Model.from_config(veh)
    theta = np.array([0.10, 0.05, 0.20, 0.15, 0.10, 0.07])
    x0 = np.zeros(12)
    x0[10] = 1000.0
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


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--steps", type=int, default=5000)
    a = ap.parse_args(argv)
    model, x0, Y, U = record(a.steps + 200)
    cfg = load_estimator_config()
    out = {"benchmark": "estimator_step", "dt_s": model.dt,
           "ekf": time_filter(model, cfg, False, x0, Y, U),
           "aekf": time_filter(model, cfg, True, x0, Y, U),
           "target_median_us": 150.0}
    if a.json:
        print(json.dumps(out))
    else:
        for k in ("ekf", "aekf"):
            print(f"{k}: median {out[k]['median_us']} us, p99 {out[k]['p99_us']} us")


if __name__ == "__main__":
    main()
