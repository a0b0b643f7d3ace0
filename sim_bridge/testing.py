"""Helpers for tests and benchmarks: free ports, a simulator in a thread, a raw MAVLink client.

The client parses with its own :class:`pymavlink.dialects.v20.common.MAVLink` (sysid 255,
compid 190 like a companion) over a pymavlink transport or a raw file descriptor (pty master).
Every wait takes a timeout.
"""
from __future__ import annotations

import os
import select
import socket
import threading
import time

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from companion.config import load_scenario, load_vehicle
from companion.security import SigningGuard, setup_signing
from sim_bridge.link import Link
from sim_bridge.settings import LinkConfig, SecurityConfig, SimBridgeConfig
from sim_bridge.simulator import Simulator


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class SimThread:
    """A :class:`Simulator` serving in a daemon thread; ``with SimThread(...) as st:``."""

    def __init__(self, link_url: str, clock: str = "lockstep", scenario: str | None = None,
                 params: dict | None = None, ground_truth=None, seed: int = 0, rates=None,
                 extra_urls=(), fallback_s: float = 0.05, security: dict | None = None):
        settings = SimBridgeConfig(clock=clock, seed=seed, scenario=scenario, gcs=None,
                                   onboard=LinkConfig(url=link_url), params=params or {},
                                   stream_rates_hz=rates or {}, lockstep_fallback_s=fallback_s,
                                   security=SecurityConfig(**(security or {})))
        links = [Link("onboard", link_url)] + [Link(f"extra{i}", u) for i, u in enumerate(extra_urls)]
        self.sim = Simulator(settings, load_vehicle(settings.vehicle),
                             load_scenario(scenario) if scenario else None, links, ground_truth)
        self.thread = threading.Thread(target=self.sim.run, daemon=True)

    def __enter__(self) -> "SimThread":
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.sim.stop()
        self.thread.join(timeout=5)
        self.sim.close()


class _FdTransport:
    def __init__(self, fd: int):
        self.fd = fd

    def recv(self, n: int = 4096) -> bytes:
        r, _, _ = select.select([self.fd], [], [], 0)
        return os.read(self.fd, n) if r else b""

    def write(self, buf: bytes) -> None:
        os.write(self.fd, buf)

    def close(self) -> None:
        pass


class Client:
    """A minimal MAVLink peer for tests (a companion or a GCS)."""

    def __init__(self, url: str | None = None, fd: int | None = None, sysid: int = 255, compid: int = 190,
                 signing_key: bytes | None = None, link_id: int = 0):
        if fd is not None:
            self.conn = _FdTransport(fd)
        elif url.startswith("udpin:"):
            self.conn = mavutil.mavudp(url[6:], input=True)
        elif url.startswith("udpout:"):
            self.conn = mavutil.mavudp(url[7:], input=False)
        elif url.startswith("tcp:"):
            self.conn = mavutil.mavtcp(url[4:], retries=20)
        else:
            raise ValueError(url)
        self.fd = fd if fd is not None else self.conn.fd
        self.datagram = fd is None and not url.startswith("tcp")

        class _W:
            def write(_, buf):
                self.conn.write(buf)
        self.mav = mavlink.MAVLink(_W(), srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.guard: SigningGuard | None = None
        if signing_key is not None:
            self.guard = setup_signing(self.mav, signing_key, link_id=link_id)
        self.queue: list = []
        self.seen: dict[str, int] = {}  # every message type parsed, counted

    def _pump(self, timeout: float) -> None:
        r, _, _ = select.select([self.fd], [], [], max(0.0, timeout))
        if not r:
            return
        for _ in range(256):
            data = self.conn.recv() if self.datagram else self.conn.recv(4096)
            if not data:
                break
            if isinstance(data, str):
                data = data.encode("latin-1")
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA":
                    self.queue.append(m)
                    self.seen[m.get_type()] = self.seen.get(m.get_type(), 0) + 1

    def recv(self, types=None, timeout: float = 2.0, cond=None):
        """The next message of one of ``types`` (satisfying ``cond``), or None at the timeout."""
        if isinstance(types, str):
            types = {types}
        t_end = time.monotonic() + timeout
        while True:
            while self.queue:
                m = self.queue.pop(0)
                if (types is None or m.get_type() in types) and (cond is None or cond(m)):
                    return m
            left = t_end - time.monotonic()
            if left <= 0:
                return None
            self._pump(min(left, 0.05))

    def drain(self) -> None:
        self._pump(0)
        self.queue.clear()

    def send(self, msg) -> None:
        self.mav.send(msg)

    def write_raw(self, buf: bytes) -> None:
        self.conn.write(buf)

    def heartbeat(self) -> None:
        self.send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                            0, 0, 0))

    def command(self, cmd: int, *params, target=(1, 1), timeout: float = 2.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.mav.command_long_encode(target[0], target[1], cmd, 0, *p))
        return self.recv("COMMAND_ACK", timeout, cond=lambda m: m.command == cmd)

    def actuators(self, controls, target=(1, 1), group: int = 0) -> None:
        c = list(controls) + [0.0] * (8 - len(controls))
        self.send(self.mav.set_actuator_control_target_encode(0, group, target[0], target[1], c))

    def rates(self, p, q, r, thrust, target=(1, 1)) -> None:
        self.send(self.mav.set_attitude_target_encode(0, target[0], target[1], 128, [1, 0, 0, 0],
                                                      p, q, r, thrust))

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass


HOVER_CONTROL = 1.5 * 9.81 / 6 / 8.0  # default vehicle, linear 0..8 N curve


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
    ack = cl.command(176, 1, 6, 0, timeout=timeout)
    assert ack is not None and ack.result == 0, ack
    ack = cl.command(400, 1, timeout=timeout)
    assert ack is not None and ack.result == 0, ack
    for k in range(n_steps):
        m = one(c)
        out.append((m.time_boot_ms, m.roll, m.pitch, m.yaw))
    return out
