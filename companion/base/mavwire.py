"""A fast path through MAVLink for the few messages a control step reads and writes.

pymavlink's pure-Python parser goes through several layers per frame (``parse_char``, the
framing, ``decode``, a checksum object, copies of the buffer); on a board a telemetry datagram
costs tens of microseconds there before the step can start. :class:`FrameParser` frames the
bytes itself and decodes the message types it was given (by default the ones the loop reads, see
:data:`FAST_TYPES`) in one ``struct`` call, with the checksum computed in C (:func:`crc16_mcrf4xx`);
every other frame, and every frame of those types that fails a check (checksum, flags, length,
signature), goes to pymavlink's own parser, byte for byte, so its messages, its ``BAD_DATA`` and
its error texts are what they always were. The messages made here are pymavlink's own message
objects with the same fields, header, buffer and signature state as pymavlink's ``decode``
gives them, and the parser's counters (``total_packets_received``, ``total_bytes_received``,
the signing counters and stream timestamps) move as pymavlink moves them.

A frame is framed as pymavlink frames it: a MAVLink 2 frame (0xFD) is 10 header bytes, the
payload, 2 checksum bytes and, with the signed flag, a 13-byte signature; a MAVLink 1 frame
(0xFE) 6 header bytes, the payload and the checksum. The checksum is CRC-16/MCRF4XX over the
frame after the magic byte, then the message type's CRC_EXTRA. A payload shorter than the type's
(MAVLink 2 drops trailing zeros, a MAVLink 1 frame has no extension fields) is padded with zeros,
a longer one cut, as pymavlink does. On a signed link a signed frame's signature is checked by
the link's own ``check_signature`` (the one :func:`companion.base.security.setup_signing`
installs) and an unsigned one is left to pymavlink's unsigned-message callback.

:class:`FrameEncoder` writes the setpoint a step sends the same way: the frame pymavlink's
``msg.pack(mav)`` makes, byte for byte (MAVLink 2, trailing zeros of the payload dropped, the
link's sequence number and ids), without making a message object; a signing link is left to
pymavlink (``pack`` returns None).
"""
from __future__ import annotations

import binascii
import struct

from pymavlink.dialects.v20 import common as mavlink

#: the message types a control step reads: ATTITUDE triggers a step, LOCAL_POSITION_NED comes
#: every other step, HEARTBEAT keeps the autopilot's mode and arming state
FAST_TYPES = ("ATTITUDE", "LOCAL_POSITION_NED", "HEARTBEAT")

MAGIC_V1, MAGIC_V2 = mavlink.PROTOCOL_MARKER_V1, mavlink.PROTOCOL_MARKER_V2
IFLAG_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
SIG_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN

# CRC-16/MCRF4XX is the bit-reflected CRC-16/CCITT (polynomial 0x1021): computed on bit-reversed
# bytes by binascii.crc_hqx (the unreflected one, in C) with the initial value and result reversed
_REV8 = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))


def _rev16(v: int) -> int:
    return (_REV8[v & 0xFF] << 8) | _REV8[v >> 8]


def crc16_mcrf4xx(data: bytes, crc: int = 0xFFFF) -> int:
    """MAVLink's checksum (CRC-16/MCRF4XX, pymavlink's ``x25crc``) of ``data``, continuing ``crc``."""
    return _rev16(binascii.crc_hqx(bytes(data).translate(_REV8), _rev16(crc)))


class _Spec:
    __slots__ = ("cls", "unpack", "size", "crc_extra", "order", "msgid")

    def __init__(self, cls):
        if sum(cls.lengths) != len(cls.lengths) or any(t.startswith("char") for t in cls.fieldtypes):
            raise ValueError(f"{cls.msgname}: the fast parser decodes messages without arrays or text only")
        self.cls, self.msgid = cls, cls.id
        self.unpack, self.size, self.crc_extra = cls.unpacker.unpack, cls.unpacker.size, cls.crc_extra
        self.order = None if list(cls.orders) == list(range(len(cls.orders))) else tuple(cls.orders)


class FrameEncoder:
    """Frames of one message type (``name``, without arrays of text) as pymavlink packs them."""

    def __init__(self, name: str):
        cls = {c.msgname: c for c in mavlink.mavlink_map.values()}.get(name)
        if cls is None:
            raise ValueError(f"unknown MAVLink message type {name!r} for the frame encoder")
        self.msgid, self._pack = cls.id, cls.unpacker.pack
        self._id = bytes((cls.id & 0xFF, (cls.id >> 8) & 0xFF, cls.id >> 16))
        self._extra = bytes((cls.crc_extra,)).translate(_REV8)

    def pack(self, mav, *fields) -> bytes | None:
        """The frame of ``fields`` (in the wire order of the type's ``unpacker``) for the link
        ``mav`` (its ``seq``, ``srcSystem``, ``srcComponent``), or None when ``mav`` signs."""
        if mav.signing.sign_outgoing:
            return None
        payload = self._pack(*fields)
        body = payload.rstrip(b"\0") or payload[:1]  # MAVLink 2 drops trailing zeros, keeps one byte
        head = bytes((len(body), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent)) + self._id + body
        crc = _rev16(binascii.crc_hqx(self._extra, binascii.crc_hqx(head.translate(_REV8), 0xFFFF)))
        return b"\xfd" + head + crc.to_bytes(2, "little")


class FrameParser:
    """Bytes -> pymavlink messages through ``mav`` (a :class:`pymavlink.dialects.v20.common.MAVLink`),
    the ``types`` (message names) decoded here, everything else by ``mav.parse_buffer``.

    ``parse(data)`` returns the messages of ``data`` in order, as ``mav.parse_buffer`` would
    (robust parsing: a bad frame is a ``BAD_DATA`` message in its place). A partial frame at the
    end is kept in pymavlink's buffer and framed again with the next bytes (a byte stream split
    mid-frame). An exception pymavlink raises on one
    frame becomes a ``BAD_DATA`` of that frame (``reason``: the error) and the parser is reset,
    so the frames before and after it are kept. ``fast`` and ``handed``: frames decoded here and
    frames handed to pymavlink."""

    def __init__(self, mav, types=FAST_TYPES):
        self.mav = mav
        by_name = {cls.msgname: cls for cls in mavlink.mavlink_map.values()}
        unknown = [t for t in types if t not in by_name]
        if unknown:
            raise ValueError(f"unknown MAVLink message type(s) {unknown} for the fast parser")
        self._specs = {s.msgid: s for s in (_Spec(by_name[t]) for t in types)}
        self._extra = {i: bytes((s.crc_extra,)).translate(_REV8) for i, s in self._specs.items()}
        self.fast = 0
        self.handed = 0

    def parse(self, data: bytes) -> list:
        mav = self.mav
        if mav.buf_len() > 0:
            # a byte stream split mid-frame: pymavlink holds the frame's start (from a magic byte:
            # it drops bad bytes as it reads them); framed again here with what follows (its bytes
            # were counted when they came)
            pending = bytes(mav.buf[mav.buf_index:])
            mav.buf, mav.buf_index = bytearray(), 0
            mav.total_bytes_received -= len(pending)
            data = pending + bytes(data)
        out: list = []
        n, i = len(data), 0
        specs = self._specs
        while i < n:
            magic = data[i]
            if magic == MAGIC_V2:
                if i + 10 > n:
                    break
                mlen, flags = data[i + 1], data[i + 2]
                msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
                end = i + 12 + mlen + (SIG_LEN if flags & IFLAG_SIGNED else 0)
                hl = 10
            elif magic == MAGIC_V1:
                if i + 6 > n:
                    break
                mlen, flags, msgid = data[i + 1], 0, data[i + 5]
                end = i + 8 + mlen
                hl = 6
            else:
                break  # not at a frame: pymavlink resynchronises and reports the bad bytes
            if end > n:
                break
            spec = specs.get(msgid)
            m = None if spec is None else self._decode(data, i, end, hl, mlen, flags, spec)
            if m is None:
                out.extend(self._hand(data[i:end]))
            else:
                out.append(m)
            i = end
        if i < n:
            out.extend(self._hand(data[i:] if i else data))
        return out

    def _hand(self, chunk) -> list:
        """pymavlink's parser on ``chunk`` (whole frames, or the rest of the input)."""
        self.handed += 1
        mav = self.mav
        try:
            return mav.parse_buffer(chunk) or []
        except Exception as err:  # noqa: BLE001 - pymavlink raises assorted errors on hostile input
            mav.buf, mav.buf_index = bytearray(), 0
            mav.expected_length = mavlink.HEADER_LEN_V1 + 2
            mav.total_receive_errors += 1
            return [mavlink.MAVLink_bad_data(bytearray(chunk), f"parser error: {err!r}")]

    def _decode(self, data: bytes, i: int, end: int, hl: int, mlen: int, flags: int, spec: _Spec):
        """The message of the frame data[i:end], or None to leave the frame to pymavlink (whatever
        is wrong with it: pymavlink then says what)."""
        if flags & ~IFLAG_SIGNED:
            return None
        sig = SIG_LEN if flags & IFLAG_SIGNED else 0
        c = end - sig - 2  # the checksum's offset
        crc = data[c] | (data[c + 1] << 8)
        rev = binascii.crc_hqx(data[i + 1:c].translate(_REV8), 0xFFFF)
        if _rev16(binascii.crc_hqx(self._extra[spec.msgid], rev)) != crc:
            return None
        mav = self.mav
        sg = mav.signing
        if sig:
            sg.sig_count += 1
        msgbuf = bytearray(data[i:end])
        if hl == 10:
            seq, src, comp = data[i + 4], data[i + 5], data[i + 6]
        else:
            seq, src, comp = data[i + 2], data[i + 3], data[i + 4]
        sig_ok = False
        if sg.secret_key is not None:  # as pymavlink's decode: the signature, then the callback
            accept = False
            if sig:
                sig_ok = accept = mav.check_signature(msgbuf, src, comp)
                if sig_ok:
                    sg.goodsig_count += 1
                else:
                    sg.badsig_count += 1
                if not accept and sg.allow_unsigned_callback is not None:
                    accept = sg.allow_unsigned_callback(mav, spec.msgid)
                    if accept:
                        sg.unsigned_count += 1
                    else:
                        sg.reject_count += 1
            elif sg.allow_unsigned_callback is not None:
                accept = sg.allow_unsigned_callback(mav, spec.msgid)
                if accept:
                    sg.unsigned_count += 1
                else:
                    sg.reject_count += 1
            if not accept:
                mav.total_receive_errors += 1
                return self._counted(mavlink.MAVLink_bad_data(msgbuf, "Invalid signature"), end - i)
        size = spec.size
        if mlen >= size:
            t = spec.unpack(data[i + hl:i + hl + size])
        else:
            t = spec.unpack(data[i + hl:i + hl + mlen] + bytes(size - mlen))
        if spec.order is not None:
            t = [t[o] for o in spec.order]
        m = spec.cls(*t)
        m._signed = sig_ok
        if sig_ok:
            m._link_id = msgbuf[-13]
        m._msgbuf = msgbuf
        m._payload = msgbuf[6:-(2 + sig)]  # (pymavlink's slice, also for MAVLink 2)
        m._crc = crc
        m._header = mavlink.MAVLink_header(spec.msgid, flags, data[i + 3] if hl == 10 else 0, mlen, seq, src, comp)
        self.fast += 1
        return self._counted(m, end - i)

    def _counted(self, m, nbytes: int):
        mav = self.mav
        mav.total_bytes_received += nbytes
        mav.total_packets_received += 1
        return m


__all__ = ["FrameParser", "FrameEncoder", "FAST_TYPES", "crc16_mcrf4xx"]
