"""The vehicle's end of one MAVLink link: a pymavlink transport, its own parser and encoder, counters and a tlog.

Connection strings are pymavlink's: ``udpout:HOST:PORT`` (send there; with ``bind_port`` the
socket is bound first, as PX4 SITL binds 14580 and sends to 14540), ``udpin:HOST:PORT``,
``tcp:HOST:PORT`` (connect), ``tcpin:HOST:PORT`` (listen), and a serial device ``/dev/tty...,BAUD``.
Only the byte transport of pymavlink's ``mavfile`` is used; parsing and packing go through a
:class:`pymavlink.dialects.v20.common.MAVLink` owned by the link (MAVLink 2, sysid 1, compid 1),
so no global dialect setting of :mod:`pymavlink.mavutil` is touched.

A :class:`companion.base.security.LinkPolicy` (``set_policy``) adds MAVLink 2 signing (outgoing frames
signed; incoming ones without a valid signature dropped and counted as ``rejected_signature``,
except HEARTBEAT, RADIO_STATUS, ADSB_VEHICLE, COLLISION) and a sender allowlist
(``rejected_sender``); rejections are logged, rate-limited.
"""
from __future__ import annotations

import logging
import socket
from collections import Counter

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from companion.base.security import LinkPolicy, is_signature_rejection
from companion.base.mavio import LinkError, Tlog, WriteSink  # noqa: F401 (re-exported)

log = logging.getLogger(__name__)

SYSID, COMPID = 1, 1


def open_transport(spec: str, bind_port: int | None = None):
    """Open a pymavlink transport for ``spec``; returns (mavfile, is_datagram)."""
    try:
        if spec.startswith("udpout:"):
            conn = mavutil.mavudp(spec[7:], input=False, source_system=SYSID, source_component=COMPID)
            if bind_port is not None:
                conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                conn.port.bind(("0.0.0.0", int(bind_port)))
            return conn, True
        if spec.startswith("udpin:"):
            return mavutil.mavudp(spec[6:], input=True, source_system=SYSID, source_component=COMPID), True
        if spec.startswith("tcp:"):
            return mavutil.mavtcp(spec[4:], source_system=SYSID, source_component=COMPID, retries=10), False
        if spec.startswith("tcpin:"):
            return mavutil.mavtcpin(spec[6:], source_system=SYSID, source_component=COMPID), False
        if spec.startswith("/dev/") or spec.startswith("COM"):
            dev, _, baud = spec.partition(",")
            return mavutil.mavserial(dev, baud=int(baud or 57600), source_system=SYSID,
                                     source_component=COMPID), False
    except (OSError, ValueError) as err:
        raise LinkError(f"cannot open link {spec!r}: {err}") from None
    raise LinkError(f"unsupported connection string {spec!r} (udpout:, udpin:, tcp:, tcpin:, /dev/...,baud)")


class VehicleLink:
    """Bytes in -> messages out (with bad frames counted), messages in -> bytes out."""

    def __init__(self, name: str, spec: str, bind_port: int | None = None, profile: str = "onboard",
                 tlog: Tlog | None = None, transport=None, datagram: bool | None = None,
                 policy: LinkPolicy | None = None):
        self.name, self.spec, self.profile = name, spec, profile
        if transport is None:
            transport, dg = open_transport(spec, bind_port)
        else:
            dg = bool(datagram)
        self.conn = transport
        self.datagram = dg
        self.tlog = tlog
        self.mav = mavlink.MAVLink(WriteSink(self), srcSystem=SYSID, srcComponent=COMPID)
        self.mav.robust_parsing = True
        self.counters: Counter = Counter()
        self.policy: LinkPolicy | None = None
        if policy is not None:
            self.set_policy(policy)

    def set_policy(self, policy: LinkPolicy, link_id: int = 0) -> None:
        """MAVLink 2 signing and/or a sender allowlist on this link (see companion.base.security)."""
        policy.name = self.name
        self.policy = policy.attach(self.mav, link_id)

    def stats(self) -> dict:
        out = dict(self.counters)
        if self.policy is not None:
            out.update(self.policy.stats())
        return out

    # ------------------------------------------------------------------ I/O
    def fileno(self):
        fd = getattr(self.conn, "fd", None)
        if fd is None and hasattr(self.conn, "port") and hasattr(self.conn.port, "fileno"):
            try:
                fd = self.conn.port.fileno()
            except (OSError, ValueError):
                fd = None
        return fd

    def _write(self, buf: bytes) -> None:
        try:
            self.conn.write(buf)
        except (OSError, ValueError) as err:  # serial unplugged, TCP peer gone
            self.counters["write_errors"] += 1
            log.debug("%s: write failed: %s", self.name, err)
            return
        self.counters["tx_packets"] += 1
        if self.tlog is not None:
            self.tlog.write(buf)

    def send(self, msg) -> None:
        self.mav.send(msg)

    def read(self) -> list:
        """Read what is available and return the good messages; bad input is counted."""
        out = []
        for _ in range(64):
            try:
                data = self.conn.recv() if self.datagram else self.conn.recv(4096)
            except (OSError, ValueError) as err:
                self.counters["read_errors"] += 1
                log.debug("%s: read failed: %s", self.name, err)
                break
            if not data:
                break
            self.counters["rx_datagrams"] += 1
            out.extend(self.feed(data))
        return out

    def feed(self, data: bytes) -> list:
        if isinstance(data, str):
            data = data.encode("latin-1")
        self.counters["rx_bytes"] += len(data)
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception as err:  # pymavlink raises assorted errors on hostile input
            self.counters["bad_frames"] += 1
            log.debug("%s: parser error: %s", self.name, err)
            self._reset_parser()
            msgs = []
        if self.datagram and self.mav.buf_len() > 0:
            # A datagram carries whole frames; leftovers are a truncated frame.
            self.counters["truncated_frames"] += 1
            self._reset_parser()
        good = []
        pol = self.policy
        for m in msgs:
            if pol is not None and not pol.accept(m):
                if m.get_type() != "BAD_DATA":
                    self.counters["rejected_sender"] += 1
                    continue
                if is_signature_rejection(m):
                    self.counters["rejected_signature"] += 1
                    continue
            if m.get_type() == "BAD_DATA":
                reason = str(getattr(m, "reason", ""))
                key = "unknown_messages" if "unknown MAVLink message ID" in reason else "bad_frames"
                self.counters[key] += 1
                log.debug("%s: %s: %s", self.name, key, reason)
                continue
            if m.get_type().startswith("UNKNOWN"):
                self.counters["unknown_messages"] += 1
                log.debug("%s: unknown message id %s", self.name, m.get_msgId())
                continue
            self.counters["rx_packets"] += 1
            if self.tlog is not None:
                self.tlog.write(m.get_msgbuf())
            good.append(m)
        return good

    def _reset_parser(self) -> None:
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink.HEADER_LEN_V1 + 2

    def close(self) -> None:
        try:
            self.conn.close()
        except (OSError, AttributeError):
            pass
