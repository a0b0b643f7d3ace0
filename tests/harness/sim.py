"""Test harness: a simulator serving in a thread and a deterministic lockstep flight."""
from __future__ import annotations

import threading

from pymavlink.dialects.v20 import common as mavlink

from companion.base.config import load
from companion.base.px4 import Main
from sim_bridge.link import VehicleLink
from sim_bridge.peer import Client
from sim_bridge.pilot import HOVER_CONTROL
from sim_bridge.settings import LinkConfig, SecurityConfig, SimBridgeConfig
from sim_bridge.simulator import Simulator


class SimThread:
    """A :class:`Simulator` serving in a daemon thread; ``with SimThread(...) as st:``."""

    def __init__(self, link_url: str, clock: str = "lockstep", scenario: str | None = None,
                 params: dict | None = None, ground_truth=None, seed: int = 0, rates=None,
                 extra_urls=(), fallback_s: float = 0.05, security: dict | None = None):
        settings = SimBridgeConfig(clock=clock, seed=seed, scenario=scenario, gcs=None,
                                   onboard=LinkConfig(url=link_url), params=params or {},
                                   stream_rates_hz=rates or {}, lockstep_fallback_s=fallback_s,
                                   security=SecurityConfig(**(security or {})))
        links = [VehicleLink("onboard", link_url)] + [VehicleLink(f"extra{i}", u) for i, u in enumerate(extra_urls)]
        self.sim = Simulator(settings, load("vehicle", settings.vehicle),
                             load("scenario", scenario) if scenario else None, links, ground_truth)
        self.thread = threading.Thread(target=self.sim.run, daemon=True)

    def __enter__(self) -> "SimThread":
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.sim.stop()
        self.thread.join(timeout=5)
        self.sim.close()


def lockstep_flight(cl: Client, n_steps: int = 150, climb: float = 0.04, timeout: float = 5.0) -> list:
    """A deterministic lockstep flight: 10 setpoints, OFFBOARD, arm, then ``n_steps`` setpoints,
    each answered by the ATTITUDE of the new step before the next is sent. Returns the
    (time_boot_ms, roll, pitch, yaw) of those ATTITUDE replies."""
    assert cl.recv("HEARTBEAT", timeout) is not None, "no heartbeat"
    c = [HOVER_CONTROL + climb] * 6
    out = []
    last = [-1]

    def one(ctrl):
        cl.actuators(ctrl)
        m = cl.recv("ATTITUDE", timeout, cond=lambda a: a.time_boot_ms > last[0])
        assert m is not None, "no ATTITUDE reply in lockstep"
        last[0] = m.time_boot_ms
        return m

    cl.drain()
    for _ in range(10):
        one([0.0] * 6)
    ack = cl.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, Main.OFFBOARD, 0,
                     timeout=timeout)
    assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED, ack
    ack = cl.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout=timeout)
    assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED, ack
    for k in range(n_steps):
        m = one(c)
        out.append((m.time_boot_ms, m.roll, m.pitch, m.yaw))
    return out
