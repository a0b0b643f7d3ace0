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
            system = m.first_autopilot(5.0)
            assert system is not None, "no autopilot discovered"
            assert system.autopilot_type().name == "PX4"
            assert system.vehicle_type().name == "MULTICOPTER"  # MAVSDK folds MAV_TYPE_HEXAROTOR into this
            tel, act, off = Telemetry(system), Action(system), Offboard(system)
            _wait(lambda: tel.health_all_ok() and tel.health().is_armable, 5.0, "health OK and armable")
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
            _wait(tel.armed, 2.0, "armed")
            c = [HOVER_CONTROL + 0.02] * 6 + [0.0, 0.0]
            off.set_actuator_control(ActuatorControl([ActuatorControlGroup(c), ActuatorControlGroup([0.0] * 8)]))
            off.start()
            _wait(lambda: tel.flight_mode() == FlightMode.OFFBOARD, 2.0, "OFFBOARD")
            c0, t0 = dict(counts), time.monotonic()
            time.sleep(1.5)
            dt = time.monotonic() - t0
            assert (counts["pos"] - c0["pos"]) / dt >= 80
            assert (counts["att"] - c0["att"]) / dt >= 80  # ATTITUDE at PX4's 100 Hz
            _wait(lambda: tel.position().relative_altitude_m > 0.3, 3.0, "climb")
            assert st.sim.vehicle.armed and st.sim.counters["rejected_setpoints"] == 0

            # stop the setpoint stream without a mode change: the plugin's 20 Hz sender goes away
            t_stop = time.monotonic()
            off.destroy()
            # COM_OBL_RC_ACT 0 (PX4's default): Position, which without RC descends and lands
            _wait(lambda: tel.flight_mode() == FlightMode.POSCTL, 3.0, "failsafe POSCTL")
            assert 0.8 <= time.monotonic() - t_stop <= 2.0  # COM_OF_LOSS_T = 1 s
            assert st.sim.vehicle.failsafe and tel.armed()
        finally:
            m.destroy()
