"""Acceptance with a real MAVSDK client (the native ``mavsdk`` package, in-process)."""
import time

import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.offboard import ActuatorControl, ActuatorControlGroup, Offboard  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, LandedState, Telemetry  # noqa: E402

from companion.base.net import free_udp_port  # noqa: E402
from sim_bridge.pilot import HOVER_CONTROL  # noqa: E402
from tests.harness.sim import SimThread  # noqa: E402


WAIT_S = 30.0  # generous: the machine may be loaded; every wait ends as soon as its condition holds


def _wait(pred, timeout, what):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def test_mavsdk_discovers_arms_flies_offboard_and_sees_failsafe():
    port = free_udp_port()
    with SimThread(f"udpout:127.0.0.1:{port}", clock="realtime") as st:
        m = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        try:
            m.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = m.first_autopilot(WAIT_S)
            assert system is not None, "no autopilot discovered"
            assert system.autopilot_type().name == "PX4"
            assert system.vehicle_type().name == "MULTICOPTER"  # MAVSDK folds MAV_TYPE_HEXAROTOR into this
            tel, act, off = Telemetry(system), Action(system), Offboard(system)
            _wait(lambda: tel.health_all_ok() and tel.health().is_armable, WAIT_S, "health OK and armable")
            assert tel.landed_state() == LandedState.ON_GROUND

            counts = {"pos": 0, "att": 0}
            modes = []
            tel.subscribe_position(lambda d, u: counts.__setitem__("pos", counts["pos"] + 1))
            tel.subscribe_attitude_euler(lambda d, u: counts.__setitem__("att", counts["att"] + 1))
            tel.subscribe_flight_mode(lambda d, u: modes.append(d))

            # PX4's default GLOBAL_POSITION_INT rate is exactly 50 Hz; ask for more, as a client
            # that needs >= 50 Hz would (MAVSDK sends SET_MESSAGE_INTERVAL)
            tel.set_rate_position(100.0)
            act.arm()
            _wait(tel.armed, WAIT_S, "armed")
            c = [HOVER_CONTROL + 0.02] * 6 + [0.0, 0.0]
            off.set_actuator_control(ActuatorControl([ActuatorControlGroup(c), ActuatorControlGroup([0.0] * 8)]))
            off.start()
            _wait(lambda: tel.flight_mode() == FlightMode.OFFBOARD, WAIT_S, "OFFBOARD")
            # the rates on the vehicle's clock (not the wall clock, which a loaded machine stretches):
            # MAVSDK's SET_MESSAGE_INTERVAL for the position took, ATTITUDE at PX4's 100 Hz, and both reach
            # the client's callbacks
            sched = st.sim.schedulers[id(st.sim.links[0])]
            assert sched.interval_us["GLOBAL_POSITION_INT"] <= 12_500  # >= 80 Hz
            assert sched.interval_us["ATTITUDE"] <= 12_500
            c0 = dict(counts)
            _wait(lambda: counts["pos"] - c0["pos"] >= 150 and counts["att"] - c0["att"] >= 150, WAIT_S,
                  "150 position and attitude callbacks")
            _wait(lambda: tel.position().relative_altitude_m > 0.3, WAIT_S, "climb")
            assert st.sim.vehicle.armed and st.sim.counters["rejected_setpoints"] == 0

            # stop the setpoint stream without a mode change: the plugin's 20 Hz sender goes away
            off.destroy()
            # COM_OBL_RC_ACT 0 (PX4's default): Position, which without RC descends and lands
            _wait(lambda: tel.flight_mode() == FlightMode.POSCTL, WAIT_S, "failsafe POSCTL")
            v = st.sim.vehicle
            assert v.failsafe and tel.armed()
            # COM_OF_LOSS_T = 1 s after the last setpoint, on the vehicle's clock (one step of slack)
            t_fs = next(t for t, text in v.events if text.startswith("failsafe: offboard setpoints lost"))
            assert 1_000_000 < t_fs - v.last_setpoint_us <= 1_000_000 + st.sim.dt_us, (t_fs, v.last_setpoint_us)
        finally:
            m.destroy()
