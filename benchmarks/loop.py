"""Live loop benchmark: the companion process against sim-bridge in real time over UDP loopback.

Reports telemetry-in -> setpoint-out latency (ATTITUDE read to SET_ACTUATOR_CONTROL_TARGET
written, median and p99), the deadline-miss rate at the loop rate, NMPC solve times, and the
companion's resident memory (peak VmRSS sampled from /proc every 0.2 s). Targets (README, Performance):
p99 latency <= 3 ms, RSS <= 200 MB.

    python benchmarks/loop.py --json [--duration 20] [--rt-priority 40]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from companion.app.testing import CompanionProcess, SimProcess, companion_args, free_udp_port  # noqa: E402


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--duration", type=float, default=20.0, help="hover mission length [s]")
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO for both processes (0 = off)")
    ap.add_argument("--output", choices=["motors", "rates"], default="motors")
    a = ap.parse_args(argv)
    port = free_udp_port()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "c"
        sim_extra = ["--rt-priority", str(a.rt_priority)] if a.rt_priority else []
        comp_extra = ["--clock", "realtime", "--rate", str(a.rate), "--duration", str(a.duration), "--output", a.output]
        if a.rt_priority:
            comp_extra += ["--rt-priority", str(max(1, a.rt_priority - 10))]
        peak = 0.0
        with SimProcess(f"udpout:127.0.0.1:{port}", "app_hover.yaml", clock="realtime", extra=sim_extra):
            with CompanionProcess(companion_args(f"udpin:127.0.0.1:{port}", "app_hover", out, *comp_extra)) as c:
                t_end = time.monotonic() + a.duration + 60
                while c.proc.poll() is None and time.monotonic() < t_end:
                    r = rss_mb(c.proc.pid)
                    peak = max(peak, r) if r == r else peak
                    time.sleep(0.2)
                rc = c.wait(10)
        s = json.loads((out / "summary.json").read_text())
    res = {
        "end": s["end"], "exit_code": rc, "flight_s": s["flight_s"], "rate_hz": a.rate, "output": a.output,
        "steps": s["ticks"], "latency_ms": s["latency_ms"], "compute_ms": s["compute_ms"], "solve_ms": s["solve_ms"],
        "deadline_misses": s["deadline_misses"], "deadline_miss_rate": s["deadline_miss_rate"],
        "timeout_steps": s["timeout_ticks"], "rss_peak_mb": round(peak, 1),
        "targets": {"latency_p99_le_3ms": s["latency_ms"]["p99"] <= 3.0, "rss_le_200mb": peak <= 200.0},
        "load_average": os.getloadavg(), "cpus": os.cpu_count(), "rt_priority": a.rt_priority,
    }
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        for k, v in res.items():
            print(f"{k:20s} {v}")
    return 0 if rc == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
