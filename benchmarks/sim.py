"""Simulator speed: lockstep physics + telemetry encoding steps/s, and real-time step jitter.

    python benchmarks/sim.py [--json] [--steps N] [--realtime-s S]

Lockstep: one SET_ACTUATOR_CONTROL_TARGET is handled per step (parse-free, through
``Simulator.handle``), the plant steps, and all due telemetry of the onboard profile is encoded
and written to a null transport. Real time: the wall-clock loop runs for S seconds with no
client; jitter is the lateness of each step against its deadline.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.config import load_scenario, load_vehicle  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402
from sim_bridge.link import Link  # noqa: E402
from sim_bridge.settings import LinkConfig, SimBridgeConfig  # noqa: E402
from sim_bridge.simulator import Simulator, try_realtime_priority  # noqa: E402
from sim_bridge.testing import HOVER_CONTROL, free_udp_port  # noqa: E402


class NullTransport:
    fd = None

    def __init__(self):
        self.bytes = 0

    def write(self, buf):
        self.bytes += len(buf)

    def recv(self, n=None):
        return b""

    def close(self):
        pass


def lockstep(steps: int) -> dict:
    settings = SimBridgeConfig(clock="lockstep", gcs=None, scenario="sim_faults.yaml",
                               onboard=LinkConfig(url="null"))
    tr = NullTransport()
    link = Link("onboard", "null", transport=tr, datagram=True)
    sim = Simulator(settings, load_vehicle(), load_scenario("sim_faults.yaml"), [link])
    peer = mavlink.MAVLink(None, 255, 190)
    sim.vehicle.on_setpoint(0)
    sim.vehicle.set_mode(0, 1, 6, 0)
    sim.vehicle.arm(0, True)
    msg = peer.set_actuator_control_target_encode(0, 0, 1, 1, [HOVER_CONTROL + 0.01] * 6 + [0, 0])
    msg = peer.decode(bytearray(msg.pack(peer)))  # as received
    for _ in range(200):  # warm-up (numba, caches)
        sim.handle(link, msg)
        sim.step()
    n0, b0 = link.counters["tx_packets"], tr.bytes
    t0 = time.perf_counter()
    for _ in range(steps):
        sim.handle(link, msg)
        sim.step()
    el = time.perf_counter() - t0
    return {"lockstep_steps_per_s": round(steps / el, 1),
            "lockstep_us_per_step": round(el / steps * 1e6, 2),
            "messages_per_step": round((link.counters["tx_packets"] - n0) / steps, 2),
            "bytes_per_step": round((tr.bytes - b0) / steps, 1)}


def realtime(seconds: float, priority: int = 0) -> dict:
    port = free_udp_port()
    settings = SimBridgeConfig(clock="realtime", gcs=None, onboard=LinkConfig(url=f"udpout:127.0.0.1:{port}"))
    sim = Simulator(settings, load_vehicle(), None, [Link("onboard", settings.onboard.url)])
    fifo = False
    if priority > 0:
        fifo = try_realtime_priority(priority)
    sim.run(seconds)
    if fifo:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    sim.close()
    j = np.array(sim.jitter_s[10:]) * 1e3
    tag = "" if priority == 0 else "_fifo"
    return {f"realtime{tag}_steps": int(j.size), f"sched_fifo{tag}": fifo, f"jitter{tag}_ms_p50": round(float(np.percentile(j, 50)), 4),
            f"jitter{tag}_ms_p99": round(float(np.percentile(j, 99)), 4),
            f"jitter{tag}_ms_max": round(float(j.max()), 4)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--realtime-s", type=float, default=5.0)
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="also measure with SCHED_FIFO at this priority when allowed (0 = skip)")
    a = ap.parse_args(argv)
    res = {**lockstep(a.steps), **realtime(a.realtime_s)}
    if a.rt_priority > 0:
        res.update(realtime(a.realtime_s, a.rt_priority))
    res["load_avg_1min"] = round(os.getloadavg()[0], 2)
    res["cpus"] = os.cpu_count()
    res["lockstep_ok"] = res["lockstep_steps_per_s"] >= 2000
    res["jitter_ok"] = min(res["jitter_ms_p99"], res.get("jitter_fifo_ms_p99", 1e9)) <= 1.0
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:>24}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
