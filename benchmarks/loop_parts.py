"""Where a live control step's time goes: each part of the loop timed in one real-time flight.

The companion runs in a child process of this script against sim-bridge (real time, UDP loopback),
as ``benchmarks/loop.py`` flies it, with the functions of the step wrapped in
``time.perf_counter`` timers (each wrapper adds ~1 us; nested parts are included in their
callers). Prints, per part, the number of calls and the median / p99 / max per call in microseconds,
the flight's telemetry-to-setpoint latency and step time, and the load average. Shares, not
absolute times: on a shared machine they move 30-50 % from run to run, so compare two checkouts
in one session (``--repo`` runs another checkout's code with the same timers).

    python benchmarks/loop_parts.py [--duration 15] [--rt-priority 50] [--pin 1] [--kernels aot|jit] [--busy-wait] [--repo DIR] [--json]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# numba's cache directory as the user gave it: importing this checkout's companion below sets it
# to this checkout's (its sources' hash), which another checkout (--repo) must not inherit
USER_NUMBA_CACHE = os.environ.get("NUMBA_CACHE_DIR")

# (module, owner, attribute, label): ``owner`` None is a module-level function
PARTS = [
    ("companion.app.session", "Companion", "_fly_tick", "whole step (_fly_tick)"),
    ("companion.core.nmpc.solver", "NMPC", "solve", "NMPC solve"),
    ("companion.core.pipeline", "FTCPipeline", "command", "FTCPipeline.command (solve included)"),
    ("companion.core.pipeline", "FTCPipeline", "observe", "FTCPipeline.observe (per row)"),
    ("companion.app.session", "Companion", "_fuse", "_fuse (observe included)"),
    ("companion.core.estimation", "AEKF", "step", "AEKF.step"),
    ("companion.core.pipeline", "FTCPipeline", "_isolate", "FTCPipeline._isolate"),
    ("companion.core.anomaly.detector", "Detector", "screen", "detector screen"),
    ("companion.core.nmpc.capi", "SlsqpEpigraph", "optimize", "NLopt optimize (C)"),
    ("companion.app.link", "Link", "feed", "Link.feed (per datagram)"),
    ("companion.app.link", "Link", "dispatch", "Link.dispatch (per message)"),
    ("companion.app.telemetry", "MeasurementAssembler", "on_attitude", "on_attitude"),
    ("companion.app.telemetry", "MeasurementAssembler", "on_position", "on_position"),
    ("companion.app.session", "Companion", "_send", "setpoint out (_send)"),
    ("companion.app.link", "Link", "_write", "Link._write (sendto + tlog)"),
    ("companion.app.outputs", "MotorOutput", "send", "motor setpoint encoded and sent"),
    ("companion.app.session", "Companion", "_log_row", "log row (_log_row)"),
    ("companion.app.recorder", "Recorder", "row", "Recorder.row (queued)"),
    ("companion.app.failsafe", None, "estimate_fault", "estimator health check"),
    ("companion.app.session", "Companion", "_landing_check", "landing check"),
    ("companion.app.telemetry", "MeasurementAssembler", "take_rows", "rows taken for fusion"),
    ("companion.app.reports", "Reporter", "step", "reports (Reporter.step)"),
    ("companion.app.logs", "SignalLog", "drain", "log rows written (between steps)"),
]

CHILD = r'''
import functools, json, sys, time, importlib
parts, dump = json.loads(sys.argv[1]), sys.argv[2]
from companion.app.aot import select
select(sys.argv[sys.argv.index("--kernels") + 1])  # before the wrapped modules import the core
times = {}
for mod, owner, attr, label in parts:
    m = importlib.import_module(mod)
    tgt = getattr(m, owner) if owner else m
    fn = getattr(tgt, attr)
    acc = times.setdefault(label, [])
    def wrap(fn=fn, acc=acc):
        pc = time.perf_counter
        @functools.wraps(fn)
        def w(*a, **k):
            t0 = pc()
            try:
                return fn(*a, **k)
            finally:
                acc.append(pc() - t0)
        return w
    setattr(tgt, attr, wrap())
from companion.cli import main
try:
    rc = main(sys.argv[3:])
finally:
    json.dump(times, open(dump, "w"))
raise SystemExit(rc)
'''


def _quantile(v: list[float], q: float) -> float:
    s = sorted(v)
    return s[min(len(s) - 1, int(q * (len(s) - 1) + 0.5))] if s else float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=15.0, help="hover mission length [s]")
    ap.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO for both processes (0 = off)")
    ap.add_argument("--pin", type=int, default=None, metavar="CORE", help="pin the companion here, the simulator elsewhere")
    ap.add_argument("--repo", type=Path, default=ROOT, help="the checkout whose companion flies (default: this one)")
    ap.add_argument("--kernels", choices=["auto", "aot", "jit"], default="auto",
                    help="companion run --kernels (the ahead-of-time module, if built, or numba's)")
    ap.add_argument("--busy-wait", action="store_true", help="companion run --busy-wait (poll between steps)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from companion.base.net import free_udp_port
    from sim_bridge.process import SimProcess

    ncpu = os.cpu_count() or 1
    if a.pin is not None and not 0 <= a.pin < ncpu:
        ap.error(f"--pin {a.pin}: this machine has cores 0..{ncpu - 1}")
    repo = a.repo.resolve()
    if not (repo / "companion" / "app" / "session.py").is_file():
        ap.error(f"--repo {a.repo}: not a checkout of this project (no companion/app/session.py)")
    port = free_udp_port()
    with tempfile.TemporaryDirectory() as tmp:
        out, dump = Path(tmp) / "c", Path(tmp) / "times.json"
        args = ["run", "--connect", f"udpin:127.0.0.1:{port}", "--scenario", "app_hover", "--out", str(out),
                "--clock", "realtime", "--duration", str(a.duration), "--kernels", a.kernels]
        if a.rt_priority:
            args += ["--rt-priority", str(max(1, a.rt_priority - 10))]
        if a.busy_wait:
            args.append("--busy-wait")
        sim_extra = ["--rt-priority", str(a.rt_priority)] if a.rt_priority else []
        env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"} | {"PYTHONPATH": str(repo)}
        if USER_NUMBA_CACHE:
            env["NUMBA_CACHE_DIR"] = USER_NUMBA_CACHE
        with SimProcess(f"udpout:127.0.0.1:{port}", "app_hover.yaml", clock="realtime", extra=sim_extra) as sim:
            if a.pin is not None and ncpu > 1:
                os.sched_setaffinity(sim.proc.pid, {c for c in range(ncpu) if c != a.pin})
            p = subprocess.Popen([sys.executable, "-c", CHILD, json.dumps(PARTS), str(dump), *args], cwd=repo,
                                 env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
            if a.pin is not None:
                os.sched_setaffinity(p.pid, {a.pin})
            try:
                p.communicate(timeout=a.duration + 180)
            except subprocess.TimeoutExpired:
                p.kill()
                p.communicate()
                print(f"the companion did not finish within {a.duration + 180:.0f} s", file=sys.stderr)
                return 1
        if not dump.exists() or not (out / "summary.json").exists():
            print(f"the companion exited with {p.returncode} without its timings or summary", file=sys.stderr)
            return 1
        times = json.loads(dump.read_text())
        s = json.loads((out / "summary.json").read_text())
    res = {"repo": str(repo), "end": s["end"], "steps": s["ticks"], "latency_ms": s["latency_ms"],
           "compute_ms": s["compute_ms"], "solve_ms": s["solve_ms"], "load_average": os.getloadavg(),
           "pin": a.pin, "rt_priority": a.rt_priority,
           "parts_us": {label: {"calls": len(v), "median": round(_quantile(v, 0.5) * 1e6, 1),
                                "p99": round(_quantile(v, 0.99) * 1e6, 1), "max": round(max(v, default=0.0) * 1e6, 1)}
                     for label, v in times.items()}}
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"{res['repo']}: {res['end']}, {res['steps']} steps, load {', '.join(f'{x:.2f}' for x in res['load_average'])}")
        print(f"latency ms {s['latency_ms']}  step ms {s['compute_ms']}")
        for label, d in res["parts_us"].items():
            print(f"  {label:42s} {d['calls']:6d} calls  median {d['median']:7.1f} us  p99 {d['p99']:7.1f} us  max {d['max']:8.1f} us")
    return 0 if s["end"] == "COMPLETED" else 1


if __name__ == "__main__":
    sys.exit(main())
