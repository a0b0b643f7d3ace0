"""Frame conversions: known attitudes and rates in FRD/NED map to the expected core values and back."""
import math

import numpy as np
import pytest

from companion.core import frames as fr


def test_position_ned_to_core():
    assert np.allclose(fr.ned_to_core([1.0, 2.0, -3.0]), [1.0, -2.0, 3.0])
    assert np.allclose(fr.core_to_ned(fr.ned_to_core([4, 5, 6])), [4, 5, 6])


def test_known_attitude():
    # nose up 10 deg in PX4 is core theta = -10 deg (FLU: positive pitch is nose down)
    assert fr.frd_euler_to_core(0.1, math.radians(10), 0.5) == (0.1, -math.radians(10), -0.5)


@pytest.mark.parametrize("seed", range(5))
def test_rates_round_trip(seed):
    r = np.random.default_rng(seed)
    phi, th = r.uniform(-1, 1, 2)
    rates = r.normal(size=3)
    back = fr.euler_to_body_rates(phi, th, *fr.body_to_euler_rates(phi, th, *rates))
    assert np.allclose(back, rates)


def test_pure_yaw_rate_frd_to_core():
    # level vehicle yawing clockwise seen from above at 1 rad/s (FRD r = +1) -> core psid = -1
    y = fr.measurement_from_px4(0, 0, 0, 0, 0, 1.0, [0, 0, -2])
    assert np.isclose(y[5], -1.0) and np.isclose(y[8], 2.0)


def test_state_round_trip_through_px4():
    X = np.array([0.2, 0.3, -0.1, 0.4, 1.0, -0.2, 1, 2, 3, 4, 5, 6.0])
    rep = fr.px4_from_state(X)
    y = fr.measurement_from_px4(rep["roll"], rep["pitch"], rep["yaw"], rep["rollspeed"],
                                rep["pitchspeed"], rep["yawspeed"], rep["pos_ned"])
    assert np.allclose(y, X[[0, 1, 2, 3, 4, 5, 6, 8, 10]])
    assert np.allclose(fr.ned_to_core(rep["vel_ned"]), X[[7, 9, 11]])


def test_quaternion_round_trip():
    e = (0.3, -0.2, 2.5)
    assert np.allclose(fr.quaternion_to_euler(fr.euler_to_quaternion(*e)), e)


def test_singular_pitch_stays_finite():
    assert all(math.isfinite(v) for v in fr.body_to_euler_rates(0.0, math.pi / 2, 1, 1, 1))
