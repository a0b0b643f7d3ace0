"""Helpers for tests and benchmarks: free ports, a simulator in a thread, a raw MAVLink client.

The client parses with its own :class:`pymavlink.dialects.v20.common.MAVLink` (sysid 255,
compid 190 like a companion) over a pymavlink transport or a raw file descriptor (pty master).
Every wait takes a timeout.
"""
from __future__ import annotations

import os
import select
import threading
import time

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink


from companion.base.config import load
from companion.base.security import SigningGuard, setup_signing
from companion.base.net import free_tcp_port, free_udp_port  # noqa: F401 (re-exported for the tests)
from sim_bridge.link import Link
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
        links = [Link("onboard", link_url)] + [Link(f"extra{i}", u) for i, u in enumerate(extra_urls)]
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
        if cmd not in (512, 520):
            return self.recv("COMMAND_ACK", timeout, cond=lambda m: m.command == cmd)
        # REQUEST_MESSAGE: the ACK, leaving what came before it queued: PX4 sends the requested
        # message before its COMMAND_ACK, so a client that drops everything up to the ACK loses it
        t_end = time.monotonic() + timeout
        seen = 0
        while True:
            for i in range(seen, len(self.queue)):
                m = self.queue[i]
                if m.get_type() == "COMMAND_ACK" and m.command == cmd:
                    return self.queue.pop(i)
            seen = len(self.queue)
            left = t_end - time.monotonic()
            if left <= 0:
                return None
            self._pump(min(left, 0.05))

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


class HoverPilot:
    """A companion stand-in for long runs: streams SET_ATTITUDE_TARGET (level attitude, thrust from a
    PD loop on LOCAL_POSITION_NED altitude) at ``rate_hz``, enters OFFBOARD, arms, and holds
    ``alt_m``; watches heartbeats and ATTITUDE (gaps, rates) in a thread. Bounded: ``max_s``."""

    def __init__(self, url: str, alt_m: float = 2.0, rate_hz: float = 50.0, signing_key=None,
                 sysid: int = 255, compid: int = 190, max_s: float = 7200.0):
        self.cl = Client(url, sysid=sysid, compid=compid, signing_key=signing_key)
        self.alt_ref, self.period, self.max_s = alt_m, 1.0 / rate_hz, max_s
        self.alt = 0.0
        self.vup = 0.0
        self.armed = self.offboard = False
        self.failsafe_seen = False
        self.last_hb = None
        self.last_att = None
        self.t_mark = None
        self._reset_marks()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True, name="hover-pilot")
        self.setpoints_sent = 0
        self.commands_sent = 0

    @property
    def datagrams_sent(self) -> int:
        return self.setpoints_sent + self.commands_sent

    def _reset_marks(self) -> None:
        self.max_hb_gap = 0.0
        self.max_att_gap = 0.0
        self.att_count = 0
        self.att_per_s: dict[int, int] = {}
        self.failsafe_seen = False
        self.t_mark = time.monotonic()

    def mark(self) -> None:
        """Start the measured window (gaps, rates, failsafe) now."""
        self._reset_marks()

    def start(self) -> "HoverPilot":
        self.thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(timeout=5)
        self.cl.close()

    def wait_hover(self, timeout: float = 30.0, alive=None) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if alive is not None and not alive():
                return False
            if self.armed and self.offboard and abs(self.alt - self.alt_ref) < 0.3:
                return True
            time.sleep(0.05)
        return False

    def _on(self, m, now: float) -> None:
        t = m.get_type()
        if t == "HEARTBEAT" and m.get_srcComponent() == 1:
            if self.last_hb is not None:
                self.max_hb_gap = max(self.max_hb_gap, now - self.last_hb)
            self.last_hb = now
            self.armed = bool(m.base_mode & 128)
            self.offboard = m.custom_mode == 6 << 16
            if m.system_status == 5 and self.armed:  # MAV_STATE_CRITICAL: failsafe
                self.failsafe_seen = True
        elif t == "ATTITUDE":
            if self.last_att is not None:
                self.max_att_gap = max(self.max_att_gap, now - self.last_att)
            self.last_att = now
            self.att_count += 1
            sec = int(now - self.t_mark)
            if len(self.att_per_s) < 100_000:
                self.att_per_s[sec] = self.att_per_s.get(sec, 0) + 1
        elif t == "LOCAL_POSITION_NED":
            self.alt, self.vup = -m.z, -m.vz

    def _run(self) -> None:
        t0 = time.monotonic()
        next_sp = t0
        next_cmd = t0 + 0.3
        cl = self.cl
        while not self._stop.is_set() and time.monotonic() - t0 < self.max_s:
            now = time.monotonic()
            cl._pump(max(0.0, min(0.01, next_sp - now)))
            now = time.monotonic()
            while cl.queue:
                self._on(cl.queue.pop(0), now)
            if now >= next_sp:
                next_sp += self.period
                if now - next_sp > 0.5:
                    next_sp = now + self.period
                thrust = HOVER_CONTROL * 1.0 + 0.08 * (self.alt_ref - self.alt) - 0.12 * self.vup
                thrust = min(0.6, max(0.1, thrust))
                # level attitude, yaw 0, rates ignored (type_mask 7)
                cl.send(cl.mav.set_attitude_target_encode(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, thrust))
                self.setpoints_sent += 1
            if now >= next_cmd and self.setpoints_sent >= 10:
                next_cmd = now + 0.5
                if not self.offboard:
                    cl.send(cl.mav.command_long_encode(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0))
                    self.commands_sent += 1
                elif not self.armed:
                    cl.send(cl.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
                    self.commands_sent += 1

    def summary(self, since_mark: bool = False) -> dict:
        now = time.monotonic()
        span = now - self.t_mark if since_mark else None
        full = sorted(self.att_per_s.items())[1:-1]  # whole seconds only
        return {
            "armed": self.armed, "offboard": self.offboard, "alt_m": round(self.alt, 3),
            "failsafe_seen": self.failsafe_seen,
            "max_heartbeat_gap_s": round(max(self.max_hb_gap, (now - self.last_hb) if self.last_hb else 0.0), 3),
            "max_attitude_gap_s": round(max(self.max_att_gap, (now - self.last_att) if self.last_att else 0.0), 3),
            "attitude_rate_hz": round(self.att_count / span, 1) if span else None,
            "attitude_min_1s_hz": min((c for _, c in full), default=None),
            "setpoints_sent": self.setpoints_sent,
        }
