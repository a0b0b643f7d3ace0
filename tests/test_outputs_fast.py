"""The setpoint's fast path: the controls and the frame the companion sends are what the numpy
curve and pymavlink's encoder give, bit for bit, on a plain link and on a signing one."""
import math
import random
import struct

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.app.link import Link
from companion.app.outputs import MotorOutput, thrust_to_control, thrust_to_control_list
from companion.app.settings import ThrustCurve
from companion.base.security import setup_signing
from tests.test_app_units import _Loop  # a datagram transport that keeps what is written


def _bits(v):
    return [struct.pack("<d", x) for x in v]


def test_controls_identical_to_the_numpy_curve():
    rng = random.Random(3)
    specials = [math.nan, math.inf, -math.inf, 0.0, -0.0, 1e-300, -1e-300, 1e300]
    for k in (0.0, 1e-10, 0.3, 0.65, 1.0):
        for lo, hi in ((0.0, 8.0), (0.2, 9.5), (1.0, 1.5)):
            curve = ThrustCurve(min_n=lo, max_n=hi, k=k)
            for _ in range(300):
                u = np.array([rng.choice(specials) if rng.random() < 0.15 else rng.uniform(-2, 12) for _ in range(6)])
                if rng.random() < 0.1:
                    u[:] = rng.choice((lo, hi, -0.0))
                want = thrust_to_control(u, curve)
                got = thrust_to_control_list(u, curve)
                assert _bits(got) == _bits(want), f"k={k} {lo}..{hi}: u {u.tolist()}: {got} != {want.tolist()}"
                assert _bits(thrust_to_control_list(list(u), curve)) == _bits(want)


def _link(signed=False):
    w = _Loop()
    link = Link(transport=w, sysid=1, compid=191)
    if signed:
        setup_signing(link.mav, bytes(range(32)), initial_timestamp=10**9)
    return link, w


def test_motor_frames_identical_to_pymavlinks_encoder():
    rng = random.Random(4)
    curve = ThrustCurve(min_n=0.1, max_n=8.5, k=0.4)
    fast, wf = _link()
    ref_mav = mavlink.MAVLink(None, 1, 191)
    out = MotorOutput(fast, (1, 1), curve, 6)
    for i in range(700):
        u = np.array([rng.uniform(-1, 10) for _ in range(6)])
        c = out.send(u)
        want = ref_mav.set_actuator_control_target_encode(0, 0, 1, 1, [float(v) for v in thrust_to_control(u, curve)]
                                                          + [0.0, 0.0]).pack(ref_mav)
        ref_mav.seq = (ref_mav.seq + 1) % 256
        assert wf.buf[-1] == want, f"step {i}: {wf.buf[-1].hex()} != {want.hex()}"
        assert len(c) == 8
    assert fast.mav.seq == ref_mav.seq and fast.mav.total_packets_sent == 700
    assert fast.counters["tx_packets"] == 700


def test_signing_link_sends_through_pymavlink_signed():
    link, w = _link(signed=True)
    MotorOutput(link, (1, 1), ThrustCurve(), 6).send(np.full(6, 4.0))
    (frame,) = w.buf
    assert frame[0] == 0xFD and frame[2] & mavlink.MAVLINK_IFLAG_SIGNED, frame.hex()
