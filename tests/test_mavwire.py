"""companion.base.mavwire: the fast parser gives what pymavlink's own parser gives, message for
message and counter for counter, on clean, corrupted, split, signed and hostile byte streams."""
import os
import random
import struct

import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.base.mavwire import FAST_TYPES, FrameParser, crc16_mcrf4xx
from companion.base.security import setup_signing
from sim_bridge.fuzz import FuzzGenerator

KEY = bytes(range(32))


def _rx(signed: bool = False):
    m = mavlink.MAVLink(None)
    m.robust_parsing = True
    guard = setup_signing(m, KEY, sign_outgoing=False, initial_timestamp=10**9) if signed else None
    return m, guard


def _tx(v1: bool = False, signed: bool = False, src: int = 1):
    m = mavlink.MAVLink(None, src, 1)
    if v1:
        m.WIRE_PROTOCOL_VERSION = "1.0"
    if signed:
        setup_signing(m, KEY, sign_outgoing=True, initial_timestamp=10**9 + 5)
    return m


def _frames(rng: random.Random, tx) -> bytes:
    """A random telemetry frame: mostly the fast types, with others among them."""
    r = rng.random
    f = lambda: struct.unpack("<f", struct.pack("<f", (r() - 0.5) * 10 ** rng.randint(-3, 6)))[0]
    k = rng.randrange(7)
    ms = rng.randrange(2 ** 32)
    if k <= 1:
        msg = tx.attitude_encode(ms, f(), f(), f(), f(), f(), f())
    elif k == 2:
        msg = tx.local_position_ned_encode(ms, f(), f(), f(), f(), f(), f())
    elif k == 3:
        msg = tx.heartbeat_encode(rng.randrange(40), rng.randrange(20), rng.randrange(256), rng.randrange(2 ** 32),
                                  rng.randrange(9))
    elif k == 4:
        msg = tx.statustext_encode(rng.randrange(8), bytes(rng.randrange(32, 127) for _ in range(rng.randrange(51))))
    elif k == 5:
        msg = tx.command_ack_encode(rng.randrange(65536), rng.randrange(10))
    else:
        msg = tx.sys_status_encode(*(rng.randrange(2 ** 16) for _ in range(3)), 1, 2, 3, 4, 5, 6, 7, 8, 9, 10)
    buf = msg.pack(tx)
    tx.seq = (tx.seq + 1) % 256
    return bytes(buf)


def _corrupt(rng: random.Random, d: bytes) -> bytes:
    b = bytearray(d)
    k = rng.randrange(6)
    if k == 0 and b:  # a flipped bit
        i = rng.randrange(len(b))
        b[i] ^= 1 << rng.randrange(8)
    elif k == 1 and b:  # truncated
        b = b[:rng.randrange(len(b))]
    elif k == 2:  # garbage inserted
        i = rng.randrange(len(b) + 1)
        b[i:i] = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 12)))
    elif k == 3 and len(b) > 2:  # the length byte
        b[1] = rng.randrange(256)
    elif k == 4 and len(b) > 2:  # the incompat flags (MAVLink 2)
        b[2] = rng.randrange(256)
    else:  # a stray magic byte
        b.insert(rng.randrange(len(b) + 1), rng.choice((0xFD, 0xFE)))
    return bytes(b)


def _key(m):
    """Everything a message carries, NaN-safe (repr)."""
    if m.get_type() == "BAD_DATA":
        return ("BAD_DATA", bytes(m.data), str(m.reason))
    h = m.get_header()
    return (m.get_type(), repr(m.to_dict()), bytes(m.get_msgbuf()), m.get_payload(), m.get_crc(),
            m.get_signed(), m.get_link_id(), h.msgId, h.incompat_flags, h.compat_flags, h.mlen, h.seq,
            h.srcSystem, h.srcComponent)


def _state(mav, guard=None):
    sg = mav.signing
    return (mav.total_packets_received, mav.total_bytes_received, mav.total_receive_errors, mav.buf_len(),
            bytes(mav.buf[mav.buf_index:]), sg.sig_count, sg.goodsig_count, sg.badsig_count, sg.unsigned_count,
            sg.reject_count, sg.timestamp, dict(sg.stream_timestamps),
            dict(guard.counters) if guard is not None else None)


def _compare(chunks, signed=False):
    ref, g_ref = _rx(signed)
    fast_mav, g_fast = _rx(signed)
    fp = FrameParser(fast_mav)
    for i, c in enumerate(chunks):
        want = [_key(m) for m in (ref.parse_buffer(c) or [])]
        got = [_key(m) for m in fp.parse(c)]
        assert got == want, f"chunk {i} ({c.hex()}): fast parser {got} != pymavlink {want}"
        assert _state(fast_mav, g_fast) == _state(ref, g_ref), f"parser state after chunk {i} ({c.hex()})"
    return fp


def test_crc_is_pymavlinks():
    rng = random.Random(1)
    for n in list(range(40)) + [255, 280]:
        d = bytes(rng.randrange(256) for _ in range(n))
        assert crc16_mcrf4xx(d) == mavlink.x25crc(d).crc, d.hex()
        start = rng.randrange(65536)
        c = mavlink.x25crc()
        c.crc = start
        c.accumulate(d)
        assert crc16_mcrf4xx(d, start) == c.crc


@pytest.mark.parametrize("v1", [False, True])
def test_clean_datagrams_decoded_here_and_identical(v1):
    rng = random.Random(2 + v1)
    tx = _tx(v1)
    chunks = [b"".join(_frames(rng, tx) for _ in range(rng.randint(1, 4))) for _ in range(1500)]
    fp = _compare(chunks)
    assert fp.fast > 1500 and fp.handed > 200  # both paths taken


@pytest.mark.parametrize("seed", range(4))
def test_corrupted_datagrams_identical(seed):
    rng = random.Random(10 + seed)
    txs = [_tx(False), _tx(True)]
    chunks = []
    for _ in range(2000):
        d = b"".join(_frames(rng, rng.choice(txs)) for _ in range(rng.randint(1, 3)))
        chunks.append(_corrupt(rng, d) if rng.random() < 0.5 else d)
    _compare(chunks)


def test_random_bytes_and_fuzzer_frames_identical():
    rng = random.Random(5)
    g = FuzzGenerator(7)
    chunks = [d for _, d in g.frames(3000)]
    chunks += [os.urandom(rng.randrange(1, 80)) for _ in range(500)]
    chunks += [bytes([0xFD]) + os.urandom(rng.randrange(0, 60)) for _ in range(500)]
    chunks += [bytes([0xFE]) + os.urandom(rng.randrange(0, 60)) for _ in range(500)]
    rng.shuffle(chunks)
    _compare(chunks)


def test_byte_stream_split_anywhere_identical():
    """A serial link: frames split across reads at random points (pymavlink holds the partial frame)."""
    rng = random.Random(6)
    tx = _tx()
    stream = b"".join(_corrupt(rng, f) if rng.random() < 0.1 else f for f in (_frames(rng, tx) for _ in range(3000)))
    chunks, i = [], 0
    while i < len(stream):
        n = rng.choice((1, 3, 17, 40, 64, 200))
        chunks.append(stream[i:i + n])
        i += n
    fp = _compare(chunks)
    assert fp.fast > 100


def test_signed_link_identical_with_replays_forgeries_and_unsigned():
    rng = random.Random(8)
    signed_tx, unsigned_tx = _tx(signed=True), _tx()
    other = _tx(signed=True, src=7)
    chunks = []
    for _ in range(2500):
        k = rng.random()
        d = _frames(rng, unsigned_tx if k < 0.2 else (other if k < 0.3 else signed_tx))
        if chunks and rng.random() < 0.05:
            d = chunks[rng.randrange(len(chunks))]  # a replay
        elif rng.random() < 0.05:
            b = bytearray(d)
            b[-1 - rng.randrange(6)] ^= 0x40  # a forged signature
            d = bytes(b)
        elif rng.random() < 0.1:
            d = _corrupt(rng, d)
        chunks.append(d)
    fp = _compare(chunks, signed=True)
    assert fp.fast > 500


def test_signed_frames_on_an_unsigned_link_counted_as_pymavlink_counts_them():
    rng = random.Random(9)
    tx = _tx(signed=True)
    _compare([_frames(rng, tx) for _ in range(300)])


def test_messages_are_pymavlinks_types():
    tx = _tx()
    fp = FrameParser(_rx()[0])
    (m,) = fp.parse(tx.attitude_encode(5, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6).pack(tx))
    assert isinstance(m, mavlink.MAVLink_attitude_message) and m.time_boot_ms == 5 and fp.fast == 1
    assert set(FAST_TYPES) >= {"ATTITUDE", "LOCAL_POSITION_NED"}


def test_types_with_arrays_or_text_refused_by_name():
    with pytest.raises(ValueError, match="STATUSTEXT"):
        FrameParser(_rx()[0], ("STATUSTEXT",))
    with pytest.raises(ValueError, match="NOT_A_MESSAGE"):
        FrameParser(_rx()[0], ("ATTITUDE", "NOT_A_MESSAGE"))


def test_encoder_frames_are_pymavlinks_bytes():
    """SET_ACTUATOR_CONTROL_TARGET from FrameEncoder: the bytes pymavlink packs, through every
    sequence number, with zero tails (MAVLink 2 drops trailing zeros) and odd values."""
    from companion.base.mavwire import FrameEncoder

    enc = FrameEncoder("SET_ACTUATOR_CONTROL_TARGET")
    rng = random.Random(12)
    a, b = mavlink.MAVLink(None, 3, 191), mavlink.MAVLink(None, 3, 191)
    specials = [0.0, -0.0, 1.0, float("nan"), float("inf"), 1e-45, 3.4e38]
    for i in range(600):
        n = rng.randrange(9)
        c = [rng.choice(specials) if rng.random() < 0.2 else rng.random() for _ in range(n)] + [0.0] * (8 - n)
        tgt = (rng.randrange(256), rng.randrange(256)) if i % 3 else (0, 0)
        want = a.set_actuator_control_target_encode(0, 0, tgt[0], tgt[1], c).pack(a)
        got = enc.pack(b, 0, *c, 0, tgt[0], tgt[1])
        assert got == want, f"controls {c} target {tgt}: {got.hex()} != {want.hex()}"
        a.seq = b.seq = (a.seq + 1) % 256
        (m,) = FrameParser(_rx()[0], ("ATTITUDE",)).parse(got)  # and pymavlink reads it back
        assert m.get_type() == "SET_ACTUATOR_CONTROL_TARGET"


def test_encoder_leaves_a_signing_link_to_pymavlink():
    from companion.base.mavwire import FrameEncoder

    assert FrameEncoder("SET_ACTUATOR_CONTROL_TARGET").pack(_tx(signed=True), 0, *[0.5] * 8, 0, 1, 1) is None
    with pytest.raises(ValueError, match="NOPE"):
        FrameEncoder("NOPE")
