"""Benchmark: one full Detector step (3 ESNs: screen, predict, RLS update) and the bare kernel.

    python benchmarks/esn.py [--json] [--n 20000]

Prints median and p99 in microseconds of ``Detector.step`` (the Python call the estimator loop
makes, adaptation on) and of the numba kernel alone (``esn_detect_step``).
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.core.anomaly import NORM, AnomalyConfig, Detector, esn_detect_step  # noqa: E402


def _signals(T: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(T) * 0.01
    Y = np.zeros((T, 9))
    Y[:, 0] = 0.1 * np.sin(2 * t / 3)
    Y[:, 1] = np.gradient(Y[:, 0], 0.01)
    Y[:, 2] = 0.05 * np.sin(t / 3)
    Y[:, 3] = np.gradient(Y[:, 2], 0.01)
    Y[:, 4] = 0.01 * np.sin(0.1 * t)
    Y[:, 5] = np.gradient(Y[:, 4], 0.01)
    Y[:, 6] = 5 * np.sin(t / 3)
    Y[:, 7] = 5 * np.sin(t / 3) * np.cos(t / 3)
    Y[:, 8] = 1 + 0.1 * t
    return Y + rng.normal(0, 1e-3, Y.shape)


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x) * 1e6
    return {"median_us": float(np.median(x)), "p99_us": float(np.percentile(x, 99)),
            "mean_us": float(np.mean(x)), "n": int(x.size)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--n", type=int, default=20000, help="timed steps")
    a = ap.parse_args(argv)

    cfg = AnomalyConfig(method="esn", adapt=True)
    Y = _signals(3000 + a.n + 1000)
    det = Detector(cfg).train(Y[:3000])
    r = np.full(9, 1e-4)
    for k in range(3000, 4000):  # warm up (JIT, caches)
        det.step(Y[k], r)
    clock = time.perf_counter
    ts = np.empty(a.n)
    for i in range(a.n):
        y = Y[4000 + i]
        t0 = clock()
        det.step(y, r)
        ts[i] = clock() - t0
    step = _stats(ts)

    p = det.predictor
    fl, m, d = np.zeros(9, bool), np.zeros(9), np.zeros(9)
    args = (NORM, p.gidx, p.Win, p.Wres, cfg.reservoir_bias, cfg.leak_rate, p.A, p.F, p.Wout, p.P, det.pred,
            det.spread, det.consec, det.counters, det._prm, det._iprm, fl, m, d)
    ts2 = np.empty(a.n)
    for i in range(a.n):
        y = Y[4000 + i]
        t0 = clock()
        esn_detect_step(y, *args)
        ts2[i] = clock() - t0
    kern = _stats(ts2)

    out = {"benchmark": "esn_detector_step", "networks": 3, "n_reservoir": cfg.n_reservoir,
           "n_features": cfg.n_features, "adapt": cfg.adapt,
           "detector_step": step, "kernel_step": kern, "target_median_us": 50.0,
           "meets_target": step["median_us"] <= 50.0,
           "python": platform.python_version(), "machine": platform.machine()}
    if a.json:
        print(json.dumps(out))
    else:
        print(f"Detector.step: median {step['median_us']:.1f} us, p99 {step['p99_us']:.1f} us")
        print(f"kernel only:   median {kern['median_us']:.1f} us, p99 {kern['p99_us']:.1f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
