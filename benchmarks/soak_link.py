"""Soak over MAVLink: ``companion run`` against ``sim-bridge``, both processes, lockstep, for
one (or more) simulated hours; watched for leaks, solve-time growth and estimator covariances.

    python benchmarks/soak_link.py --json > out/soak_link.json       # 1 simulated hour (~30-40 min wall)
    python benchmarks/soak_link.py --json --sim-hours 0.02           # a 72-s smoke run

The companion flies ``configs/scenarios/soak.yaml`` (the lemniscate at 2 m, sensor noise on in the
simulator, a 20 % motor-1 fault from 1800 s) from the ground: takeoff, settle, the hour, landing.
Figures, all from the companion process itself unless marked:

- resident memory: the companion's ``health`` records (``events.jsonl``, every ``--block-min``
  simulated minutes: ``VmRSS`` of ``/proc/self/status``), the baseline after 60 s of flight (numba,
  caches, the first NMPC solves); also sampled from outside (``/proc/PID/status``) every 5 s;
- NMPC solve times per block (median / p99 / max, from a bounded histogram), drift = last block's
  median / first block's;
- the AEKF covariances ``P`` (12 x 12) and ``S`` (6 x 6) checked every 100 control steps: finite,
  symmetric, positive definite (Cholesky), smallest eigenvalue;
- how the flight ended, mission RMSE (measured position), the simulator's counters (``--stats-json``:
  ``nonfinite_setpoints``, lockstep steps).

Pass: memory growth <= 20 MB, drift <= 1.5, covariances finite and PD at every check, flight
completed (exit 0) after the whole simulated duration.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from companion.app.health import rss_mb  # noqa: E402
from companion.app.logs import read_events  # noqa: E402
from companion.base.net import free_udp_port  # noqa: E402
from sim_bridge.process import stop_process  # noqa: E402

MEM_LIMIT_MB = 20.0
DRIFT_LIMIT = 1.5


def soak_link(sim_hours: float = 1.0, block_min: float = 10.0, scenario: str = "soak", out_dir=None,
              max_wall_s: float = 4 * 3600.0, progress=None) -> dict:
    out = Path(out_dir or tempfile.mkdtemp(prefix="soak_link_"))
    out.mkdir(parents=True, exist_ok=True)
    duration = sim_hours * 3600.0
    cfg = yaml.safe_load((REPO / "configs" / "companion.yaml").read_text())
    cfg.setdefault("log", {})["health_s"] = block_min * 60.0
    cfg_path = out / "companion_soak.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))
    port = free_udp_port()
    env = dict(os.environ, PYTHONPATH=str(REPO))
    sim_stats = out / "sim_stats.json"
    sim = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--link", f"udpout:127.0.0.1:{port}", "--bind", "0",
                            "--no-gcs", "--clock", "lockstep", "--scenario", f"{scenario}.yaml",
                            "--stats-json", str(sim_stats)], cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                           stderr=open(out / "sim.log", "w"), start_new_session=True)
    comp_out = out / "companion"
    comp = subprocess.Popen([sys.executable, "-m", "companion", "run", "--connect", f"udpin:127.0.0.1:{port}",
                             "--scenario", scenario, "--clock", "lockstep", "--duration", str(duration),
                             "--config", str(cfg_path), "--out", str(comp_out)], cwd=REPO, env=env,
                            stdout=open(out / "companion.stdout", "w"), stderr=open(out / "companion.log", "w"),
                            start_new_session=True)
    wall0 = time.monotonic()
    ext = []  # (wall s, companion RSS MB, simulator RSS MB)
    seen = 0
    timed_out = False
    try:
        while comp.poll() is None:
            if time.monotonic() - wall0 > max_wall_s:
                timed_out = True
                break
            ext.append((round(time.monotonic() - wall0, 1), rss_mb(comp.pid), rss_mb(sim.pid)))
            if progress:
                recs = [e for e in read_events(comp_out) if e.get("event") == "health"]
                for r in recs[seen:]:
                    progress(r, time.monotonic() - wall0)
                seen = len(recs)
            time.sleep(5.0)
    finally:
        for p in (comp, sim):
            stop_process(p, grace=20.0)
    wall = time.monotonic() - wall0
    summary = json.loads((comp_out / "summary.json").read_text()) if (comp_out / "summary.json").exists() else {}
    stats = json.loads(sim_stats.read_text()) if sim_stats.exists() else {}
    health = [e for e in read_events(comp_out) if e.get("event") == "health"]
    h = summary.get("health", {})
    blocks = [{k: e.get(k) for k in ("t_s", "rss_mb", "steps", "solve_ms_median", "solve_ms_p99", "solve_ms_max",
                                     "cov_ok", "cov_min_eig")} for e in health]
    mission = [b for b in blocks if b["t_s"] is not None]
    drift = (mission[-1]["solve_ms_median"] / mission[0]["solve_ms_median"]) if len(mission) >= 2 else math.nan
    growth = h.get("rss_growth_mb", math.nan)
    cov = h.get("covariance", {})
    cov_ok = bool(cov.get("finite") and cov.get("pd") and cov.get("checks", 0) > 0)
    ext_c = [r[1] for r in ext if math.isfinite(r[1])]
    completed = summary.get("end") == "COMPLETED" and summary.get("flight_s", 0) >= duration
    res = {
        "sim_hours": sim_hours, "scenario": scenario, "clock": "lockstep", "wall_s": round(wall, 1),
        "timed_out": timed_out, "companion_exit_code": comp.returncode, "end": summary.get("end"),
        "flight_s": summary.get("flight_s"), "ticks": summary.get("ticks"),
        "timeout_ticks": summary.get("timeout_ticks"), "fallbacks": summary.get("fallbacks"),
        "rmse_mission_m": summary.get("rmse_mission_m"), "theta_hat_final": summary.get("theta_hat_final"),
        "memory": {"rss_after_warmup_mb": h.get("rss_after_warmup_mb"), "rss_end_mb": h.get("rss_end_mb"),
                   "rss_max_mb": h.get("rss_max_mb"), "growth_mb": growth, "limit_mb": MEM_LIMIT_MB,
                   "external_samples": len(ext_c),
                   "external_first_mb": ext_c[min(len(ext_c) - 1, 12)] if ext_c else None,
                   "external_last_mb": ext_c[-1] if ext_c else None,
                   "external_max_mb": max(ext_c) if ext_c else None,
                   "ok": bool(growth <= MEM_LIMIT_MB)},
        "solve_time": {"first_block_median_ms": mission[0]["solve_ms_median"] if mission else None,
                       "last_block_median_ms": mission[-1]["solve_ms_median"] if mission else None,
                       "drift_ratio": round(drift, 3) if math.isfinite(drift) else None,
                       "limit_ratio": DRIFT_LIMIT, "ok": bool(drift <= DRIFT_LIMIT),
                       "flight": summary.get("solve_ms")},
        "covariance": {**cov, "ok": cov_ok},
        "link": {k: summary.get("link", {}).get(k) for k in ("rx_packets", "tx_packets", "bad_frames")},
        "sim": {k: stats.get(k) for k in sorted(stats) if not k.startswith("dropped_")
                and isinstance(stats.get(k), (int, float))},
        "blocks": blocks,
        "logs": str(out),
    }
    res["ok"] = bool(completed and res["memory"]["ok"] and res["solve_time"]["ok"] and cov_ok and not timed_out)
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sim-hours", type=float, default=1.0)
    p.add_argument("--block-min", type=float, default=10.0, help="health record period [simulated minutes]")
    p.add_argument("--scenario", default="soak")
    p.add_argument("--out", default=None, help="log directory (default a temporary one)")
    p.add_argument("--max-wall-h", type=float, default=4.0, help="give up after this many wall hours")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if not 0 < a.sim_hours <= 10:
        p.error("--sim-hours must be in (0, 10]")
    prog = lambda r, w: print(f"[soak_link] t={r['t_s']:.0f} s rss={r['rss_mb']} MB solve med={r['solve_ms_median']} "  # noqa: E731
                              f"ms p99={r['solve_ms_p99']} cov_ok={r['cov_ok']} wall={w:.0f} s",
                              file=sys.stderr, flush=True)
    res = soak_link(a.sim_hours, a.block_min, a.scenario, a.out, a.max_wall_h * 3600.0, prog)
    print(json.dumps(res, indent=2, default=str))
    return 0 if res["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
