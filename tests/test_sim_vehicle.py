"""Pure state machine, scheduler, params and setpoint tests for sim_bridge (no sockets)."""
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink


from companion.base.config import load
from sim_bridge import control as ctl
from companion.base import px4 as pm
from sim_bridge.params import MAV_PARAM_TYPE_INT32, ParamStore, float_to_wire, wire_to_value
from sim_bridge.streams import StreamScheduler
from sim_bridge.vehicle import ACCEPTED, DENIED, TEMPORARILY_REJECTED, Output, Vehicle

S = 1_000_000  # one second in microseconds


def test_custom_mode_encoding_matches_px4():
    assert pm.custom_mode(pm.Main.OFFBOARD) == 393216
    assert pm.custom_mode(pm.Main.AUTO, pm.AutoSub.LAND) == (4 << 16) | (6 << 24)
    assert pm.decode_custom_mode(pm.custom_mode(4, 3)) == (4, 3)
    assert pm.base_mode(False) == 1 and pm.base_mode(True) == 129


def test_boot_state_is_hold_disarmed_standby():
    v = Vehicle()
    assert (v.main, v.sub, v.armed) == (pm.Main.AUTO, pm.AutoSub.LOITER, False)
    assert v.system_status == mavlink.MAV_STATE_STANDBY and v.output() is Output.OFF


def test_offboard_entry_as_px4():
    """PX4 v1.15.4 (measured): OFFBOARD is accepted while disarmed, without setpoints, and the
    vehicle is then not armable (UNINIT); armed, OFFBOARD needs a setpoint younger than
    COM_OF_LOSS_T (0.9 s old accepted, 1.3 s refused)."""
    v = Vehicle()
    assert v.set_mode(0, 1, 6, 0) == ACCEPTED and v.custom_mode == 393216
    v.update(10_000, on_ground=True)
    assert v.system_status == mavlink.MAV_STATE_UNINIT and v.arm(10_000, True) == TEMPORARILY_REJECTED
    v.update(5 * S, on_ground=True)
    assert v.main == pm.Main.OFFBOARD  # disarmed: no offboard-loss failsafe
    v.on_setpoint(5 * S)
    v.update(5 * S, on_ground=True)
    assert v.system_status == mavlink.MAV_STATE_STANDBY and v.arm(5 * S, True) == ACCEPTED
    assert v.set_mode(5 * S, 1, 4, 3) == ACCEPTED  # Hold, armed
    assert v.set_mode(int(5.9 * S), 1, 6, 0) == ACCEPTED  # 0.9 s old
    assert v.set_mode(int(5.9 * S), 1, 4, 3) == ACCEPTED
    assert v.set_mode(int(6.3 * S), 1, 6, 0) == TEMPORARILY_REJECTED  # 1.3 s old


def test_arming_in_offboard_needs_setpoints_and_disarm_in_air_is_refused():
    v = Vehicle()
    v.on_setpoint(0)
    assert v.set_mode(0, 1, 6, 0) == ACCEPTED
    assert v.arm(int(1.1 * S), True) == TEMPORARILY_REJECTED  # older than COM_OF_LOSS_T
    v.on_setpoint(S)
    assert v.arm(S, True) == ACCEPTED and v.system_status == mavlink.MAV_STATE_ACTIVE
    v.update(S + 10_000, on_ground=False)
    assert v.arm(S + 10_000, False) == TEMPORARILY_REJECTED
    assert v.arm(S + 10_000, False, force=True) == ACCEPTED


def test_rc_modes_refused_and_bad_numbers_denied():
    v = Vehicle()
    assert v.set_mode(0, 1, pm.Main.POSCTL, 0) == TEMPORARILY_REJECTED
    assert v.set_mode(0, 1, 42, 0) == DENIED
    assert v.set_mode(0, 0, 6, 0) == DENIED  # custom mode flag missing
    assert v.set_mode(0, 1, 4, 6) == ACCEPTED and v.mode_name == "AUTO.LAND"


def _flying_offboard(params=None):
    v = Vehicle(ParamStore(params))
    v.on_setpoint(0)
    v.set_mode(0, 1, 6, 0)
    v.arm(0, True)
    v.update(10_000, on_ground=False)
    return v


@pytest.mark.parametrize("act,mode,armed", [(4, "AUTO.LAND", True), (5, "AUTO.LOITER", True),
                                            (0, "POSCTL", True), (7, "AUTO.LOITER", False),
                                            (3, "AUTO.RTL", True)])
def test_offboard_loss_applies_com_obl_rc_act(act, mode, armed):
    v = _flying_offboard({"COM_OBL_RC_ACT": act})
    v.update(int(0.99 * S), on_ground=False)
    assert v.main == pm.Main.OFFBOARD
    v.update(int(1.01 * S), on_ground=False)
    assert (v.mode_name, v.armed) == (mode, armed)
    if armed:
        assert v.system_status == mavlink.MAV_STATE_CRITICAL


def test_failsafe_land_disarms_after_com_disarm_land():
    v = _flying_offboard({"COM_OF_LOSS_T": 0.5, "COM_OBL_RC_ACT": 4})
    v.update(int(0.6 * S), on_ground=False)
    assert v.output() is Output.LAND and v.landed_state == 4
    v.update(3 * S, on_ground=True)
    assert v.armed
    v.update(int(5.01 * S), on_ground=True)
    assert not v.armed and v.system_status == mavlink.MAV_STATE_STANDBY


def test_preflight_disarm_when_never_taken_off():
    v = Vehicle()
    assert v.arm(0, True) == ACCEPTED and v.output() is Output.IDLE
    v.update(9 * S, on_ground=True)
    assert v.armed
    v.update(10 * S, on_ground=True)
    assert not v.armed


def test_scheduler_default_rates_and_interval_change():
    s = StreamScheduler("onboard")
    counts = {}
    for k in range(100):  # 1 s at 100 Hz
        for name in s.due(k * 10_000):
            counts[name] = counts.get(name, 0) + 1
    assert counts["ATTITUDE"] == 100 and counts["LOCAL_POSITION_NED"] in (30, 31)
    assert counts["HEARTBEAT"] == 1 and counts["SYS_STATUS"] == 5
    assert s.set_interval(30, 50_000, 1_000_000)
    n = sum("ATTITUDE" in s.due(1_000_000 + k * 10_000) for k in range(100))
    assert n == 20
    assert s.set_interval(30, -1) and s.get_interval_us(30) == -1
    assert s.set_interval(30, 0) and s.get_interval_us(30) == 10_000
    assert not s.set_interval(9999, 1000)


def test_int_params_are_bytewise_on_the_wire():
    ps = ParamStore({"COM_OBL_RC_ACT": 4})  # PX4's default is 0, the same bytes in either encoding
    name, val, ptype, count, idx = ps.wire("COM_OBL_RC_ACT")
    assert ptype == MAV_PARAM_TYPE_INT32 and wire_to_value(val, ptype) == 4
    assert ps.set_from_wire("COM_OBL_RC_ACT", float_to_wire(5, MAV_PARAM_TYPE_INT32), MAV_PARAM_TYPE_INT32)
    assert ps["COM_OBL_RC_ACT"] == 5
    assert not ps.set("COM_OF_LOSS_T", float("nan")) and not ps.set("COM_OBL_RC_ACT", 9)
    assert not ps.set("NO_SUCH", 1.0)


def test_thrust_curve_default_linear_to_8n():
    ps = ParamStore()
    assert np.allclose(ctl.thrust_curve(np.array([0.0, 0.5, 1.0]), ps), [0.0, 4.0, 8.0])
    ps.set("THR_MDL_FAC", 1.0)
    assert np.isclose(ctl.thrust_curve(np.array(0.5), ps), 2.0)


@pytest.mark.parametrize("controls", [[float("nan")] + [0.5] * 5, [1.2] + [0.5] * 5, [-0.1] * 6,
                                      [float("inf")] * 6])
def test_bad_actuator_setpoints_rejected(controls):
    with pytest.raises(ctl.SetpointError):
        ctl.parse_actuator_target(0, controls + [0, 0], 6)


def test_bad_attitude_setpoints_rejected():
    with pytest.raises(ctl.SetpointError):
        ctl.parse_attitude_target(128, [1, 0, 0, 0], [float("nan"), 0, 0], 0.5)
    with pytest.raises(ctl.SetpointError):
        ctl.parse_attitude_target(128, [1, 0, 0, 0], [0, 0, 0], 1.5)
    with pytest.raises(ctl.SetpointError):
        ctl.parse_attitude_target(128, [1, 0, 0, 0], [0, 0, 50.0], 0.5)
    sp = ctl.parse_attitude_target(128, [1, 0, 0, 0], [0.1, 0.2, 0.3], 0.5)
    assert np.allclose(sp.rates_frd, [0.1, 0.2, 0.3]) and sp.euler_frd is None


def test_allocation_gives_hover_and_rate_controller_torques_the_right_way():
    veh = load("vehicle")
    fc = ctl.FlightController(veh, ParamStore())
    W = veh.mass_kg * veh.gravity_mps2
    u = fc.allocate(W, np.zeros(3))
    assert np.allclose(u, W / 6) and np.isclose(fc.A @ u, [W, 0, 0, 0]).all()
    X = np.zeros(12)
    # positive FRD roll rate request -> positive roll torque (roll is the same in FLU)
    sp = ctl.parse_attitude_target(128, [1, 0, 0, 0], [1.0, 0.0, 0.0], W / 48)
    tau = fc.A @ fc.from_attitude(X, sp)
    assert tau[1] > 0 and abs(tau[2]) < 1e-9
    # positive FRD pitch rate (nose up) is negative pitch rate about FLU y
    sp = ctl.parse_attitude_target(128, [1, 0, 0, 0], [0.0, 1.0, 0.0], W / 48)
    assert (fc.A @ fc.from_attitude(X, sp))[2] < 0
