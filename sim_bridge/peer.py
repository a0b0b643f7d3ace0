"""A minimal MAVLink peer (a companion or a GCS) on the other end of a vehicle's link.

The client parses with its own :class:`pymavlink.dialects.v20.common.MAVLink` (sysid 255,
compid 190 like a companion) over a pymavlink transport or a raw file descriptor (pty master).
Every wait takes a timeout. The hover pilot (:mod:`sim_bridge.pilot`) flies through it; the
tests and benchmarks use it as their raw MAVLink client.
"""
from __future__ import annotations

import os
import select
import time

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from companion.base.security import SigningGuard, setup_signing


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
        if cmd not in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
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
        self.send(self.mav.set_attitude_target_encode(0, target[0], target[1],
                                                      mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE, [1, 0, 0, 0],
                                                      p, q, r, thrust))

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass
