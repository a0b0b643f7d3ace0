"""Live loop benchmark: the companion process against sim-bridge in real time over UDP loopback.

Reports telemetry-in -> setpoint-out latency (ATTITUDE read to SET_ACTUATOR_CONTROL_TARGET
written, median and p99), the step time, the deadline-miss rate at the loop rate, NMPC solve
times, the companion's start-up (seconds from its process start to kernels ready, heartbeat,
streams and ready to arm: ``summary.json: startup``) and its resident memory (peak VmRSS sampled
from /proc every 0.1 s, and the peak the kernel keeps, VmHWM, read just before it exits).

``--pin CORE`` pins the companion to that core (and the simulator to the other one);
``--cpu-hog`` runs a busy process pinned to the core the companion is not on (with ``--pin``),
or one per core without it; ``--busy-wait`` flies ``companion run --busy-wait`` (its CPU share,
``summary.json: cpu``, is reported either way), ``--companion-normal-priority`` leaves the
companion out of ``--rt-priority``. Targets (docs/performance.md): latency median <= 0.6 ms, p99 <=
1.0 ms, misses < 0.1 %; with a hog on the other core and the loop pinned p99 <= 2 ms, misses <
0.5 %; peak RSS <= 120 MB.

    python benchmarks/loop.py --json [--duration 20] [--rt-priority 50] [--pin 1] [--cpu-hog] [--busy-wait [--companion-normal-priority]]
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from companion.base.net import free_udp_port  # noqa: E402
from sim_bridge.process import SimProcess, stop_process  # noqa: E402
from tests.harness.processes import CompanionProcess, companion_args  # noqa: E402

HOG = "import os, sys\nos.sched_setaffinity(0, {int(sys.argv[1])})\nwhile True:\n    pass\n"


def status_mb(pid: int, key: str = "VmRSS") -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def start_hogs(cores: list[int]) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", HOG, str(c)], start_new_session=True) for c in cores]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--duration", type=float, default=20.0, help="hover mission length [s]")
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO for both processes (0 = off)")
    ap.add_argument("--output", choices=["motors", "rates"], default="motors")
    ap.add_argument("--pin", type=int, default=None, metavar="CORE",
                    help="pin the companion to this core (the simulator to another one)")
    ap.add_argument("--kernels", choices=["auto", "aot", "jit"], default="auto",
                    help="companion run --kernels: the ahead-of-time module `companion warmup` built, or numba's")
    ap.add_argument("--busy-wait", action="store_true",
                    help="companion run --busy-wait: poll between steps without sleeping (with --rt-priority "
                         "after sleeping a tenth of each period)")
    ap.add_argument("--companion-normal-priority", action="store_true",
                    help="--rt-priority for the simulator only: the companion at normal priority")
    ap.add_argument("--cpu-hog", action="store_true",
                    help="a busy process on the core the companion is not pinned to (one per core without --pin)")
    a = ap.parse_args(argv)
    ncpu = os.cpu_count() or 1
    if a.pin is not None and not 0 <= a.pin < ncpu:
        ap.error(f"--pin {a.pin}: this machine has cores 0..{ncpu - 1}")
    others = [c for c in range(ncpu) if c != a.pin] if a.pin is not None else list(range(ncpu))
    port = free_udp_port()
    hogs = start_hogs(others if a.cpu_hog else [])
    try:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "c"
            sim_extra = ["--rt-priority", str(a.rt_priority)] if a.rt_priority else []
            comp_extra = ["--clock", "realtime", "--rate", str(a.rate), "--duration", str(a.duration),
                          "--output", a.output, "--kernels", a.kernels]
            if a.busy_wait:
                comp_extra += ["--busy-wait"]
            if a.rt_priority and not a.companion_normal_priority:
                comp_extra += ["--rt-priority", str(max(1, a.rt_priority - 10))]
            peak = hwm = 0.0
            with SimProcess(f"udpout:127.0.0.1:{port}", "app_hover.yaml", clock="realtime", extra=sim_extra) as sim:
                if a.pin is not None and others:
                    os.sched_setaffinity(sim.proc.pid, {others[0]})
                with CompanionProcess(companion_args(f"udpin:127.0.0.1:{port}", "app_hover", out, *comp_extra),
                                      log_path=Path(tmp) / "companion.log") as c:
                    if a.pin is not None:  # from outside, as taskset does (`companion run --pin` does it from inside)
                        os.sched_setaffinity(c.proc.pid, {a.pin})
                    t_end = time.monotonic() + a.duration + 60
                    while c.proc.poll() is None and time.monotonic() < t_end:
                        r = status_mb(c.proc.pid)
                        peak = max(peak, r) if r == r else peak
                        h = status_mb(c.proc.pid, "VmHWM")
                        hwm = max(hwm, h) if h == h else hwm
                        time.sleep(0.1)
                    rc = c.wait(10)
            if not (out / "summary.json").exists():
                log = (Path(tmp) / "companion.log").read_text(errors="replace").strip().splitlines()
                print(f"loop.py: the companion exited {rc} without a summary; its last output:\n  "
                      + "\n  ".join(log[-8:] or ["(none)"]), file=sys.stderr)
                return 2
            s = json.loads((out / "summary.json").read_text())
    finally:
        for h in hogs:
            stop_process(h, grace=1.0)
    lat, miss = s["latency_ms"], s["deadline_miss_rate"]
    hogged = a.cpu_hog
    res = {
        "end": s["end"], "exit_code": rc, "flight_s": s["flight_s"], "rate_hz": a.rate, "output": a.output,
        "steps": s["ticks"], "latency_ms": lat, "compute_ms": s["compute_ms"], "solve_ms": s["solve_ms"],
        "deadline_misses": s["deadline_misses"], "deadline_miss_rate": miss,
        "timeout_steps": s["timeout_ticks"],
        "prepared_steps": s.get("prepared_steps"), "estimator_steps": s.get("estimator_steps"),
        "estimate_age_ms": s.get("estimate_age_ms"),
        "cpu": s.get("cpu"), "busy_wait": a.busy_wait, "wait_polls": s.get("wait_polls"),
        "companion_fifo": bool(a.rt_priority and not a.companion_normal_priority),
        "rss_peak_mb": round(max(peak, hwm), 1),
        "rss_peak_sampled_mb": round(peak, 1), "rss_hwm_mb": round(hwm, 1),
        "startup_s": s.get("startup"),
        "targets": ({"latency_p99_le_2ms": lat["p99"] <= 2.0, "misses_lt_0.5pct": miss < 0.005} if hogged else
                    {"latency_median_le_0.6ms": lat["median"] <= 0.6, "latency_p99_le_1ms": lat["p99"] <= 1.0,
                     "misses_lt_0.1pct": miss < 0.001}) | {"rss_le_120mb": max(peak, hwm) <= 120.0},
        "load_average": os.getloadavg(), "cpus": ncpu, "rt_priority": a.rt_priority, "pin": a.pin,
        "cpu_hog": [int(c) for c in others] if a.cpu_hog else [],
    }
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        for k, v in res.items():
            print(f"{k:20s} {v}")
    return 0 if rc == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
