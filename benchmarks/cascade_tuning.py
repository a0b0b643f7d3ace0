"""Loop-by-loop step responses of the PX4-style cascade, the measurements behind configs/cascade.yaml.

    python benchmarks/cascade_tuning.py [--config cascade_px4_defaults.yaml] [--json]

PX4's multicopter tuning goes from the inside out: rate loop, then attitude, velocity, position.
Each step here flies the plant (true state, no noise, hovering at 10 m) with the loops outside the
one under test replaced by the step: a body-rate step with the collective held at m g, an attitude
step, a velocity step (velocity PID, attitude and rate loops), a position step (the whole
cascade). Then the 25 s lemniscate with the true state. Prints rise time (10-90 %), overshoot,
time to stay within 5 % and the value at the end, per step.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from companion.base.config import PlantConfig, load  # noqa: E402
from companion.core.cascade import PX4Cascade  # noqa: E402
from companion.core.model import ATT_IDX, NX, PHI, POS_IDX, PZ, RATE_IDX, THETA, VEL_IDX, Model  # noqa: E402
from companion.experiments.flight import fly  # noqa: E402
from sim_bridge.physics import Plant  # noqa: E402

STEPS = [("rate", 0, 1.0, 1.0), ("rate", 1, 1.0, 1.0), ("rate", 2, 0.5, 3.0),
         ("attitude", 0, math.radians(10), 1.5), ("attitude", 1, math.radians(10), 1.5),
         ("attitude", 2, 0.5, 4.0), ("velocity", 0, 1.0, 5.0), ("velocity", 2, 0.5, 4.0),
         ("position", 0, 1.0, 10.0), ("position", 2, 1.0, 10.0)]
AXES = {"rate": ("roll rate", "pitch rate", "yaw rate"), "attitude": ("roll", "pitch", "yaw"),
        "velocity": ("vx", "vy", "vz"), "position": ("x", "y", "z")}


def metrics(t, y, target) -> dict:
    y = np.asarray(y) / target
    i10, i90 = int(np.argmax(y >= 0.1)), int(np.argmax(y >= 0.9))
    out = np.flatnonzero(np.abs(y - 1) > 0.05)
    settle = None if (out.size and out[-1] + 1 >= len(t)) else (float(t[out[-1] + 1]) if out.size else 0.0)
    return {"rise_ms": round(1e3 * float(t[i90] - t[i10])), "overshoot_pct": round(max(0.0, float(y.max()) - 1) * 100, 1),
            "settle_5pct_s": settle, "final_ratio": round(float(y[-1]), 3)}


def step(model, vehicle, cfg, kind, axis, amp, seconds) -> dict:
    x0 = np.zeros(NX)
    x0[PZ] = 10.0
    plant, c = Plant(vehicle, PlantConfig(), x0=x0), PX4Cascade(model, cfg)
    n = int(round(seconds / model.dt))
    t, ys = np.arange(1, n + 1) * model.dt, []
    for _ in range(n):
        x = plant.state
        sp = np.zeros(3)
        sp[axis] = amp
        hover = model.weight / (math.cos(x[PHI]) * math.cos(x[THETA]))
        if kind == "rate":
            out = c.rate_step(x, sp, hover)
        elif kind == "attitude":
            out = c.attitude_step(x, sp, hover)
        elif kind == "velocity":
            F = c._thrust_vector(x[VEL_IDX], sp, np.zeros(3))
            phi, theta, T = c.attitude_from_thrust(F, 0.0)
            out = c.attitude_step(x, np.array([phi, theta, 0.0]), T)
        else:
            out = c.update(x, np.array([0.0, 0.0, 10.0]) + sp, 0.0)
        plant.step(out.u, model.dt)
        s = plant.state
        ys.append({"rate": s[RATE_IDX], "attitude": s[ATT_IDX], "velocity": s[VEL_IDX],
                   "position": s[POS_IDX] - [0, 0, 10.0]}[kind][axis])
    return metrics(t, ys, amp)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="cascade.yaml")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    vehicle = load("vehicle")
    model, cfg = Model.from_config(vehicle), load("cascade", args.config)
    res = {"config": args.config, "steps": []}
    for kind, axis, amp, sec in STEPS:
        r = {"loop": kind, "axis": AXES[kind][axis], "step": amp, **step(model, vehicle, cfg, kind, axis, amp, sec)}
        res["steps"].append(r)
        if not args.json:
            print(f"{kind:8s} {r['axis']:10s} step {amp:.3g}: rise {r['rise_ms']} ms, overshoot {r['overshoot_pct']} %, "
                  f"within 5 % from {r['settle_5pct_s']} s, end {r['final_ratio']}")
    lem = fly(load("scenario", "lemniscate"), load("controller", "default"), estimator="truth",
              controller_kind="px4-cascade", cascade=cfg).summary
    res["lemniscate_truth"] = {"rmse_xyz_m": lem["rmse_xyz_m"], "max_tilt_deg": lem["max_tilt_deg"],
                               "crashed": lem["crashed"]}
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"lemniscate, true state: RMSE {lem['rmse_xyz_m']:.3f} m, max tilt {lem['max_tilt_deg']:.1f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
