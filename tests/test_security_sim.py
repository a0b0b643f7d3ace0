"""Who may command the simulator: signing, allowlists, offboard ownership (and the CLI options)."""
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from companion.base.net import free_udp_port
from sim_bridge.peer import Client
from sim_bridge.pilot import HOVER_CONTROL
from tests.harness.sim import SimThread, lockstep_flight

KEY = bytes(range(1, 33))
OTHER = bytes(range(101, 133))
OFFBOARD = 6 << 16
ARM, MODE, INJECT = 400, 176, 420


@pytest.fixture
def key_file(tmp_path):
    p = tmp_path / "mav.key"
    p.write_text(KEY.hex() + "\n")
    os.chmod(p, 0o600)
    return p


def _sim_port(st) -> int:
    return st.sim.links[0].conn.port.getsockname()[1]


def _wait(cond, timeout=30.0):  # generous: ends as soon as cond holds
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def _rogue_attempts(rogue: Client) -> None:
    """Everything a rogue on the same port tries, spoofing the companion's ids 255/190."""
    rogue.heartbeat()
    for _ in range(3):
        rogue.actuators([1.0] * 6)
        rogue.rates(5.0, 0, 0, 1.0)
    rogue.command(MODE, 1, 6, 0, timeout=0.05)  # OFFBOARD
    rogue.command(MODE, 1, 4, 6, timeout=0.05)  # LAND
    rogue.command(ARM, 1, 21196, timeout=0.05)  # forced arm
    rogue.command(ARM, 0, 21196, timeout=0.05)  # forced disarm
    rogue.command(INJECT, 101, 1, 0, timeout=0.05)  # all motors off


def test_rogue_cannot_arm_change_mode_or_move_a_motor_when_signed(key_file):
    port = free_udp_port()
    comp = Client(f"udpin:127.0.0.1:{port}", signing_key=KEY)
    sec = {"signing_key_file": str(key_file)}
    try:
        with SimThread(f"udpout:127.0.0.1:{port}", security=sec) as st:
            assert comp.recv("HEARTBEAT", 20.0) is not None
            rogue = Client(f"udpout:127.0.0.1:{_sim_port(st)}")
            # disarmed on the ground: nothing the rogue sends takes
            _rogue_attempts(rogue)
            assert _wait(lambda: st.sim.stats()["onboard.signing_rejected_unsigned"] >= 11)
            v = st.sim.vehicle
            assert not v.armed and v.mode_name == "AUTO.LOITER" and st.sim.setpoint is None
            assert not st.sim.plant.faults.extra.any()
            # the signed companion flies; the rogue's setpoints do not reach the motors
            lockstep_flight(comp, n_steps=30)
            assert v.armed and v.main == 6
            sp = st.sim.setpoint.controls.copy()
            _rogue_attempts(rogue)
            assert _wait(lambda: st.sim.stats()["onboard.signing_rejected_unsigned"] >= 22)
            assert v.armed and v.main == 6 and not st.sim.plant.faults.extra.any()
            assert np.allclose(st.sim.setpoint.controls, sp) and np.allclose(sp, HOVER_CONTROL + 0.04)
            stats = st.sim.stats()
            assert stats["onboard.signing_allowed_unsigned"] >= 2  # the rogue's heartbeats
            assert stats["onboard.rejected_signature"] == stats["onboard.signing_rejected_unsigned"]
            assert stats.get("foreign_setpoints", 0) == 0  # never got that far
            assert "unsigned" in st.sim.security_summary()
            rogue.close()
    finally:
        comp.close()


def test_unsigned_heartbeat_accepted_wrong_key_rejected(key_file):
    port = free_udp_port()
    comp = Client(f"udpin:127.0.0.1:{port}", signing_key=KEY)
    try:
        with SimThread(f"udpout:127.0.0.1:{port}", security={"signing_key_file": str(key_file)}) as st:
            hb = comp.recv("HEARTBEAT", 20.0)
            assert hb is not None and hb.get_signed()
            port_sim = _sim_port(st)
            plain = Client(f"udpout:127.0.0.1:{port_sim}", sysid=254, compid=1)
            plain.heartbeat()
            wrong = Client(f"udpout:127.0.0.1:{port_sim}", sysid=254, compid=2, signing_key=OTHER)
            wrong.heartbeat()  # badly signed heartbeat: accepted as unsigned, as PX4/pymavlink
            wrong.command(ARM, 1, timeout=0.05)
            wrong.command(MODE, 1, 4, 6, timeout=0.05)
            wrong.actuators([0.7] * 6)
            assert _wait(lambda: st.sim.stats()["onboard.signing_rejected_bad_signature"] == 3)
            s = st.sim.stats()
            assert s["onboard.signing_allowed_unsigned"] >= 1 and s["onboard.signing_allowed_bad_signature"] >= 1
            assert not st.sim.vehicle.armed and st.sim.setpoint is None
            # the key holder is obeyed
            assert comp.command(MODE, 1, 4, 6).result == 0
            plain.close()
            wrong.close()
    finally:
        comp.close()


def test_second_sender_setpoints_ignored_in_offboard():
    port = free_udp_port()
    comp = Client(f"udpin:127.0.0.1:{port}")
    try:
        with SimThread(f"udpout:127.0.0.1:{port}") as st:
            lockstep_flight(comp, n_steps=20)
            assert st.sim.offboard_owner == (255, 190)
            other = Client(f"udpout:127.0.0.1:{_sim_port(st)}", sysid=254, compid=191)
            steps = st.sim.steps
            for _ in range(5):
                other.actuators([1.0] * 6)
                other.rates(3.0, 0, 0, 0.9)
            assert _wait(lambda: st.sim.counters["foreign_setpoints"] == 10)
            assert np.allclose(st.sim.setpoint.controls, HOVER_CONTROL + 0.04)
            assert st.sim.steps - steps <= 3  # foreign setpoints do not step the lockstep clock
            # an OFFBOARD command from the GCS does not hand it the setpoints
            other.command(MODE, 1, 6, 0, timeout=0.05)
            assert _wait(lambda: st.sim.counters["ack_0"] >= 3)
            assert st.sim.offboard_owner == (255, 190)
            # a GCS can still change the mode, as with PX4: LAND releases offboard control
            other.command(MODE, 1, 4, 6, timeout=0.05)
            assert _wait(lambda: st.sim.vehicle.mode_name == "AUTO.LAND")
            assert st.sim.offboard_owner is None and st.sim.vehicle.armed
            assert st.sim.stats()["offboard_owner"] is None
            other.close()
    finally:
        comp.close()


def test_allowlist_drops_other_senders():
    port = free_udp_port()
    comp = Client(f"udpin:127.0.0.1:{port}")
    try:
        with SimThread(f"udpout:127.0.0.1:{port}", security={"allow": ["255:190"]}) as st:
            assert comp.recv("HEARTBEAT", 20.0) is not None
            other = Client(f"udpout:127.0.0.1:{_sim_port(st)}", sysid=42, compid=1)
            other.command(MODE, 1, 4, 6, timeout=0.05)
            other.actuators([0.5] * 6)
            assert _wait(lambda: st.sim.stats().get("onboard.rejected_sender", 0) == 2)
            assert st.sim.stats()["onboard.allowlist_rejected"] == 2
            assert st.sim.vehicle.mode_name == "AUTO.LOITER" and st.sim.setpoint is None
            assert comp.command(MODE, 1, 4, 6).result == 0
            other.close()
    finally:
        comp.close()


def test_cli_signing_options_stats_dump_and_bad_key_file(key_file, tmp_path):
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    port = free_udp_port()
    stats = tmp_path / "stats.json"
    comp = Client(f"udpin:127.0.0.1:{port}", signing_key=KEY)
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--link", f"udpout:127.0.0.1:{port}",
                             "--bind", "0", "--no-gcs", "--signing-key-file", str(key_file), "--allow", "*:*",
                             "--stats-json", str(stats), "--duration", "30"], env=env, stderr=subprocess.PIPE)
    try:
        assert comp.recv("HEARTBEAT", 20.0) is not None
        addr = next(iter(comp.conn.clients))
        rogue = Client(f"udpout:{addr[0]}:{addr[1]}")
        rogue.command(ARM, 1, 21196, timeout=0.05)
        rogue.close()
        assert comp.command(MODE, 1, 4, 6).result == 0
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=10)
        comp.close()
    assert proc.returncode == 0, err.decode()
    s = json.loads(stats.read_text())
    assert s["onboard.signing_rejected_unsigned"] == 1 and s["ack_0"] == 1
    assert "rejected: 1 unsigned" in err.decode() and KEY.hex() not in err.decode()
    os.chmod(key_file, 0o644)
    bad = subprocess.run([sys.executable, "-m", "sim_bridge", "--no-gcs", "--bind", "0",
                          "--signing-key-file", str(key_file)], capture_output=True, text=True, env=env,
                         timeout=60)
    assert bad.returncode == 2 and "chmod 600" in bad.stderr
