"""The simulator seen by a raw pymavlink peer: heartbeat, modes, ACKs, rates, offboard rules,
failsafe, params, failure injection, bad input, several transports and the CLI."""
import math
import os
import struct
import subprocess
import sys
import tty

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.params import MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32, float_to_wire
from companion.base.net import free_tcp_port, free_udp_port
from sim_bridge.peer import Client
from sim_bridge.pilot import HOVER_CONTROL
from tests.harness.processes import wait_for
from tests.harness.sim import SimThread, lockstep_flight

WAIT_S = 30.0  # generous: the machine may be loaded; every wait ends as soon as its condition holds

LAND = (4 << 16) | (6 << 24)
POSCTL = 3 << 16
OFFBOARD = 6 << 16


@pytest.fixture
def udp_sim(request):
    kw = getattr(request, "param", {})
    port = free_udp_port()
    cl = Client(f"udpin:127.0.0.1:{port}")
    with SimThread(f"udpout:127.0.0.1:{port}", **kw) as st:
        assert cl.recv("HEARTBEAT", WAIT_S) is not None
        yield st, cl
    cl.close()


def test_heartbeat_fields_and_rate(udp_sim):
    st, cl = udp_sim
    cl.drain()
    # the rate on the vehicle's own clock: each heartbeat goes out in the same emit as a TIMESYNC
    # (10 Hz, ts1 = boot time in ns), so two heartbeats 1 s apart are 1e9 ns apart there
    heartbeats, boot_ns, after_hb = [], [], False
    while len(boot_ns) < 2:
        m = cl.recv({"HEARTBEAT", "TIMESYNC"}, WAIT_S)
        assert m is not None, "no HEARTBEAT/TIMESYNC"
        if m.get_type() == "HEARTBEAT":
            heartbeats.append(m)
            after_hb = True
        elif after_hb and m.tc1 == 0:
            boot_ns.append(m.ts1)
            after_hb = False
    assert boot_ns[1] - boot_ns[0] == 1_000_000_000, boot_ns
    h1, h2 = heartbeats[:2]
    for h in (h1, h2):
        assert (h.type, h.autopilot) == (13, 12)
        assert h.get_srcSystem() == 1 and h.get_srcComponent() == 1
        assert h.base_mode == 1 and h.custom_mode == (4 << 16) | (3 << 24) and h.system_status == 3
    assert h1.get_header().mlen if hasattr(h1.get_header(), "mlen") else True
    assert h1.get_msgbuf()[0] == 0xFD  # MAVLink 2


def test_ack_results_and_modes(udp_sim):
    st, cl = udp_sim
    assert cl.command(183, 1, 1500).result == mavlink.MAV_RESULT_UNSUPPORTED  # DO_SET_SERVO
    assert cl.command(176, 1, 3, 0).result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # POSCTL, no RC
    assert cl.command(176, 1, 99, 0).result == mavlink.MAV_RESULT_DENIED
    assert cl.command(176, 1, 4, 6).result == mavlink.MAV_RESULT_ACCEPTED  # AUTO.LAND
    hb = cl.recv("HEARTBEAT", 2.0, cond=lambda m: m.custom_mode == LAND)
    assert hb is not None
    assert cl.command(400, 1).result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # cannot arm in LAND
    assert cl.command(176, 1, 4, 3).result == 0
    assert cl.command(400, 1).result == 0
    hb = cl.recv("HEARTBEAT", 2.0, cond=lambda m: m.base_mode & 128)
    assert hb.system_status == 4 and hb.base_mode == 129
    assert cl.command(400, 0).result == 0
    # commands for another system or component are ignored, as PX4 does
    assert cl.command(400, 1, target=(2, 1), timeout=0.4) is None
    assert cl.command(400, 1, target=(1, 100), timeout=0.4) is None
    assert wait_for(lambda: st.sim.counters["other_target"] == 2, WAIT_S) and not st.sim.vehicle.armed


def test_offboard_disarmed_without_a_setpoint_stream_is_not_armable(udp_sim):
    """As PX4 v1.15.4: OFFBOARD accepted while disarmed, then UNINIT and arming refused until a
    setpoint stream arrives."""
    st, cl = udp_sim
    assert cl.command(176, 1, 6, 0).result == mavlink.MAV_RESULT_ACCEPTED
    hb = cl.recv("HEARTBEAT", 2.0, cond=lambda m: m.custom_mode == OFFBOARD)
    assert hb is not None and hb.system_status == 0
    assert cl.command(400, 1).result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    cl.actuators([0.0] * 6)
    assert cl.recv("HEARTBEAT", 2.0, cond=lambda m: m.custom_mode == OFFBOARD and m.system_status == 3) is not None
    assert cl.command(400, 1).result == mavlink.MAV_RESULT_ACCEPTED


def test_request_message_and_timesync(udp_sim):
    st, cl = udp_sim
    assert cl.command(512, 148).result == 0
    av = cl.recv("AUTOPILOT_VERSION", 1.0)
    assert av is not None and av.flight_sw_version >> 24 == 1
    assert av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert cl.command(512, 242).result == 0
    hp = cl.recv("HOME_POSITION", 1.0)
    assert abs(hp.latitude / 1e7 - 47.397742) < 1e-6
    assert cl.command(512, 12345).result == mavlink.MAV_RESULT_DENIED
    cl.send(cl.mav.timesync_encode(0, 123456789))
    ts = cl.recv("TIMESYNC", 1.0, cond=lambda m: m.ts1 == 123456789)
    assert ts is not None and ts.tc1 != 0


def test_message_interval_change_measured_on_the_wire(udp_sim):
    st, cl = udp_sim
    n_steps = 100
    def count(name):
        cl.drain()
        n0 = cl.seen.get(name, 0)
        for _ in range(n_steps):
            cl.actuators([0.0] * 6)
            m = cl.recv("ATTITUDE", 2.0)  # one ATTITUDE per lockstep step at 100 Hz
            assert m is not None
        cl.actuators([0.0] * 6)  # flush: the last step's messages are in before this reply
        cl.recv("ATTITUDE", 2.0)
        return cl.seen.get(name, 0) - n0
    assert 29 <= count("LOCAL_POSITION_NED") <= 32  # 30 Hz over 1 s of sim time
    assert cl.command(511, 32, 10_000).result == 0  # 100 Hz
    assert 99 <= count("LOCAL_POSITION_NED") <= 102
    assert cl.command(511, 32, -1).result == 0
    assert count("LOCAL_POSITION_NED") == 0
    assert cl.command(511, 32, 0).result == 0  # back to the default
    assert 29 <= count("LOCAL_POSITION_NED") <= 32
    assert cl.command(511, 99999, 1000).result == mavlink.MAV_RESULT_FAILED  # an unknown id, as PX4
    assert cl.command(511, 26, 1e5).result == mavlink.MAV_RESULT_DENIED  # SCALED_IMU: known, not streamed here


def test_param_protocol(udp_sim):
    st, cl = udp_sim
    cl.send(cl.mav.param_request_list_encode(1, 1))
    seen = {}
    while True:
        m = cl.recv("PARAM_VALUE", 1.0)
        if m is None:
            break
        seen[m.param_id] = m
    assert {"COM_OF_LOSS_T", "COM_OBL_RC_ACT", "THR_MDL_FAC", "SIM_THR_MAX_N"} <= set(seen)
    assert seen["COM_OF_LOSS_T"].param_count == len(seen)
    cl.send(cl.mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT", float_to_wire(5, MAV_PARAM_TYPE_INT32),
                                    MAV_PARAM_TYPE_INT32))
    m = cl.recv("PARAM_VALUE", 1.0, cond=lambda m: m.param_id == "COM_OBL_RC_ACT")
    assert struct.unpack("<i", struct.pack("<f", m.param_value))[0] == 5
    assert st.sim.params["COM_OBL_RC_ACT"] == 5
    cl.send(cl.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", float("nan"), MAV_PARAM_TYPE_REAL32))
    m = cl.recv("PARAM_VALUE", 1.0, cond=lambda m: m.param_id == "COM_OF_LOSS_T")
    assert m.param_value == 1.0 and st.sim.counters["rejected_params"] == 1
    cl.send(cl.mav.param_request_read_encode(1, 1, b"", 0))
    assert cl.recv("PARAM_VALUE", 1.0).param_index == 0


def test_failsafe_after_com_of_loss_t(udp_sim):
    st, cl = udp_sim
    cl.send(cl.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 0.5, MAV_PARAM_TYPE_REAL32))
    assert cl.recv("PARAM_VALUE", 1.0) is not None
    att = lockstep_flight(cl, n_steps=80, climb=0.05)
    t_last_ms = att[-1][0]
    # COM_OBL_RC_ACT 0 (PX4's default): Position, which without RC descends and lands
    hb = cl.recv("HEARTBEAT", 4.0, cond=lambda m: m.custom_mode == POSCTL)
    assert hb is not None and hb.system_status == 5 and hb.base_mode & 128  # CRITICAL, armed
    ev = [(t, e) for t, e in st.sim.vehicle.events if "failsafe" in e]
    assert ev and abs(ev[0][0] / 1000 - t_last_ms - 500) <= 20
    # land, then disarm on the ground (COM_DISARM_LAND 2 s) -> STANDBY
    hb = cl.recv("HEARTBEAT", 12.0, cond=lambda m: not m.base_mode & 128)
    assert hb is not None and hb.system_status == 3
    es = cl.recv("EXTENDED_SYS_STATE", 1.0)
    assert es.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND


def test_inject_motor_failure(udp_sim):
    st, cl = udp_sim
    assert cl.command(420, 101, 1, 3).result == 0  # motor 3 off
    assert list(st.sim.plant.faults.extra) == [0, 0, 1.0, 0, 0, 0]
    assert cl.command(420, 101, 5, 0).result == 0  # all motors slow
    assert list(st.sim.plant.faults.extra) == [0.5] * 6
    assert cl.command(420, 101, 0, 0).result == 0
    assert not st.sim.plant.faults.extra.any()
    assert cl.command(420, 100, 1, 0).result == mavlink.MAV_RESULT_UNSUPPORTED  # gyro
    assert cl.command(420, 101, 1, 9).result == mavlink.MAV_RESULT_DENIED


def test_bad_input_is_counted_and_ignored(udp_sim):
    st, cl = udp_sim
    cl.write_raw(b"\x00garbage\xfe\x09")  # junk and a truncated v1 frame
    good = cl.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(cl.mav)
    cl.write_raw(good[:10])  # truncated v2 frame
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    cl.write_raw(bytes(bad_crc))
    # a well-formed frame with an id nobody knows
    hdr = struct.pack("<BBBBBBBHB", 0xFD, 1, 0, 0, 0, 255, 190, 0xEA60, 0) + b"\x01"
    cl.write_raw(hdr + b"\x00\x00")
    for bad in ([float("nan")] * 6, [2.0] * 6, [float("inf")] + [0.1] * 5):
        cl.actuators(bad)
    cl.rates(float("nan"), 0, 0, 0.5)
    cl.rates(0, 0, 0, 7.0)
    cl.actuators([0.5] * 6, group=7)
    # the last of them (the group-7 setpoint) handled: the simulator reads its link in order
    assert wait_for(lambda: st.sim.counters["rejected_setpoints"] == 6, WAIT_S), st.sim.stats()
    c = st.sim.stats()
    assert c["onboard.bad_frames"] + c["onboard.truncated_frames"] >= 3
    assert c["onboard.unknown_messages"] == 1
    assert c["rejected_setpoints"] == 6
    assert st.sim.setpoint is None and all(map(math.isfinite, st.sim.plant.state))
    # still alive and answering
    assert cl.command(400, 1).result == 0
    assert cl.recv("HEARTBEAT", WAIT_S) is not None


def test_gcs_and_companion_at_once():
    p1, p2 = free_udp_port(), free_udp_port()
    comp, gcs = Client(f"udpin:127.0.0.1:{p1}"), Client(f"udpin:127.0.0.1:{p2}", sysid=254, compid=191)
    try:
        with SimThread(f"udpout:127.0.0.1:{p1}", extra_urls=[f"udpout:127.0.0.1:{p2}"]) as st:
            assert comp.recv("HEARTBEAT", WAIT_S) and gcs.recv("HEARTBEAT", WAIT_S)
            gcs.heartbeat()
            comp.heartbeat()
            for _ in range(5):
                comp.actuators([0.0] * 6)
                gcs.command(512, 242, timeout=0.5)
            ack = gcs.command(176, 1, 6, 0)
            assert ack.result == 0 and ack.target_system == 254
            ack = comp.command(400, 1)
            assert ack.result == 0 and ack.target_system == 255
            for cl in (comp, gcs):
                assert cl.recv("HEARTBEAT", 2.0, cond=lambda m: m.base_mode & 128) is not None
            assert gcs.recv("ATTITUDE", 1.0) is not None
            assert st.sim.counters["handler_errors"] == 0
    finally:
        comp.close()
        gcs.close()


def test_same_flight_over_udp_and_pty_serial(tmp_path):
    port = free_udp_port()
    cl = Client(f"udpin:127.0.0.1:{port}")
    with SimThread(f"udpout:127.0.0.1:{port}", ground_truth=tmp_path / "udp.csv"):
        a = lockstep_flight(cl, n_steps=120)
    cl.close()
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    try:
        cl = Client(fd=master)
        with SimThread(f"{os.ttyname(slave)},921600", ground_truth=tmp_path / "pty.csv"):
            b = lockstep_flight(cl, n_steps=120)
    finally:
        os.close(master)
        os.close(slave)
    assert [x[1:] for x in a] == [x[1:] for x in b]
    assert (tmp_path / "udp.csv").read_text() == (tmp_path / "pty.csv").read_text()


def test_tcp_link():
    port = free_tcp_port()
    with SimThread(f"tcpin:127.0.0.1:{port}") as st:
        cl = Client(f"tcp:127.0.0.1:{port}")
        try:
            cl.heartbeat()
            assert cl.recv("HEARTBEAT", WAIT_S) is not None
            assert cl.command(400, 1).result == 0
        finally:
            cl.close()


def test_cli_flight_writes_ground_truth_and_tlog(tmp_path):
    port = free_udp_port()
    gt, tl = tmp_path / "gt.csv", tmp_path / "sim.tlog"
    cl = Client(f"udpin:127.0.0.1:{port}")
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--link", f"udpout:127.0.0.1:{port}",
                             "--no-gcs", "--seed", "1", "--ground-truth", str(gt), "--tlog", str(tl),
                             "--duration", "20"], env=env, stderr=subprocess.PIPE)
    try:
        lockstep_flight(cl, n_steps=50, timeout=15.0)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=10)
        cl.close()
    assert proc.returncode == 0, err.decode()
    rows = gt.read_text().splitlines()
    assert rows[0].startswith("t_s,phi,") and len(rows) == 61
    log = mavutil.mavlink_connection(str(tl))
    types = set()
    while (m := log.recv_match()) is not None:
        types.add(m.get_type())
    assert {"HEARTBEAT", "ATTITUDE", "SET_ACTUATOR_CONTROL_TARGET", "COMMAND_ACK"} <= types


def test_cli_help_documents_options():
    out = subprocess.run([sys.executable, "-m", "sim_bridge", "--help"], capture_output=True, text=True,
                         env=dict(os.environ, PYTHONPATH=os.getcwd()), timeout=60)
    assert out.returncode == 0
    for word in ("--clock", "lockstep", "realtime", "udpout:", "tcpin:", "/dev/tty", "--ground-truth",
                 "--tlog", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "THR_MDL_FAC", "--scenario"):
        assert word in out.stdout, word
    bad = subprocess.run([sys.executable, "-m", "sim_bridge", "--param", "NOPE=1", "--no-gcs"],
                         capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=os.getcwd()), timeout=60)
    assert bad.returncode == 2 and "NOPE" in bad.stderr
