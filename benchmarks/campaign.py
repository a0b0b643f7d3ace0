"""Campaign throughput: flights per minute through the real runner (all local cores).

    python benchmarks/campaign.py --json [--levels 10] [--workers N]

Flies a reduced Fig. 3 sweep (``--levels`` fault levels x EKF/AEKF x 1 trial, 25 s flights) and
extrapolates the full sweep of 71 levels x 5 trials x 2 estimators (target: <= 30 min).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from companion.experiments.campaigns import fault_sweep  # noqa: E402
from companion.experiments.execution import default_workers  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--levels", type=int, default=10)
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args(argv)
    levels = [round(v, 2) for v in np.linspace(0.0, 0.66, args.levels)]
    with tempfile.TemporaryDirectory() as d:
        s = fault_sweep(d, levels=levels, trials=1, workers=args.workers, progress=False)
    full = 71 * 5 * 2
    out = {"flights": s["flights"], "wall_s": round(s["wall_s"], 2),
           "flights_per_minute": round(s["flights_per_minute"], 2),
           "workers": args.workers or default_workers(),
           "full_sweep_flights": full, "full_sweep_minutes_extrapolated": round(full / s["flights_per_minute"], 1),
           "target_minutes": 30}
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
