"""Simulator speed: lockstep physics + telemetry encoding steps/s, and real-time step jitter.

    python benchmarks/sim.py [--json] [--steps N] [--realtime-s S]
    python benchmarks/sim.py --plant [--json] [--steps N]

``--plant``: the rotor-level plant alone (``sim_bridge.plant``), every effect on: the realistic
preset (motor lag, body and rotor drag, mismatch, mean wind with Dryden turbulence, sensor bias,
noise and delay) with the battery model and a 1-cosine gust added, stepped at dt = 0.01 s with
jittered normalised commands and the sensor block read every step; and the same through the
adapter the experiments use (thrusts in, core state and the paper's 9 measurements out).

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

from companion.base.config import load  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402
from sim_bridge.link import VehicleLink  # noqa: E402
from sim_bridge.settings import LinkConfig, SimBridgeConfig  # noqa: E402
from sim_bridge.simulator import Simulator, try_realtime_priority  # noqa: E402
from companion.base.net import free_udp_port  # noqa: E402
from sim_bridge.pilot import HOVER_CONTROL  # noqa: E402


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
    link = VehicleLink("onboard", "null", transport=tr, datagram=True)
    sim = Simulator(settings, load("vehicle"), load("scenario", "sim_faults.yaml"), [link])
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
    sim = Simulator(settings, load("vehicle"), None, [VehicleLink("onboard", settings.onboard.url)])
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


def plant_speed(steps: int) -> dict:
    from sim_bridge.plant import RotorPlant
    from sim_bridge.plant.adapter import Plant as AdapterPlant
    from sim_bridge.plant.config import Gust, PlantSetup

    base = load("plant", "realistic")
    wind = base.preset.wind.model_copy(update={"gusts": [
        Gust(t_start_s=1.0, duration_s=2.0, amplitude_ned_mps=[2.0, 1.0, 0.5])]})
    setup = PlantSetup(base.preset.model_copy(update={"battery": True, "wind": wind}), base.vehicle, None, None)
    dt = 0.01

    def seconds(step, read, cmds) -> float:
        for k in range(200):  # warm-up (numba caches, noise blocks)
            step(cmds[k], dt)
            read()
        t0 = time.perf_counter()
        for k in range(steps):
            step(cmds[k], dt)
            read()
        return time.perf_counter() - t0

    pl = RotorPlant(setup, seed=1)
    pl.set_state(position_ned=(0.0, 0.0, -100.0))
    c = pl.hover_command() + 0.01 * np.random.default_rng(0).standard_normal((steps + 200, pl.n))
    el = seconds(pl.step, pl.sense, c)
    veh = load("vehicle")
    x0 = np.zeros(12)
    x0[10] = 100.0
    ad = AdapterPlant(veh, None, None, 1, x0, None, preset=setup)
    u = veh.mass_kg * veh.gravity_mps2 / veh.n_motors * 1.1 + 0.05 * np.random.default_rng(1).standard_normal(
        (steps + 200, veh.n_motors))
    el_ad = seconds(ad.step, ad.measure, u)
    assert np.all(np.isfinite(pl.s)) and np.all(np.isfinite(ad.state))
    return {"plant": setup.preset.name + "+battery+gust", "dt_s": dt, "substeps": setup.preset.substeps,
            "plant_steps_per_s": round(steps / el, 1), "plant_us_per_step": round(el / steps * 1e6, 2),
            "adapter_steps_per_s": round(steps / el_ad, 1), "plant_ok": steps / el >= 5000}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--realtime-s", type=float, default=5.0)
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="also measure with SCHED_FIFO at this priority when allowed (0 = skip)")
    ap.add_argument("--plant", action="store_true",
                    help="only the rotor-level plant's steps/s with every effect on")
    a = ap.parse_args(argv)
    if a.plant:
        res = plant_speed(a.steps)
        res["load_avg_1min"] = round(os.getloadavg()[0], 2)
        res["cpus"] = os.cpu_count()
        print(json.dumps(res) if a.json else "\n".join(f"{k:>24}: {v}" for k, v in res.items()))
        return 0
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
