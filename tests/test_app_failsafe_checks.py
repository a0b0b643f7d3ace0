"""The live companion's failsafe checks (companion.app.failsafe), pure: no sockets, no process."""
import math

import numpy as np
import pytest

from companion.app import failsafe
from companion.app.settings import Failsafe
from companion.core.model import NX, PHI, POS_IDX, THETA

FS = Failsafe(stale_s=0.1, hold_s=0.5, link_lost_s=1.0, max_position_error_m=5.0, max_tilt_deg=70.0)


def test_link_lost():
    assert not failsafe.link_lost(100.0, None, FS)  # nothing received yet: the connection's own timeout
    assert not failsafe.link_lost(100.0, 99.0, FS)  # exactly link_lost_s: not yet
    assert failsafe.link_lost(100.0, 98.9, FS)


def test_stale_and_hold():
    assert not failsafe.stale(100.0, 20.0, FS)
    assert failsafe.stale(100.1, 20.0, FS) and failsafe.stale(10.0, 150.0, FS)
    assert not failsafe.hold_expired(1499.0, 1000.0, FS)
    assert failsafe.hold_expired(1500.0, 1000.0, FS)


def test_offboard_lost():
    assert failsafe.offboard_lost(True, True) is failsafe.InFlight.OK
    assert failsafe.offboard_lost(False, True) is failsafe.InFlight.LEFT_OFFBOARD
    assert failsafe.offboard_lost(False, False) is failsafe.InFlight.LEFT_OFFBOARD  # the mode first
    assert failsafe.offboard_lost(True, False) is failsafe.InFlight.DISARMED


def _x(pos=(0.0, 0.0, 1.0), phi=0.0, theta=0.0):
    x = np.zeros(NX)
    x[POS_IDX] = pos
    x[PHI], x[THETA] = phi, theta
    return x


def test_estimate_fault_good_estimate():
    th = np.zeros(6)
    assert failsafe.estimate_fault(_x(), th, True, np.array([0.0, 0.0, 1.0]), FS) is None
    assert failsafe.estimate_fault(_x(), th, True, None, FS) is None  # no position measured yet


@pytest.mark.parametrize("where", ["state", "theta"])
def test_estimate_fault_non_finite(where):
    x, th = _x(), np.zeros(6)
    (x if where == "state" else th)[0] = math.nan
    assert failsafe.estimate_fault(x, th, True, None, FS) == "non-finite state or fault estimate"


def test_estimate_fault_diverged():
    assert failsafe.estimate_fault(_x(), np.zeros(6), False, None, FS) == "estimator diverged (covariance)"


def test_estimate_fault_far_from_the_measured_position():
    why = failsafe.estimate_fault(_x(pos=(6.0, 0.0, 1.0)), np.zeros(6), True, np.array([0.0, 0.0, 1.0]), FS)
    assert why == "estimate 6.0 m from the measured position"
    assert failsafe.estimate_fault(_x(pos=(4.9, 0.0, 1.0)), np.zeros(6), True, np.array([0.0, 0.0, 1.0]),
                                   FS) is None


@pytest.mark.parametrize("axis", ["phi", "theta"])
def test_estimate_fault_tilt(axis):
    big = {axis: math.radians(71.0)}
    assert failsafe.estimate_fault(_x(**big), np.zeros(6), True, None, FS) == "estimated tilt beyond 70 deg"
    ok = {axis: -math.radians(69.0)}
    assert failsafe.estimate_fault(_x(**ok), np.zeros(6), True, None, FS) is None


def test_on_signal():
    land, hold = FS, FS.model_copy(update={"on_signal": "hold"})
    assert failsafe.on_signal(True, True, False, land) is failsafe.OnSignal.LAND
    assert failsafe.on_signal(True, True, False, hold) is failsafe.OnSignal.HOLD
    assert failsafe.on_signal(False, True, False, land) is failsafe.OnSignal.DISARM
    assert failsafe.on_signal(False, True, True, land) is failsafe.OnSignal.STOP  # handed over already
    assert failsafe.on_signal(False, False, False, land) is failsafe.OnSignal.STOP
