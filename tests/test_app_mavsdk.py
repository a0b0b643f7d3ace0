"""A MAVSDK ground station on the simulator's GCS link while the companion flies: it sees the
OFFBOARD flight, takes over (Hold), and the companion stops commanding at once and waits; the
ground station lands, the autopilot disarms, the companion exits 20 (pilot took over)."""
import time

import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, Telemetry  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from companion.base.net import free_udp_port  # noqa: E402
from sim_bridge.process import SimProcess  # noqa: E402
from tests.harness.processes import CompanionProcess, companion_args, read_events, wait_for  # noqa: E402


@pytest.mark.serial  # MAVSDK's real-time takeover: measured to miss its 30 s OFFBOARD wait with three workers beside it
def test_gcs_takeover_with_mavsdk(tmp_path):
    port, gport = free_udp_port(), free_udp_port()
    out = tmp_path / "comp"
    with SimProcess(f"udpout:127.0.0.1:{port}", "app_hover.yaml", gcs_port=gport, log_path=tmp_path / "sim.log"):
        m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        m.add_any_connection(f"udpin://127.0.0.1:{gport}")
        system = m.first_autopilot(5.0)
        assert system is not None
        tel, act = Telemetry(system), Action(system)
        with CompanionProcess(companion_args(f"udpin:127.0.0.1:{port}", "app_hover", out, "--clock", "lockstep"),
                              log_path=tmp_path / "comp.log") as c:
            assert wait_for(lambda: tel.flight_mode() == FlightMode.OFFBOARD and tel.armed(), 30), "no OFFBOARD flight"
            assert wait_for(lambda: tel.position().relative_altitude_m > 0.8, 20), "no climb"
            act.hold()
            t_hold = time.time()
            assert wait_for(lambda: any(e["event"] == "takeover" for e in read_events(out)), 3)
            time.sleep(1.0)
            assert c.proc.poll() is None  # waiting, not commanding
            act.land()
            rc = c.wait(40)
    assert rc == 20
    ev = {e["event"]: e for e in read_events(out)}
    assert ev["takeover"]["wall"] - t_hold < 0.5  # heartbeat asked at 10 Hz: seen within 0.1 s + scheduling
    assert "takeover_done" in ev
    # no setpoint left the companion after it saw the takeover
    mf = mavutil.mavlink_connection(str(out / "link.tlog"))
    last_sp = 0.0
    while True:
        msg = mf.recv_match(type="SET_ACTUATOR_CONTROL_TARGET")
        if msg is None:
            break
        last_sp = msg._timestamp
    assert last_sp <= ev["takeover"]["wall"] + 0.01
