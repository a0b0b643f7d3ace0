"""Long-flight health of the companion process, in bounded memory (for hour-long soaks).

- :class:`RunningStats`: count, mean, max and quantiles (median, p99) of a stream of timings in a
  fixed log-spaced histogram (1.5 % relative resolution from 1 us to 100 s), so an hour of
  100 Hz steps costs the same memory as a second;
- :func:`rss_mb`: resident memory of this process (``VmRSS`` in ``/proc/self/status``);
- :func:`cov_health`: finite / symmetric / positive definite (Cholesky) and the smallest
  eigenvalue of a covariance;
- :class:`HealthMonitor`: every ``check_every`` control steps the estimator's covariances (the
  AEKF's ``P`` 12 x 12 and ``S``, the EKF's ``P``) are checked; every ``block_s`` of flight time a
  ``health`` record (RSS, solve-time median/p99/max of the block, covariance status, ticks) goes
  to ``events.jsonl``; the aggregate goes to ``summary.json: health``.
"""
from __future__ import annotations

import math

import numpy as np


def rss_mb(pid: int | str = "self") -> float:
    """Resident set size in MB (Linux /proc); NaN where there is no /proc."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return math.nan


def cov_health(M) -> tuple[bool, bool, float]:
    """(finite, symmetric positive definite, smallest eigenvalue) of a covariance matrix."""
    M = np.asarray(M, float)
    if M.size == 0:
        return True, True, math.nan
    if not np.all(np.isfinite(M)):
        return False, False, math.nan
    sym = 0.5 * (M + M.T)
    try:
        np.linalg.cholesky(sym)
        pd = True
    except np.linalg.LinAlgError:
        pd = False
    asym = float(np.max(np.abs(M - M.T)))
    scale = max(1e-300, float(np.max(np.abs(M))))
    return True, pd and asym <= 1e-6 * scale, float(np.linalg.eigvalsh(sym)[0])


class RunningStats:
    """Streaming statistics of non-negative values in O(1) memory (NaN/inf ignored)."""

    LO, HI, BINS = 1e-3, 1e5, 1300  # [ms]: 1 us .. 100 s, ratio 10^(8/1300) = 1.4 % per bin

    def __init__(self):
        self.n = 0
        self.total = 0.0
        self.max = -math.inf
        self.min = math.inf
        self.hist = np.zeros(self.BINS + 2, np.int64)  # [under, bins..., over]
        self._scale = self.BINS / math.log(self.HI / self.LO)

    def add(self, v: float) -> None:
        if not math.isfinite(v):
            return
        self.n += 1
        self.total += v
        if v > self.max:
            self.max = v
        if v < self.min:
            self.min = v
        if v < self.LO:
            i = 0
        elif v >= self.HI:
            i = self.BINS + 1
        else:
            i = 1 + min(self.BINS - 1, int(math.log(v / self.LO) * self._scale))
        self.hist[i] += 1

    def quantile(self, q: float) -> float:
        if self.n == 0:
            return math.nan
        k = q * (self.n - 1)
        c = np.cumsum(self.hist)
        i = int(np.searchsorted(c, k + 1e-9, side="left"))
        i = min(i, len(c) - 1)
        if i == 0:
            return min(self.LO, self.max)
        if i == self.BINS + 1:
            return self.max
        mid = self.LO * math.exp((i - 0.5) / self._scale)  # geometric bin centre
        return float(min(max(mid, self.min), self.max))

    def summary(self) -> dict:
        if self.n == 0:
            return {"median": math.nan, "p99": math.nan, "max": math.nan, "mean": math.nan, "n": 0}
        return {"median": self.quantile(0.5), "p99": self.quantile(0.99), "max": float(self.max),
                "mean": self.total / self.n, "n": self.n}


class HealthMonitor:
    """Covariance checks every ``check_every`` steps, a health record every ``block_s``."""

    def __init__(self, est, block_s: float = 60.0, check_every: int = 100, warmup_s: float = 60.0):
        self.est = est
        self.block_s, self.check_every, self.warmup_s = float(block_s), int(check_every), float(warmup_s)
        self.block = RunningStats()
        self.steps = 0
        self.next_t = self.block_s
        self.rss_start = rss_mb()
        self.rss_warm = None
        self.rss_max = self.rss_start
        self.blocks = 0
        self.first_block_median = None
        self.last_block_median = None
        self.cov = {"checks": 0, "finite": True, "pd": True, "first_failure_t_s": None}
        self.min_eig: dict[str, float] = {}
        self.max_trace: dict[str, float] = {}

    def _matrices(self):
        out = []
        for name in ("P", "S"):
            try:
                M = getattr(self.est, name, None)
            except Exception:  # noqa: BLE001 - an estimator without it
                M = None
            if M is not None:
                out.append((name, M))
        return out

    def check_cov(self, t: float) -> tuple[bool, dict]:
        """Check now; returns (ok, {name: min eigenvalue})."""
        ok, eig = True, {}
        self.cov["checks"] += 1
        for name, M in self._matrices():
            fin, pd, lam = cov_health(M)
            self.cov["finite"] &= fin
            self.cov["pd"] &= pd
            if fin:
                self.min_eig[name] = min(self.min_eig.get(name, math.inf), lam)
                self.max_trace[name] = max(self.max_trace.get(name, 0.0), float(np.trace(M)))
            eig[name] = lam
            if not (fin and pd):
                ok = False
                if self.cov["first_failure_t_s"] is None:
                    self.cov["first_failure_t_s"] = round(float(t), 3)
        return ok, eig

    def step(self, t: float, solve_ms: float) -> dict | None:
        """Call once per control step with flight time ``t``; returns a health record when a block ends."""
        self.steps += 1
        self.block.add(solve_ms)
        if self.est is not None and self.steps % self.check_every == 0:
            self.check_cov(t)
        if self.rss_warm is None and t >= self.warmup_s:
            self.rss_warm = rss_mb()
        if t < self.next_t:
            return None
        return self.end_block(t)

    def end_block(self, t: float) -> dict:
        self.next_t = (math.floor(t / self.block_s) + 1) * self.block_s
        rss = rss_mb()
        self.rss_max = max(self.rss_max, rss) if math.isfinite(rss) else self.rss_max
        ok, eig = self.check_cov(t) if self.est is not None else (True, {})
        s = self.block.summary()
        self.blocks += 1
        if s["n"]:
            if self.first_block_median is None:
                self.first_block_median = s["median"]
            self.last_block_median = s["median"]
        rec = {"t_s": round(float(t), 2), "rss_mb": round(rss, 2), "steps": s["n"],
               "solve_ms_median": round(s["median"], 3), "solve_ms_p99": round(s["p99"], 3),
               "solve_ms_max": round(s["max"], 3), "cov_ok": ok,
               "cov_min_eig": {k: float(f"{v:.4g}") for k, v in eig.items()}}
        self.block = RunningStats()
        return rec

    def summary(self) -> dict:
        rss_end = rss_mb()
        base = self.rss_warm if self.rss_warm is not None else self.rss_start
        drift = (self.last_block_median / self.first_block_median
                 if self.first_block_median and self.last_block_median is not None else math.nan)
        return {"rss_start_mb": round(self.rss_start, 2), "rss_after_warmup_mb": round(base, 2),
                "rss_end_mb": round(rss_end, 2), "rss_max_mb": round(max(self.rss_max, rss_end), 2),
                "rss_growth_mb": round(rss_end - base, 2), "blocks": self.blocks, "block_s": self.block_s,
                "solve_first_block_median_ms": self.first_block_median,
                "solve_last_block_median_ms": self.last_block_median, "solve_drift_ratio": drift,
                "covariance": {**self.cov, "min_eig": self.min_eig, "max_trace": self.max_trace,
                               "estimator_healthy": bool(getattr(self.est, "healthy", True))}}


__all__ = ["RunningStats", "HealthMonitor", "rss_mb", "cov_health"]
