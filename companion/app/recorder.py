"""What a live flight records: its logs, its counters and statistics, and the summary they make.

A :class:`Recorder` owns the flight's :class:`~companion.app.logs.SignalLog` (``signals.csv``) and
:class:`~companion.app.logs.EventLog` (``events.jsonl``), the counters of the loop (steps,
deadline misses, fallbacks, setpoints, ...), the running statistics of the step's timing (compute,
latency, solve, estimate age; bounded: an hour of steps costs what a second does), the
:class:`~companion.app.health.HealthMonitor`, and the online mission error (paper eq. 14). The
session tells it what happened (:meth:`row` once per control step, :meth:`mission_error` for each
fused position, :meth:`count`); :meth:`summary` makes ``summary.json`` from it and from the
session's own figures.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from companion.app.health import HealthMonitor, RunningStats
from companion.app.logs import EventLog, SignalLog
from companion.core.model import NX, NY

STATUS_CODES = {"converged": 0, "budget": 1, "failed": 2, "invalid_input": 3}
_FLAG_BITS = 1 << np.arange(NY)  # anomaly flags (one per measurement channel) -> one integer in the log


def _floats(v) -> list[float]:
    """``[float(x) for x in v]``; a float array through ``tolist`` (the same numbers, one call)."""
    if isinstance(v, np.ndarray) and v.dtype.kind == "f":
        return v.tolist()
    return [float(x) for x in v]


def _quantiles(v: RunningStats) -> dict:
    d = v.summary()
    return {k: d[k] for k in ("median", "p99", "max")}


class Recorder:
    """The logs and statistics of one flight in ``out_dir``, for ``n_motors`` motors at a control
    period of ``period_s`` (a step longer than that is a deadline miss). ``est`` is the estimator
    whose covariances the health monitor checks; ``log`` the companion's log settings."""

    def __init__(self, out_dir, n_motors: int, period_s: float, est, log):
        out = Path(out_dir)
        self.n = n_motors
        self.period_ms = period_s * 1000.0
        self.events = EventLog(out / "events.jsonl")
        self.sig = SignalLog(out / "signals.csv", n_motors, log.flush_s)
        self.stats = dict(ticks=0, timeout_ticks=0, deadline_misses=0, fallbacks=0, setpoints=0, statustexts=0)
        self.latency_ms = RunningStats()
        self.compute_ms = RunningStats()
        self.solve_ms = RunningStats()
        self.age_ms = RunningStats()  # autopilot time of the command minus that of the newest fused row
        self.health = HealthMonitor(est, log.health_s, log.cov_check_every)
        self._err2, self._err_n = 0.0, 0  # mission position error (measured), online
        self._theta_last = None

    def count(self, name: str) -> None:
        """One more of the counter ``name`` (a counter first counted here joins the summary)."""
        self.stats[name] = self.stats.get(name, 0) + 1

    def mission_error(self, e) -> None:
        """A measured position's error from the reference during the mission (eq. 14's term)."""
        self._err2 += float(e @ e)
        self._err_n += 1

    def estimate_age(self, ms: float) -> None:
        """Autopilot time of this step minus that of the newest row the estimator has fused."""
        self.age_ms.add(ms)

    def row(self, *, boot_ms: float, t: float, phase, code: int, y, out, u, ref, tick_start: float,
            rx: float | None, fallback: bool, sent: float | None = None) -> None:
        """One control step's row of ``signals.csv``: ``out`` the pipeline's output (None when the
        step held the last command), ``u`` the command sent, ``ref`` the reference (psi, x, y, z),
        ``tick_start`` when the step began, ``rx`` when its triggering ATTITUDE arrived (None
        without one) and ``sent`` when its setpoint was written (None: now); monotonic clock. The
        latency is ``rx`` to ``sent``, the step time ``tick_start`` to now (the step's own
        bookkeeping after the setpoint left included). A block's ``health`` record goes to the
        events."""
        now = time.monotonic()
        compute = (now - tick_start) * 1000.0
        lat = ((now if sent is None else sent) - rx) * 1000.0 if rx else math.nan
        miss = compute > self.period_ms
        if miss:
            self.stats["deadline_misses"] += 1
        self.compute_ms.add(compute)
        self.latency_ms.add(lat)
        if out is not None:
            xh, th, flags = out.x_hat, out.theta_hat, int(np.dot(out.flags.astype(int), _FLAG_BITS))
            status, solve = STATUS_CODES[out.result.status.value], out.result.solve_ms
            self.solve_ms.add(solve)
            self._theta_last = th
            rec = self.health.step(t, solve)
            if rec is not None:
                self.events.write("health", phase=phase, t=round(t, 3), boot_ms=boot_ms, **rec)
        else:
            xh, th, flags, status, solve = np.full(NX, np.nan), np.full(self.n, np.nan), 0, -1, math.nan
        self.sig.write([int(boot_ms), float(t), code, *_floats(y), *_floats(xh), *_floats(th), *_floats(ref),
                        *_floats(u), flags, status, float(solve), float(compute), float(lat), int(miss), int(fallback)])

    def summary(self, run: dict, context: dict, startup: dict, plan: dict | None = None) -> dict:
        """``summary.json``: ``run`` (how it ended, what flew, for how long), the counters and
        timing statistics, ``context`` (the measurement, link, configuration and security
        figures), the health, ``startup``, ``plan``, then the mission RMSE and the final fault
        estimate. Flushes ``signals.csv``."""
        st = self.stats
        s = {**run, **st, "deadline_miss_rate": st["deadline_misses"] / max(1, st["ticks"]),
             "solve_ms": _quantiles(self.solve_ms), "compute_ms": _quantiles(self.compute_ms),
             "latency_ms": _quantiles(self.latency_ms), "estimate_age_ms": _quantiles(self.age_ms),
             **context, "health": self.health.summary(), "startup": startup}
        if plan is not None:
            s["plan"] = plan
        # mission RMSE (paper eq. 14, measured position vs reference over the mission phase), kept
        # online as the rows are logged: an hour's signals.csv is not read back into memory
        self.sig.flush()
        s["rmse_mission_m"] = math.sqrt(self._err2 / self._err_n) if self._err_n else math.nan
        s["mission_rows"] = self._err_n
        s["theta_hat_final"] = [float(v) for v in self._theta_last] if self._theta_last is not None else None
        return s

    def close(self) -> None:
        self.sig.close()
        self.events.close()


__all__ = ["Recorder", "STATUS_CODES"]
