"""In-process soak flight: one (or more) simulated hours of the pure pipeline, watched for leaks.

    python benchmarks/soak.py --json                    # 1 simulated hour, configs/scenarios/soak.yaml
    python benchmarks/soak.py --json --sim-hours 0.05   # a 3-minute smoke run

The loop is :func:`companion.experiments.flight.fly`'s, built from the same parts (``Plant``,
``FTCPipeline``, ``estimator_for``, ``detector_for``), but it records no per-step arrays (an hour
is 360,000 steps): it keeps running statistics per block (default 10 simulated minutes) instead:

- resident memory (``VmRSS`` of ``/proc/self/status``) at the end of every block; the baseline is
  taken after a warm-up (first 60 s: numba compilation, caches), growth = last - baseline;
- NMPC solve times (median, p99, max per block); drift = last block's median / first block's;
- the AEKF covariances ``est.P`` (12 x 12) and ``est.S`` (fault covariance), checked every
  ``--check-every`` steps: all finite, symmetric, and positive definite (a Cholesky factorisation
  succeeds; the smallest eigenvalue is reported);
- position RMSE per block, fallbacks, estimator health.

Pass/fail in the JSON: memory growth <= 20 MB, last-block median solve time <= 1.5 x the first
block's, covariances finite and positive definite at every check, no crash.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.base.config import load  # noqa: E402
from companion.core.model import PHI, PX, PY, PZ, THETA, Model  # noqa: E402
from companion.core.nmpc import NMPC  # noqa: E402
from companion.core.pipeline import FTCPipeline  # noqa: E402
from companion.core.trajectories import make_trajectory  # noqa: E402
from companion.assemble import detector_for, estimator_for  # noqa: E402
from companion.experiments.flight import FLIP_RAD, initial_state  # noqa: E402
from sim_bridge.physics import FaultSchedule, Plant  # noqa: E402
from companion.app.health import cov_health, rss_mb  # noqa: E402

MEM_LIMIT_MB = 20.0
DRIFT_LIMIT = 1.5


def soak(scenario: str = "soak", sim_hours: float = 1.0, block_s: float = 600.0, estimator: str = "aekf",
         anomaly: str = "none", check_every: int = 100, warmup_s: float = 60.0, progress=None) -> dict:
    scn = load("scenario", scenario)
    duration = sim_hours * 3600.0
    vehicle = load("vehicle", scn.vehicle)
    controller = load("controller", scn.controller)
    model = Model.from_config(vehicle)
    traj = make_trajectory(scn.reference)
    x0 = initial_state(scn, traj)
    faults = FaultSchedule(scn.actuator_faults, vehicle.n_motors)
    plant = Plant(vehicle, scn.plant, faults, seed=scn.seed, x0=x0, sensor_faults=scn.sensor_faults)
    est, est_cfg = estimator_for(estimator, model)
    pipe = FTCPipeline(model, NMPC(model, controller), traj, est, detector_for(anomaly),
                       r_nominal=np.array(est_cfg.r_diag))
    pipe.reset(x0)
    dt = model.dt
    n = int(round(duration / dt))
    per_block = max(1, int(round(block_s / dt)))
    warm_k = min(n, int(round(warmup_s / dt)))

    rss0 = rss_mb()
    rss_base = None
    rss_max = rss0
    blocks = []
    solve = np.empty(per_block)
    err2 = 0.0
    kb = 0  # index inside the block
    cov = {"checks": 0, "P_finite": True, "P_pd": True, "S_finite": True, "S_pd": True,
           "P_min_eig": math.inf, "S_min_eig": math.inf, "P_max_trace": 0.0, "S_max_trace": 0.0,
           "first_failure_t_s": None}
    crashed = False
    wall0 = time.perf_counter()
    t_block_wall = wall0
    k = 0
    for k in range(n):
        t = k * dt
        y = plant.measure()
        out = pipe.step(t, y, x_true=plant.state, theta_true=plant.theta, budget_ms=math.inf)
        solve[kb] = out.result.solve_ms
        r = traj.sample(t)
        s = plant.state
        err2 += (s[PX] - r[1]) ** 2 + (s[PY] - r[2]) ** 2 + (s[PZ] - r[3]) ** 2
        plant.step(out.u, dt)
        kb += 1
        if est is not None and (k % check_every == 0 or k == n - 1):
            cov["checks"] += 1
            for name, M in (("P", est.P), ("S", est.S)):
                fin, pd, lam = cov_health(M)
                cov[f"{name}_finite"] &= fin
                cov[f"{name}_pd"] &= pd
                if fin:
                    cov[f"{name}_min_eig"] = min(cov[f"{name}_min_eig"], lam)
                    cov[f"{name}_max_trace"] = max(cov[f"{name}_max_trace"], float(np.trace(M)))
                if not (fin and pd) and cov["first_failure_t_s"] is None:
                    cov["first_failure_t_s"] = t
        if k + 1 == warm_k:
            rss_base = rss_mb()
        s = plant.state
        if not np.all(np.isfinite(s)) or abs(s[PHI]) > FLIP_RAD or abs(s[THETA]) > FLIP_RAD:
            crashed = True
        if kb == per_block or k == n - 1 or crashed:
            sb = solve[:kb]
            now = time.perf_counter()
            rss = rss_mb()
            rss_max = max(rss_max, rss)
            blocks.append({
                "t_end_s": round((k + 1) * dt, 3),
                "steps": kb,
                "solve_ms_median": float(np.median(sb)),
                "solve_ms_p99": float(np.percentile(sb, 99)),
                "solve_ms_max": float(np.max(sb)),
                "rmse_xyz_m": float(math.sqrt(err2 / kb)),
                "rss_mb": round(rss, 2),
                "wall_s": round(now - t_block_wall, 2),
                "theta_hat": [round(float(v), 3) for v in out.theta_hat],
            })
            if progress:
                progress(blocks[-1])
            t_block_wall = now
            kb, err2 = 0, 0.0
        if crashed:
            break
    wall = time.perf_counter() - wall0
    rss_end = rss_mb()
    if rss_base is None:
        rss_base = rss0
    growth = rss_end - rss_base
    drift = blocks[-1]["solve_ms_median"] / blocks[0]["solve_ms_median"] if blocks else math.nan
    cov_ok = (est is None) or all(cov[k] for k in ("P_finite", "P_pd", "S_finite", "S_pd"))
    return {
        "scenario": scn.name, "estimator": estimator, "anomaly": anomaly,
        "sim_s": round((k + 1) * dt, 3), "steps": k + 1, "wall_s": round(wall, 1),
        "crashed": crashed, "fallbacks": pipe.n_fallback,
        "memory": {"rss_start_mb": round(rss0, 2), "rss_after_warmup_mb": round(rss_base, 2),
                   "rss_end_mb": round(rss_end, 2), "rss_max_mb": round(rss_max, 2),
                   "growth_mb": round(growth, 2), "limit_mb": MEM_LIMIT_MB, "ok": growth <= MEM_LIMIT_MB},
        "solve_time": {"first_block_median_ms": blocks[0]["solve_ms_median"] if blocks else None,
                       "last_block_median_ms": blocks[-1]["solve_ms_median"] if blocks else None,
                       "drift_ratio": round(drift, 3), "limit_ratio": DRIFT_LIMIT,
                       "ok": bool(drift <= DRIFT_LIMIT)},
        "covariance": {**cov, "ok": bool(cov_ok),
                       "estimator_healthy": bool(getattr(est, "healthy", True))},
        "blocks": blocks,
        "ok": bool(not crashed and growth <= MEM_LIMIT_MB and drift <= DRIFT_LIMIT and cov_ok),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sim-hours", type=float, default=1.0, help="simulated hours (default 1)")
    p.add_argument("--scenario", default="soak", help="scenario YAML (default configs/scenarios/soak.yaml)")
    p.add_argument("--block-min", type=float, default=10.0, help="statistics block [simulated minutes]")
    p.add_argument("--estimator", default="aekf", choices=["ekf", "aekf"])
    p.add_argument("--anomaly", default="none", choices=["none", "esn", "lpf"])
    p.add_argument("--check-every", type=int, default=100, help="covariance check period [steps]")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("-q", "--quiet", action="store_true", help="no per-block progress on stderr")
    a = p.parse_args(argv)
    if not 0 < a.sim_hours <= 10:
        p.error("--sim-hours must be in (0, 10]")
    prog = None if a.quiet else (lambda b: print(f"[soak] t={b['t_end_s']:.0f} s rss={b['rss_mb']} MB "
                                                  f"solve med={b['solve_ms_median']:.2f} ms "
                                                  f"rmse={b['rmse_xyz_m']:.3f} m wall={b['wall_s']} s",
                                                  file=sys.stderr, flush=True))
    res = soak(a.scenario, a.sim_hours, a.block_min * 60.0, a.estimator, a.anomaly, a.check_every,
               progress=prog)
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"soak {res['sim_s']:.0f} s: memory growth {res['memory']['growth_mb']} MB, solve drift "
              f"{res['solve_time']['drift_ratio']}, covariance ok {res['covariance']['ok']}, ok {res['ok']}")
    return 0 if res["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
