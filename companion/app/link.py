"""The companion's MAVLink link: byte transport, parser, typed messages, handlers, tlog.

Layers, each replaceable (the fuzzer, the impairment proxy and signing wrap them):

- a **transport** moves bytes: ``fileno() / read() -> bytes / write(bytes) / close()`` plus
  ``datagram`` (UDP: one read = whole frames). :func:`open_transport` builds one from a pymavlink
  connection string (``udpin:``, ``udpout:``, ``tcp:``, ``tcpin:``, ``/dev/tty...,BAUD``); any
  object with those methods can be passed to :class:`Link` instead (an impairment layer, a pty);
- the :class:`Link` owns a :class:`pymavlink.dialects.v20.common.MAVLink` (``link.mav``; MAVLink 2
  signing is ``link.mav.setup_signing(...)``), parses what the transport delivers (the telemetry
  of a step through :class:`companion.base.mavwire.FrameParser`, the rest by pymavlink), writes every
  packet both ways to a ``.tlog``, and hands each message to the handlers registered for its type
  as a typed object (:data:`TYPED`). A handler that raises is logged and counted, never fatal;
- a :class:`companion.base.security.LinkPolicy` (``policy=``) signs the link and filters senders.

Non-blocking: :meth:`Link.poll` waits at most ``timeout`` for input (``select``), reads what is
there and dispatches it in the caller's thread, so the control loop owns the timing (no reader
thread, no locks, no queue latency).
"""
from __future__ import annotations

import logging
import math
import os
import select
import socket
import time
from collections import Counter, defaultdict
from dataclasses import dataclass
from typing import Callable

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from companion.base.px4 import decode_custom_mode
from companion.base.security import is_signature_rejection
from companion.base.mavio import LinkError, Tlog, WriteSink  # noqa: F401 (re-exported)
from companion.base.mavwire import FrameParser

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------- transports
class _MavfileTransport:
    """Bytes through a pymavlink mavfile (UDP / TCP); no parsing there."""

    def __init__(self, conn, datagram: bool):
        self.conn = conn
        self.datagram = datagram

    def fileno(self):
        return getattr(self.conn, "fd", None) or self.conn.port.fileno()

    def read(self) -> bytes:
        data = self.conn.recv() if self.datagram else self.conn.recv(4096)
        if isinstance(data, str):
            data = data.encode("latin-1")
        return data or b""

    def write(self, buf: bytes) -> None:
        self.conn.write(buf)

    def close(self) -> None:
        self.conn.close()


class UdpInTransport:
    """``udpin:HOST:PORT``: listen, and answer only the confirmed peer.

    pymavlink's ``mavudp`` server sends every write to *every* address it ever received from, for
    ever: one datagram from a rogue (or a fuzzer) and the companion's setpoints go there too, and a
    sender that rotates its source port grows that set without bound. Here the reply address is
    the source of a datagram that held a message the :class:`Link` accepted from the autopilot
    (signed, when signing is on): :meth:`confirm`, called by the link. Until then writes go to the
    last datagram's source (how the link finds the autopilot at all). Once confirmed, the peer is
    kept for as long as it speaks: another address with accepted messages takes over only after
    the peer was silent for PEER_SILENT_S (an autopilot that restarted on a new port). Without
    signing anyone can send as system 1/1: measured in a fuzzed flight, frames forged from another
    port moved the reply address there dozens of times a second, the companion's setpoints went to
    the forger, and the simulator flew on its held command between them.

    ``greet`` (host, port): where to write before anything has been received. PX4 SITL sends its
    onboard link to a fixed port only for instances 0-9 (14540 + N); from instance 10 on every
    instance sends to 14549 until a partner speaks to its local port (14580 + N), and from then
    on it sends to the first partner's address for as long as it runs. Greeting that port from
    the port we listen on makes PX4 send here (and keeps it so for later runs on the same port)."""

    datagram = True
    PEER_SILENT_S = 1.0  # the companion's own link_lost_s default: by then the flight has stopped

    def __init__(self, host: str, port: int, greet: tuple[str, int] | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, int(port)))
        self.sock.setblocking(False)
        self.peer = None  # confirmed
        self._peer_rx = -math.inf  # monotonic time of the peer's last confirmed datagram
        self.last_src = None
        self.greet = greet
        self.peer_changes = 0

    def fileno(self):
        return self.sock.fileno()

    def read(self) -> bytes:
        try:
            data, addr = self.sock.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            return b""
        except ConnectionRefusedError:
            return b""
        self.last_src = addr
        return data

    def confirm(self) -> bool:
        """The last datagram held an accepted message of the autopilot. False: it came from
        another address while the peer is alive (the peer is kept)."""
        src = self.last_src
        if src is None:
            return True
        now = time.monotonic()
        if src != self.peer:
            if self.peer is not None and now - self._peer_rx < self.PEER_SILENT_S:
                return False
            self.peer = src
            self.peer_changes += 1
        self._peer_rx = now
        return True

    def write(self, buf: bytes) -> None:
        dest = self.peer or self.last_src or self.greet
        if dest is not None:
            try:
                self.sock.sendto(buf, dest)
            except (BlockingIOError, ConnectionRefusedError):
                pass

    def close(self) -> None:
        self.sock.close()


class SerialTransport:
    """A serial device (or a pty) through pyserial, non-blocking."""

    datagram = False

    def __init__(self, device: str, baud: int):
        import serial

        try:
            self.port = serial.Serial(device, baud, timeout=0, write_timeout=0.05, dsrdtr=False,
                                      rtscts=False, xonxoff=False)
        except (serial.SerialException, OSError, ValueError) as err:
            raise LinkError(f"cannot open serial device {device!r}: {err}") from None

    def fileno(self):
        return self.port.fileno()

    def read(self) -> bytes:
        return self.port.read(4096)

    def write(self, buf: bytes) -> None:
        self.port.write(buf)

    def close(self) -> None:
        self.port.close()


class FdTransport:
    """A raw file descriptor (a pty master in tests)."""

    datagram = False

    def __init__(self, fd: int):
        self.fd = fd

    def fileno(self):
        return self.fd

    def read(self) -> bytes:
        r, _, _ = select.select([self.fd], [], [], 0)
        return os.read(self.fd, 4096) if r else b""

    def write(self, buf: bytes) -> None:
        os.write(self.fd, buf)

    def close(self) -> None:
        pass


def parse_hostport(text: str, what: str = "address") -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); a clear error otherwise."""
    host, sep, port = str(text).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise LinkError(f"{what} {text!r}: expected HOST:PORT with a port in 1..65535 (e.g. 127.0.0.1:14600)")
    return host, int(port)


def open_transport(url: str, greet: str | None = None):
    """A transport for a pymavlink connection string (``greet``: HOST:PORT a ``udpin`` link
    writes to until it has heard from anyone; see :class:`UdpInTransport`)."""
    if greet is not None and not url.startswith("udpin:"):
        raise LinkError(f"greet {greet!r} only applies to a udpin: link, not {url!r}")
    peer = parse_hostport(greet, "greet") if greet is not None else None
    try:
        if url.startswith("udpin:"):
            host, _, port = url[6:].rpartition(":")
            return UdpInTransport(host or "0.0.0.0", int(port), peer)
        if url.startswith("udpout:") or url.startswith("udp:"):
            return _MavfileTransport(mavutil.mavudp(url.split(":", 1)[1], input=False), True)
        if url.startswith("tcp:"):
            return _MavfileTransport(mavutil.mavtcp(url[4:], retries=10), False)
        if url.startswith("tcpin:"):
            return _MavfileTransport(mavutil.mavtcpin(url[6:]), False)
        if url.startswith("/dev/") or url.startswith("COM") or "," in url:
            dev, _, baud = url.partition(",")
            return SerialTransport(dev, int(baud or 57600))
    except (OSError, ValueError) as err:
        raise LinkError(f"cannot open link {url!r}: {err}") from None
    raise LinkError(f"unsupported connection string {url!r} "
                    "(udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, /dev/DEVICE,BAUD)")


# ---------------------------------------------------------------------------- typed messages
@dataclass(frozen=True)
class Heartbeat:
    sysid: int
    compid: int
    type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int
    signed: bool = False  # carried a valid MAVLink 2 signature

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def main_mode(self) -> int:
        """PX4's main mode (:class:`companion.base.px4.Main`)."""
        return decode_custom_mode(self.custom_mode)[0]

    @property
    def sub_mode(self) -> int:
        """PX4's sub mode (AUTO: :class:`companion.base.px4.AutoSub`)."""
        return decode_custom_mode(self.custom_mode)[1]


@dataclass(frozen=True)
class Attitude:
    time_boot_ms: int
    roll: float
    pitch: float
    yaw: float
    rollspeed: float
    pitchspeed: float
    yawspeed: float


@dataclass(frozen=True)
class LocalPosition:
    time_boot_ms: int
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float


@dataclass(frozen=True)
class CommandAck:
    command: int
    result: int


@dataclass(frozen=True)
class ExtendedSysState:
    landed_state: int


@dataclass(frozen=True)
class StatusText:
    severity: int
    text: str


def _src(m):
    return m.get_srcSystem(), m.get_srcComponent()


TYPED: dict[str, Callable] = {
    "HEARTBEAT": lambda m: Heartbeat(*_src(m), m.type, m.autopilot, m.base_mode, m.custom_mode, m.system_status,
                                    m.get_signed()),
    "ATTITUDE": lambda m: Attitude(m.time_boot_ms, m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed),
    "LOCAL_POSITION_NED": lambda m: LocalPosition(m.time_boot_ms, m.x, m.y, m.z, m.vx, m.vy, m.vz),
    "COMMAND_ACK": lambda m: CommandAck(m.command, m.result),
    "EXTENDED_SYS_STATE": lambda m: ExtendedSysState(m.landed_state),
    "STATUSTEXT": lambda m: StatusText(m.severity, m.text),
}


# ---------------------------------------------------------------------------- the link
class Link:
    """Messages in (typed, to handlers) and out, over one transport.

    ``accept`` (sysid, compid) filters input: messages from other senders are counted and
    dropped (``None`` accepts all, e.g. before the autopilot is known).
    """

    def __init__(self, url: str | None = None, sysid: int = 1, compid: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, transport=None,
                 tlog_path=None, policy=None, greet: str | None = None):
        self.url = url
        self.transport = transport if transport is not None else open_transport(url, greet)
        self.mav = mavlink.MAVLink(WriteSink(self), srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        # the telemetry a step reads decoded without pymavlink's per-byte layers; the rest (and any
        # frame that fails a check) by pymavlink itself: the same messages either way
        self.parser = FrameParser(self.mav)
        self.tlog = Tlog(tlog_path) if tlog_path else None
        self.handlers: dict[str, list[Callable]] = defaultdict(list)
        self.any_handlers: list[Callable] = []
        self.counters: Counter = Counter()
        self.accept: tuple[int, int] | None = None
        self.last_rx = None  # time.monotonic() of the last accepted message
        self.rx_time = 0.0  # time.monotonic() when the batch being dispatched was read
        self.tx_time = -math.inf  # time.monotonic() when the last frame was written
        self.policy = None
        self._trusted = 0  # messages that passed every filter (and the signature check, if on)
        if policy is not None:
            self.set_policy(policy)

    # -- who may command
    def set_policy(self, policy) -> None:
        """Signing and a sender allowlist (:class:`companion.base.security.LinkPolicy`): outgoing frames
        signed, incoming frames without a valid signature dropped and counted (HEARTBEAT, RADIO_STATUS,
        ADSB_VEHICLE, COLLISION accepted unsigned, as PX4), senders not on the allowlist dropped and
        counted. With signing on, only signed messages count as the link being alive
        (``last_rx``) and :meth:`wait_heartbeat` waits for a signed heartbeat."""
        self.policy = policy.attach(self.mav)

    @property
    def signing(self) -> bool:
        return self.policy is not None and self.policy.signing

    def security_stats(self) -> dict:
        if self.policy is None:
            return {"signing": False}
        key = self.policy.key
        return {"signing": self.policy.signing, "key_fingerprint": key.fingerprint if key is not None else None,
                "allowlist": str(self.policy.allowlist), **self.policy.stats(),
                "rejected_signature": int(self.counters["rejected_signature"]),
                "rejected_sender": int(self.counters["rejected_sender"])}

    # -- registration
    def on(self, msg_type: str, fn: Callable) -> None:
        """Call ``fn(typed_msg)`` (or the raw pymavlink message for untyped types) on each arrival."""
        self.handlers[msg_type].append(fn)

    def on_any(self, fn: Callable) -> None:
        self.any_handlers.append(fn)

    # -- output
    def _write(self, buf: bytes) -> None:
        try:
            self.transport.write(buf)
        except (OSError, ValueError) as err:
            self.counters["write_errors"] += 1
            log.debug("write failed: %s", err)
            return
        except Exception as err:  # pyserial's SerialTimeoutException and friends
            self.counters["write_errors"] += 1
            log.debug("write failed: %s", err)
            return
        self.tx_time = time.monotonic()  # when the last frame left (before the tlog's copy of it)
        self.counters["tx_packets"] += 1
        if self.tlog is not None:
            self.tlog.write(buf)

    def send(self, msg) -> None:
        self.mav.send(msg)

    def send_fields(self, enc, *fields) -> bool:
        """Send the frame ``enc`` (a :class:`companion.base.mavwire.FrameEncoder`) makes of
        ``fields``, as :meth:`send` would send that message (the sequence number and counters as
        pymavlink keeps them); False, and nothing sent, where only pymavlink can (a signing link,
        a send callback)."""
        mav = self.mav
        buf = None if mav.send_callback is not None else enc.pack(mav, *fields)
        if buf is None:
            return False
        self._write(buf)
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(buf)
        return True

    # -- input
    def fileno(self):
        try:
            return self.transport.fileno()
        except (OSError, ValueError, AttributeError):
            return None

    def poll(self, timeout: float = 0.0) -> int:
        """Wait up to ``timeout`` s for input, then read and dispatch all of it; returns the number
        of messages dispatched."""
        fd = self.fileno()
        if fd is None:
            time.sleep(max(0.0, timeout))
            return 0
        try:
            r, _, _ = select.select([fd], [], [], max(0.0, timeout))
        except (OSError, ValueError):
            return 0
        if not r:
            return 0
        n = 0
        for _ in range(64):
            try:
                data = self.transport.read()
            except (OSError, ValueError) as err:
                self.counters["read_errors"] += 1
                log.debug("read failed: %s", err)
                break
            except Exception as err:  # pyserial raises SerialException on a vanished device
                self.counters["read_errors"] += 1
                log.debug("read failed: %s", err)
                break
            if not data:
                break
            self.rx_time = time.monotonic()
            before, alive = self._trusted, self.last_rx
            n += self.feed(data)
            if self._trusted != before and hasattr(self.transport, "confirm"):
                # answer the address the autopilot's (signed) message came from; one from another
                # address while the autopilot speaks does not keep the link alive either (else a
                # sender posing as 1/1 would hold off link_lost after the autopilot went silent)
                if not self.transport.confirm():
                    self.counters["other_peer"] += 1
                    self.last_rx = alive
        return n

    def feed(self, data: bytes) -> int:
        """Parse bytes and dispatch the messages; bad input is counted, never raised."""
        self.counters["rx_bytes"] += len(data)
        try:
            msgs = self.parser.parse(data)
        except Exception as err:  # pymavlink raises assorted errors on hostile input
            self.counters["bad_frames"] += 1
            log.debug("parser error: %s", err)
            self._reset_parser()
            msgs = []
        if getattr(self.transport, "datagram", False) and self.mav.buf_len() > 0:
            self.counters["truncated_frames"] += 1
            self._reset_parser()
        n = 0
        pol = self.policy
        for m in msgs:
            t = m.get_type()
            if t.startswith("UNKNOWN"):
                # a well-formed frame of a message our dialect does not define (PX4 sends EVENT,
                # CURRENT_EVENT_SEQUENCE and others outside common.xml): not an error of the link
                self.counters["unknown_messages"] += 1
                continue
            if t == "BAD_DATA":
                if pol is not None and is_signature_rejection(m):
                    pol.accept(m)  # rate-limited warning with the sender (never the key)
                    self.counters["rejected_signature"] += 1
                elif not self.counters["rx_packets"] and not getattr(self.transport, "datagram", False):
                    # a byte stream (serial, TCP) joined while a frame was on the wire starts with
                    # that frame's tail: the parser's way into the stream, not a corrupt frame
                    # (pyserial empties a port's input buffer as it opens it, whatever it held)
                    self.counters["sync_at_start"] += 1
                else:
                    self.counters["bad_frames"] += 1
                continue
            if self.tlog is not None:
                self.tlog.write(m.get_msgbuf())
            if pol is not None and not pol.accept(m):
                self.counters["rejected_sender"] += 1
                continue
            if self.accept is not None and _src(m) != self.accept:
                self.counters["other_sender"] += 1
                continue
            self.counters["rx_packets"] += 1
            if pol is None or not pol.signing or m.get_signed():
                self.last_rx = time.monotonic()
                if self.accept is not None or pol is not None:
                    self._trusted += 1
            else:
                self.counters["rx_unsigned_accepted"] += 1
            self.dispatch(m)
            n += 1
        return n

    def dispatch(self, m) -> None:
        """The raw message to every ``on_any`` handler, then its typed form to the handlers of its
        type (converted once, only when someone listens; no closure or list made per message)."""
        t = m.get_type()
        if self.any_handlers:
            for fn in tuple(self.any_handlers):  # a handler may remove itself
                self._call(fn, m, t)
        typed = self.handlers.get(t)
        if not typed:
            return
        conv = TYPED.get(t)
        try:
            obj = conv(m) if conv is not None else m
        except Exception:  # a field pymavlink could not decode
            self.counters["handler_errors"] += 1
            log.exception("cannot convert %s", t)
            return
        for fn in tuple(typed):
            self._call(fn, obj, t)

    def _call(self, fn, arg, t: str) -> None:
        try:
            fn(arg)
        except Exception:  # one bad handler must not stop the others or the loop
            self.counters["handler_errors"] += 1
            log.exception("handler error on %s", t)

    def _reset_parser(self) -> None:
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink.HEADER_LEN_V1 + 2

    # -- helpers
    def wait_heartbeat(self, timeout: float, sysid: int | None = None, compid: int | None = None,
                       ) -> Heartbeat | None:
        """The first autopilot HEARTBEAT (from ``sysid``/``compid`` if given) within ``timeout`` s."""
        got: list[Heartbeat] = []

        def on_hb(m):
            if m.get_type() != "HEARTBEAT" or m.type == mavlink.MAV_TYPE_GCS:
                return
            if m.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER or m.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                return
            if self.signing and not m.get_signed():
                return  # an unsigned heartbeat proves nothing about who is there
            if (sysid is None or m.get_srcSystem() == sysid) and (compid is None or m.get_srcComponent() == compid):
                got.append(TYPED["HEARTBEAT"](m))

        self.any_handlers.append(on_hb)
        try:
            t_end = time.monotonic() + timeout
            while not got:
                left = t_end - time.monotonic()
                if left <= 0:
                    return None
                self.poll(min(left, 0.1))
            return got[0]
        finally:
            self.any_handlers.remove(on_hb)

    def heartbeat(self, status: int = mavlink.MAV_STATE_ACTIVE) -> None:
        self.send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                            0, 0, status))

    def command_long(self, target: tuple[int, int], cmd: int, *params: float) -> None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.send(self.mav.command_long_encode(target[0], target[1], cmd, 0, *p))

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self.send(self.mav.statustext_encode(severity, text[:50].encode("ascii", "replace")))

    def named_value_float(self, time_boot_ms: int, name: str, value: float) -> None:
        if math.isfinite(value):
            self.send(self.mav.named_value_float_encode(int(time_boot_ms) & 0xFFFFFFFF, name[:10].encode(), value))

    def flush(self) -> None:
        if self.tlog is not None:
            self.tlog.flush()

    def close(self) -> None:
        try:
            self.transport.close()
        except Exception:  # noqa: BLE001 - closing must not raise during shutdown
            pass
        if self.tlog is not None:
            self.tlog.close()


def free_port_socket() -> int:  # small helper for tests and the demo
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


__all__ = ["Link", "LinkError", "open_transport", "SerialTransport", "FdTransport", "Tlog", "TYPED",
           "Heartbeat", "Attitude", "LocalPosition", "CommandAck", "ExtendedSysState", "StatusText"]
