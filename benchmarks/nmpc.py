"""NMPC solve time along a lemniscate flight, and the same problems solved by CasADi + IPOPT.

    python benchmarks/nmpc.py --json [--preset default] [--casadi-problems 100]

Pinned to one core. Our figures are the closed-loop solves (warm-started as in flight, >= 500).
For the comparison, a subset of the recorded problems is re-solved from the same warm start by
both solvers, first each solver in its own loop (``speedup_vs_casadi``), then interleaved, one
of ours and then IPOPT on each problem (``speedup_vs_casadi_interleaved``: our solve then runs
with caches full of IPOPT's data, which costs it about 2x). Costs of both optima are evaluated
with our own cost function (the CasADi problem is an independent symbolic transcription of the
same cost, so an agreement also checks ours).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

# One core for both solvers: no BLAS/OpenMP worker threads (IPOPT's linear algebra would otherwise
# leave spinning workers on the pinned core). Set before numpy / casadi load their libraries.
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from companion.base.config import load  # noqa: E402
from companion.core.model import PHI, PHID, PSI, PSID, PX, PY, PZ, THETA, THETAD, VX, VY, VZ, Model  # noqa: E402
from companion.core.nmpc import NMPC  # noqa: E402
from companion.core.trajectories import make_trajectory  # noqa: E402
from companion.experiments.flight import initial_state  # noqa: E402
from sim_bridge.physics import FaultSchedule, Plant  # noqa: E402


def record_flight(model, cfg, vehicle, n_steps, fault=0.0):
    scn = load("scenario", "lemniscate")
    traj = make_trajectory(scn.reference)
    x0 = initial_state(scn, traj)
    plant = Plant(vehicle, scn.plant, FaultSchedule.constant(fault, 6, 5.0), x0=x0)
    mpc = NMPC(model, cfg)
    u = model.hover_thrust()
    probs, times = [], []
    for k in range(n_steps):
        t = k * model.dt
        ref = np.array(traj.horizon(t, model.dt, cfg.horizon_np, cfg.reference_preview))
        z0 = mpc._z.copy()
        probs.append((plant.state.copy(), u.copy(), plant.theta.copy(), ref, z0))
        r = mpc.solve(plant.state, u, plant.theta, ref)
        times.append(r.solve_ms)
        u = r.u
        plant.step(u, model.dt)
    return probs, np.array(times)


def casadi_solver(model, cfg):
    import casadi as ca

    n, N, dt = model.n_motors, cfg.horizon_np, model.dt
    m, g, jxx, jyy, jzz = (float(v) for v in model.params[:5])
    kv = float(model.params[5]) if len(model.params) > 5 else 0.0  # linear drag [N per m/s]
    A = ca.DM(model.A)
    u = ca.SX.sym("u", n)
    x0 = ca.SX.sym("x0", 12)
    up = ca.SX.sym("up", n)
    omt = ca.SX.sym("omt", n)
    ref = ca.SX.sym("ref", N, 4)
    q = [float(v) for v in cfg.q_tracking]
    rho = cfg.rho
    sb = [np.radians(cfg.roll_max_deg), np.radians(cfg.pitch_max_deg), cfg.vx_max_mps, cfg.vy_max_mps,
          cfg.vz_max_mps]
    du_step = cfg.du_max_n_per_s * dt

    def sp(z):
        return (ca.fmax(z, 0) + ca.log1p(ca.exp(-ca.fabs(z)))) / rho

    w = ca.mtimes(A, omt * u)
    T = w[0]
    x = x0
    J = 0
    for i in range(N):
        phi, phid, th, thd, psi, psid = x[PHI], x[PHID], x[THETA], x[THETAD], x[PSI], x[PSID]
        f = ca.vertcat(
            phid, thd * psid * (jyy - jzz) / jxx + w[1] / jxx,
            thd, phid * psid * (jzz - jxx) / jyy + w[2] / jyy,
            psid, phid * thd * (jxx - jyy) / jzz + w[3] / jzz,
            x[VX], (ca.cos(phi) * ca.sin(th) * ca.cos(psi) + ca.sin(phi) * ca.sin(psi)) * T / m - kv * x[VX] / m,
            x[VY], (ca.cos(phi) * ca.sin(th) * ca.sin(psi) - ca.sin(phi) * ca.cos(psi)) * T / m - kv * x[VY] / m,
            x[VZ], ca.cos(phi) * ca.cos(th) * T / m - g - kv * x[VZ] / m)
        x = x + dt * f
        e = ca.vertcat(x[PSI], x[PX], x[PY], x[PZ]) - ref[i, :].T
        J += 0.5 * (q[0] * e[0] ** 2 + q[1] * e[1] ** 2 + q[2] * e[2] ** 2 + q[3] * e[3] ** 2)
        if cfg.state_constraint == "horizon" or i == 0:
            c = ca.vertcat(*[ca.fabs(x[k]) / sb[j] - 1 for j, k in enumerate((0, 2, 7, 9, 11))])
            J += cfg.w_state_soft * ca.mmax(sp(rho * c))
    du = u - up
    J += 0.5 * cfg.r_rate * ca.sumsqr(du)
    if cfg.w_allocation > 0:
        # the allocation term: w/2 |u - u_min-norm(Ae u)|^2 with the fault-aware Ae = A diag(omt)
        Ae = A * ca.repmat(omt.T, 4, 1)
        u_mn = ca.mtimes(Ae.T, ca.solve(ca.mtimes(Ae, Ae.T), ca.mtimes(Ae, u)))
        J += 0.5 * cfg.w_allocation * ca.sumsqr(u - u_mn)
    J += cfg.w_rate_soft * ca.mmax(sp(rho * (ca.fabs(du) / du_step - 1)))
    p = ca.vertcat(x0, up, omt, ca.reshape(ref, N * 4, 1))
    nlp = {"x": u, "p": p, "f": J}
    opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes"}
    return ca.nlpsol("S", "ipopt", nlp, opts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--steps", type=int, default=2500, help="closed-loop solves to time (>= 500)")
    ap.add_argument("--casadi-problems", type=int, default=100)
    args = ap.parse_args(argv)
    try:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    except (AttributeError, OSError):
        pass
    vehicle = load("vehicle")
    model = Model.from_config(vehicle)
    cfg = load("controller", args.preset)
    record_flight(model, cfg, vehicle, 20)  # JIT warm-up
    w0 = time.perf_counter()
    probs, times = record_flight(model, cfg, vehicle, args.steps)
    wall = time.perf_counter() - w0
    out = {"preset": cfg.preset, "horizon_np": cfg.horizon_np, "horizon_nc": cfg.horizon_nc,
           "solves": int(times.size), "solve_ms": {"median": float(np.median(times)),
                                                   "p99": float(np.percentile(times, 99)),
                                                   "max": float(times.max())},
           "flight_25s_wall_s": wall if args.steps == 2500 else None}
    try:
        solver = casadi_solver(model, cfg)
    except ImportError:
        out["casadi"] = "not installed (pip install casadi)"
    else:
        idx = np.linspace(0, len(probs) - 1, args.casadi_problems).astype(int)
        mpc = NMPC(model, cfg)

        def ours(i):
            x0, up, th, ref, z0 = probs[i]
            mpc._z = z0.copy()
            return mpc.solve(x0, up, th, ref)

        def theirs(i):
            x0, up, th, ref, z0 = probs[i]
            p = np.concatenate([x0, up, 1 - th, ref.reshape(-1, order="F")])
            t0 = time.perf_counter()
            sol = solver(x0=z0[:6], p=p, lbx=model.u_min, ubx=model.u_max)
            return (time.perf_counter() - t0) * 1e3, sol

        # Separate loops (each solver in its own steady state, the usual protocol): warm up, then
        # time every problem `rounds` times and take the median per problem.
        rounds = 3
        for i in idx[:10]:
            ours(i)
            theirs(i)
        ours_ms = np.median([[ours(i).solve_ms for i in idx] for _ in range(rounds)], axis=0)
        cas_ms = np.median([[theirs(i)[0] for i in idx] for _ in range(rounds)], axis=0)
        # Interleaved (one of ours, then IPOPT on the same problem): each of our solves then starts
        # with caches and branch predictors full of IPOPT's working set.
        ours_il, cas_il, rel = [], [], []
        for i in idx:
            x0, up, th, ref, z0 = probs[i]
            r = ours(i)
            ours_il.append(r.solve_ms)
            ms, sol = theirs(i)
            cas_il.append(ms)
            zc = np.array(sol["x"]).ravel()
            j_ours = mpc.cost(r.zeta, x0, up, th, ref)
            j_cas = mpc.cost(np.tile(zc, cfg.horizon_nc), x0, up, th, ref)
            j_cas_sym = float(sol["f"])
            rel.append((j_ours - j_cas) / max(abs(j_cas), 1e-12))
            if abs(j_cas_sym - j_cas) > 1e-6 * max(1.0, abs(j_cas)):
                out.setdefault("transcription_mismatch", []).append([int(i), j_cas_sym, j_cas])
        rel = np.array(rel)
        out.update({"casadi_problems": int(len(idx)), "nlopt_api": mpc.nlopt_api,
                    "protocol": f"same problems, each solver in its own loop, median of {rounds} rounds per "
                                "problem; *_interleaved: one of ours then IPOPT on each problem",
                    "ours_ms_median_same_problems": float(np.median(ours_ms)),
                    "casadi_ms_median": float(np.median(cas_ms)),
                    "speedup_vs_casadi": float(np.median(cas_ms) / np.median(ours_ms)),
                    "ours_ms_median_interleaved": float(np.median(ours_il)),
                    "casadi_ms_median_interleaved": float(np.median(cas_il)),
                    "speedup_vs_casadi_interleaved": float(np.median(cas_il) / np.median(ours_il)),
                    "rel_cost_diff_median": float(np.median(rel)),
                    "rel_cost_diff_max": float(rel.max()),
                    "fraction_ours_cost_leq_casadi_plus_1e-6": float(np.mean(rel <= 1e-6))})
    if args.json:
        print(json.dumps(out))
    else:
        print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
