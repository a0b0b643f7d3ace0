"""The MAVSDK checks of test_sim_mavsdk.py and test_app_mavsdk.py, against real PX4 v1.15.4 SITL
(SIH), so that what passes against sim-bridge is known to pass against PX4. One PX4 instance for
the module (boot to armable is paid once). Where PX4 differs from sim-bridge on purpose the test
says so: v1.15 ignores SET_ACTUATOR_CONTROL_TARGET, so the offboard flight uses body rates; the
offboard-loss failsafe is COM_OBL_RC_ACT 0 (Position, which without RC descends); the heartbeat
comes at 1 Hz (a takeover is seen within a second). The takeover test runs first: the failsafe
test ends in PX4's own descent without RC, after which SIH's estimator may report a yaw error for
a while (not armable). Skips when ../shared/px4/v1.15.4 is missing."""
import socket
import sys
import time

import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.offboard import AttitudeRate, Offboard  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, LandedState, Telemetry  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from tests.harness.processes import CompanionProcess, read_events, wait_for  # noqa: E402
from tests.harness.px4sitl import px4_fixture  # noqa: E402

pytestmark = pytest.mark.px4

INSTANCE = 22
GCS_PORT = 14650 + INSTANCE  # our ground station's port (PX4's GCS link: 18570 + N)


@pytest.fixture(scope="module")
def px4():
    sitl = px4_fixture(INSTANCE)
    yield sitl
    sitl.stop()


def _greet(from_port: int, to_port: int, mav_type: int) -> None:
    """One HEARTBEAT from ``from_port`` to PX4's ``to_port``: PX4 sends that link to its first
    partner for as long as it runs, so a MAVSDK that then listens on ``from_port`` hears it."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("0.0.0.0", from_port))
        mav = mavlink.MAVLink(None, 250, 190)
        s.sendto(mav.heartbeat_encode(mav_type, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav),
                 ("127.0.0.1", to_port))


def _wait(pred, timeout, what, px4):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        try:
            if pred():
                return
        except Exception:  # noqa: BLE001 - MAVSDK raises until the value is known
            pass
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}\n--- PX4 console\n{px4.console_tail(20)}")


def test_gcs_takeover_with_mavsdk(px4, tmp_path):
    """A MAVSDK ground station on PX4's GCS link while the companion flies: Hold, the companion
    stops commanding and waits, the ground station lands, PX4 disarms, the companion exits 20."""
    _greet(GCS_PORT, 18570 + INSTANCE, mavlink.MAV_TYPE_GCS)
    out = tmp_path / "comp"
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        m.add_any_connection(f"udpin://0.0.0.0:{GCS_PORT}")
        system = m.first_autopilot(10.0)
        assert system is not None, "no autopilot on the GCS link"
        tel, act = Telemetry(system), Action(system)
        _wait(lambda: tel.health().is_armable and not tel.armed(), 90.0, "armable and disarmed", px4)
        args = [sys.executable, "-m", "companion", "run", "--config", "configs/companion_px4_sih.yaml",
                "--connect", px4.connect, "--greet", px4.greet, "--target", f"{px4.sysid}:1",
                "--scenario", "px4_sih_hover", "--out", str(out)]
        with CompanionProcess(args, log_path=tmp_path / "comp.log") as c:
            assert wait_for(lambda: tel.flight_mode() == FlightMode.OFFBOARD and tel.armed(), 60), \
                f"no OFFBOARD flight\n{(tmp_path / 'comp.log').read_text()[-1500:]}"
            assert wait_for(lambda: tel.position().relative_altitude_m > 0.8, 20), "no climb"
            act.hold()
            t_hold = time.time()
            assert wait_for(lambda: any(e["event"] == "takeover" for e in read_events(out)), 3)
            time.sleep(1.0)
            assert c.proc.poll() is None  # waiting, not commanding
            act.land()
            rc = c.wait(60)
        assert rc == 20, (tmp_path / "comp.log").read_text()[-1500:]
        ev = {e["event"]: e for e in read_events(out)}
        assert ev["takeover"]["wall"] - t_hold < 1.5  # PX4's heartbeat is 1 Hz (its interval is not settable)
        assert "takeover_done" in ev
        mf = mavutil.mavlink_connection(str(out / "link.tlog"))
        last_sp = 0.0
        while True:
            msg = mf.recv_match(type="SET_ATTITUDE_TARGET")
            if msg is None:
                break
            last_sp = msg._timestamp
        assert last_sp <= ev["takeover"]["wall"] + 0.01  # no setpoint after the companion saw the takeover
    finally:
        m.destroy()


def test_mavsdk_discovers_arms_flies_offboard_and_sees_failsafe(px4):
    _greet(px4.client_port, px4.px4_port, mavlink.MAV_TYPE_ONBOARD_CONTROLLER)
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
    try:
        m.add_any_connection(f"udpin://0.0.0.0:{px4.client_port}")
        system = m.first_autopilot(10.0)
        assert system is not None, f"no autopilot discovered\n{px4.console_tail(20)}"
        assert system.autopilot_type().name == "PX4"
        assert system.vehicle_type().name == "MULTICOPTER"  # SIH quad: MAV_TYPE_QUADROTOR
        tel, act, off = Telemetry(system), Action(system), Offboard(system)
        # PX4 is armable once its pre-flight checks pass (about 35-40 s after boot here)
        _wait(lambda: tel.health_all_ok() and tel.health().is_armable, 90.0, "health OK and armable", px4)
        # after the takeover test PX4 may still be landing the vehicle: wait for it to come down
        _wait(lambda: tel.landed_state() == LandedState.ON_GROUND and not tel.armed(), 60.0,
              "landed state ON_GROUND, disarmed", px4)

        counts = {"pos": 0, "att": 0}
        tel.subscribe_position(lambda d, u: counts.__setitem__("pos", counts["pos"] + 1))
        tel.subscribe_attitude_euler(lambda d, u: counts.__setitem__("att", counts["att"] + 1))
        tel.set_rate_position(50.0)
        c0, t0 = dict(counts), time.monotonic()
        time.sleep(1.5)
        dt = time.monotonic() - t0
        assert (counts["att"] - c0["att"]) / dt >= 70  # ATTITUDE at PX4's default ~100 Hz (a busy host: a few % less)
        assert (counts["pos"] - c0["pos"]) / dt >= 35  # GLOBAL_POSITION_INT at 50 Hz

        act.arm()
        _wait(tel.armed, 3.0, "armed", px4)
        # v1.15 ignores SET_ACTUATOR_CONTROL_TARGET: body rates + thrust (SIH hovers at 0.49)
        off.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, 0.6))
        off.start()
        _wait(lambda: tel.flight_mode() == FlightMode.OFFBOARD, 3.0, "OFFBOARD", px4)
        _wait(lambda: tel.position().relative_altitude_m > 0.5, 6.0, "climb", px4)
        off.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, 0.5))

        # stop the setpoint stream without a mode change: PX4 leaves OFFBOARD after COM_OF_LOSS_T
        t_stop = time.monotonic()
        off.destroy()
        _wait(lambda: tel.flight_mode() != FlightMode.OFFBOARD, 4.0, "offboard-loss failsafe", px4)
        assert 0.8 <= time.monotonic() - t_stop <= 3.0  # COM_OF_LOSS_T = 1 s (+ the 1 Hz heartbeat)
        assert tel.armed()
        act.land()
        _wait(lambda: not tel.armed(), 60.0, "landed and disarmed", px4)
    finally:
        m.destroy()
