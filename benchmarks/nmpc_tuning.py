"""The NMPC design measurements behind configs/controller.yaml and the README's deviation table.

    python benchmarks/nmpc_tuning.py --json

Flies the 25 s lemniscate in-process with the true state fed back (no estimator, so only the
controller is judged), for each variant: the paper's configuration, each of our deviations alone,
and a small weight grid; at no fault and at a known symmetric 0.4 fault from 5 s. Prints position
RMSE (eq. 14), whether the vehicle flipped, and solve-time median/p99.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from companion.base.config import load
from concurrent.futures import ProcessPoolExecutor

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

VARIANTS = {
    "paper (Np 100, Nc 1, constant ref, soft state constraint on X_1)": {"preset": "paper"},
    "paper + constraint over the horizon": {"preset": "paper", "state_constraint": "horizon"},
    "paper + reference preview": {"preset": "paper", "reference_preview": True},
    "default (preview + horizon constraint)": {"preset": "default"},
    "default, Np 40": {"preset": "default", "horizon_np": 40},
    "default, Nc 3": {"preset": "default", "horizon_nc": 3},
    "default, q 3": {"preset": "default", "q_tracking": [1, 3, 3, 3]},
    "default, q 30": {"preset": "default", "q_tracking": [1, 30, 30, 30]},
    "default, w_state_soft 10": {"preset": "default", "w_state_soft": 10.0},
    "default, r 1.0": {"preset": "default", "r_rate": 1.0},
    "default, no preconditioning": {"preset": "default", "precondition": False},
}


def run(args):
    name, kw, level = args
    from companion.base.config import ExcitationConfig, NMPCConfig, dump
    from companion.experiments.flight import fly
    from sim_bridge.physics import FaultSchedule

    kw = dict(kw)
    base = dump(load("controller", kw.pop("preset")))
    base.update(kw)
    base["excitation"] = dump(ExcitationConfig())  # truth runs: no estimator to excite
    res = fly(load("scenario", "lemniscate"), NMPCConfig(**base), faults=FaultSchedule.constant(level, 6, 5.0))
    s = res.summary
    return name, level, {"rmse_xyz_m": round(s["rmse_xyz_m"], 4), "crashed": s["crashed"],
                         "solve_ms_median": round(s["solve_ms"]["median"], 3),
                         "solve_ms_p99": round(s["solve_ms"]["p99"], 3)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    jobs = [(n, kw, lv) for n, kw in VARIANTS.items() for lv in (0.0, 0.4)]
    out: dict = {}
    with ProcessPoolExecutor(args.workers) as ex:
        for name, level, r in ex.map(run, jobs):
            out.setdefault(name, {})[f"fault_{level:.1f}"] = r
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
