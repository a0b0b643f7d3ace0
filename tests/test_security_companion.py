"""Who may command, companion side: the companion process and the simulator process both
signed fly a short flight while rogues on *both* ports (unsigned, and signed with a wrong key)
spoof telemetry to the companion and commands / setpoints to the simulator; nothing changes,
everything is counted. Plus: an unsigned autopilot is not trusted, the key never reaches a log,
an unsafe key file is refused."""
import csv
import json
import os
import threading
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from companion.base.config import load
from companion.app.logs import read_log
from companion.base.net import free_udp_port
from sim_bridge.process import SimProcess
from tests.harness.processes import CompanionProcess, companion_args
from sim_bridge.peer import Client

KEY = bytes(range(1, 33))
WRONG = bytes(range(101, 133))
ARM, MODE, INJECT = 400, 176, 420
LAND = (4 << 16) | (6 << 24)


@pytest.fixture
def key_file(tmp_path):
    p = tmp_path / "mav.key"
    p.write_text(KEY.hex() + "\n")
    os.chmod(p, 0o600)
    return p


class Rogue:
    """Background attacker (bounded: stops at ``stop()`` or after ``max_s``): one unsigned and one
    wrong-key sender, ~25 rounds/s, each round the whole repertoire."""

    def __init__(self, dest_port: int, sysid: int, compid: int, attacks, max_s: float = 120.0):
        url = f"udpout:127.0.0.1:{dest_port}"
        self.clients = [Client(url, sysid=sysid, compid=compid),
                        Client(url, sysid=sysid, compid=compid, signing_key=WRONG)]
        self.attacks, self.max_s = attacks, max_s
        self.rounds = 0
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        t_end = time.monotonic() + self.max_s
        while not self._stop.is_set() and time.monotonic() < t_end:
            for c in self.clients:
                for a in self.attacks:
                    c.send(a(c.mav))
            self.rounds += 1
            self._stop.wait(0.04)

    def __enter__(self):
        self.thread.start()
        return self

    def stop(self):
        self._stop.set()
        self.thread.join(timeout=5)

    def __exit__(self, *exc):
        self.stop()
        for c in self.clients:
            c.close()


# spoofed as the autopilot (1/1) towards the companion: a disarmed LAND heartbeat, telemetry far
# in the future (would make every real sample "old"), a 50 m jump, refusals of its commands, landed
TO_COMPANION = [
    lambda mav: mav.heartbeat_encode(2, 12, 1, LAND, 3),
    lambda mav: mav.attitude_encode(2 ** 31, 1.4, -1.4, 3.0, 50.0, 50.0, 50.0),
    lambda mav: mav.local_position_ned_encode(2 ** 31, 50.0, -50.0, -50.0, 9.0, 9.0, 9.0),
    lambda mav: mav.command_ack_encode(MODE, 4),
    lambda mav: mav.command_ack_encode(ARM, 4),
    lambda mav: mav.extended_sys_state_encode(0, 1),
    lambda mav: mav.command_long_encode(1, 191, ARM, 0, 0, 21196, 0, 0, 0, 0, 0),
]
# spoofed as the companion (1/191) towards the simulator: force-arm, force-disarm, LAND, all motors
# at full, a motor failure injection, a full-thrust rate setpoint
TO_SIM = [
    lambda mav: mav.command_long_encode(1, 1, ARM, 0, 1, 21196, 0, 0, 0, 0, 0),
    lambda mav: mav.command_long_encode(1, 1, ARM, 0, 0, 21196, 0, 0, 0, 0, 0),
    lambda mav: mav.command_long_encode(1, 1, MODE, 0, 1, 4, 6, 0, 0, 0, 0),
    lambda mav: mav.set_actuator_control_target_encode(0, 0, 1, 1, [1.0] * 8),
    lambda mav: mav.command_long_encode(1, 1, INJECT, 0, 101, 1, 0, 0, 0, 0, 0),
    lambda mav: mav.set_attitude_target_encode(0, 1, 1, 128, [1, 0, 0, 0], 5.0, 0, 0, 1.0),
]


def _gt(path):
    with open(path) as f:
        rows = list(csv.DictReader(f))
    armed = np.array([int(r["armed"]) for r in rows])
    u = np.array([[float(r[f"u{i}_n"]) for i in range(1, 7)] for r in rows])
    th = np.array([[float(r[f"theta{i}"]) for i in range(1, 7)] for r in rows])
    return armed, [r["mode"] for r in rows], u, th


def test_signed_flight_with_rogues_on_both_ports(tmp_path, key_file):
    port, sim_port = free_udp_port(), free_udp_port()
    out, gt, stats = tmp_path / "comp", tmp_path / "gt.csv", tmp_path / "sim_stats.json"
    sim = SimProcess(f"udpout:127.0.0.1:{port}", "app_hover.yaml", ground_truth=gt, bind=sim_port,
                     log_path=tmp_path / "sim.log",
                     extra=["--signing-key-file", str(key_file), "--stats-json", str(stats)])
    comp = CompanionProcess(companion_args(f"udpin:127.0.0.1:{port}", "app_hover", out, "--clock", "lockstep",
                                           "--duration", "3", "--signing-key-file", str(key_file)),
                            log_path=tmp_path / "comp.log")
    with sim:
        time.sleep(0.5)
        # the simulator's rogue starts before the companion exists: it tries to arm first
        with Rogue(sim_port, 1, 191, TO_SIM) as r_sim, Rogue(port, 1, 1, TO_COMPANION) as r_comp:
            with comp:
                rc = comp.wait(120)
            time.sleep(0.5)  # and keeps trying after the companion disarmed
        sim.proc.terminate()
        sim.proc.wait(10)
    s = json.loads((out / "summary.json").read_text())
    assert rc == 0 and s["end"] == "COMPLETED", s
    assert s["rmse_mission_m"] < 0.1 and s["fallbacks"] == 0
    assert r_sim.rounds > 50 and r_comp.rounds > 50
    # the companion: every spoofed frame rejected and counted; none reached the measurement
    sec = s["security"]
    assert sec["signing"] and sec["key_fingerprint"] and sec["allowlist"] == "1:1"
    assert sec["signing_rejected_unsigned"] > 100 and sec["signing_rejected_bad_signature"] > 100
    assert sec["rejected_signature"] == sec["signing_rejected_unsigned"] + sec["signing_rejected_bad_signature"]
    assert sec["signing_allowed_unsigned"] > 10  # the rogue's heartbeats, accepted on the link as PX4 does...
    # (those before the connection was made were only waited through, not counted as ignored)
    assert 100 < sec["unsigned_heartbeats_ignored"] <= sec["signing_allowed_unsigned"] + sec["signing_allowed_bad_signature"]
    m = s["measurement"]  # ... but they never told the companion a mode; telemetry never spoofed:
    assert m.get("old_attitude", 0) == 0 and m.get("old_position", 0) == 0
    assert s["link"].get("handler_errors", 0) == 0
    # the simulator: rejected, counted; the vehicle did only what the companion commanded
    st = json.loads(stats.read_text())
    assert st["onboard.signing_rejected_unsigned"] > 100 and st["onboard.signing_rejected_bad_signature"] > 100
    assert st.get("foreign_setpoints", 0) == 0 and st.get("nonfinite_setpoints", 0) == 0
    armed, modes, u, th = _gt(gt)
    edges = np.flatnonzero(np.diff(armed))
    assert armed[0] == 0 and armed[-1] == 0 and len(edges) == 2  # armed once (by the companion), disarmed once
    i_off = modes.index("OFFBOARD")  # Hold (AUTO.LOITER) on the ground, then the companion's OFFBOARD
    assert set(modes[:i_off]) == {"AUTO.LOITER"} and set(modes[i_off:]) == {"OFFBOARD"}  # never LAND
    assert i_off < edges[0]
    assert np.all(th == 0.0)  # no motor failure injected
    sig = read_log(out / "signals.csv")
    assert u.max() <= np.nanmax([sig[f"u{i}"] for i in range(1, 7)]) + 0.01  # no motor moved beyond the companion's command
    # the companion's tlog (signed frames) is readable by pymavlink
    mf = mavutil.mavlink_connection(str(out / "link.tlog"))
    n = 0
    while mf.recv_match() is not None and n < 100000:
        n += 1
    assert n > 1000
    # the key never reaches a log: neither its hex nor its raw bytes
    for f in list(out.iterdir()) + [tmp_path / "comp.log", tmp_path / "sim.log"]:
        data = f.read_bytes()
        assert KEY.hex().encode() not in data and KEY.hex().upper().encode() not in data, f
        if f.suffix != ".tlog":  # a tlog is binary: 32 raw key bytes by chance are not worth checking
            assert KEY not in data, f


def test_unsigned_autopilot_is_not_trusted(tmp_path, key_file):
    """Signing on in the companion, off in the simulator: the simulator's heartbeats are accepted on
    the link but prove nothing, its telemetry is rejected: no heartbeat from the autopilot (exit 10)."""
    cfg = tmp_path / "c.yaml"
    cfg.write_text("heartbeat_timeout_s: 2.0\n")
    port = free_udp_port()
    out = tmp_path / "o"
    with SimProcess(f"udpout:127.0.0.1:{port}", "app_hover.yaml", log_path=tmp_path / "sim.log"):
        with CompanionProcess(companion_args(f"udpin:127.0.0.1:{port}", "app_hover", out, "--config", str(cfg),
                                             "--signing-key-file", str(key_file)), log_path=tmp_path / "log") as c:
            rc = c.wait(60)
    s = json.loads((out / "summary.json").read_text())
    assert rc == 10 and s["end"] == "NO_HEARTBEAT", s
    assert s["security"]["signing_allowed_unsigned"] > 0 and s["security"]["signing_rejected_unsigned"] > 0


def test_bad_key_file_refused(tmp_path):
    bad = tmp_path / "k"
    bad.write_text(KEY.hex())
    os.chmod(bad, 0o644)
    with CompanionProcess(companion_args("udpin:127.0.0.1:1", "app_hover", tmp_path / "o",
                                         "--signing-key-file", str(bad)), log_path=tmp_path / "log") as c:
        rc = c.wait(60)
    text = (tmp_path / "log").read_text()
    assert rc == 2 and "chmod 600" in text and KEY.hex() not in text


def test_config_security_validation():
    
    from companion.base.config import ConfigError

    cfg = load("companion", security={"signing_key_env": "MY_KEY", "allow": ["1:1", "1:*"]})
    assert cfg.security.signing_key_env == "MY_KEY"
    with pytest.raises((ConfigError, ValueError)):
        load("companion", security={"allow": ["1:300"]})


def test_link_policy_filters_and_counts():
    """In-process: the companion's Link with a LinkPolicy rejects unsigned / wrong-key frames
    except heartbeats, drops senders off the allowlist, and answers only the confirmed peer."""
    from companion.app.link import Link
    from companion.base.security import Allowlist, LinkPolicy

    class T:
        datagram = True

        def __init__(self):
            self.sent = []

        def fileno(self):
            return None

        def read(self):
            return b""

        def write(self, b):
            self.sent.append(b)

        def close(self):
            pass

    link = Link(transport=T(), policy=LinkPolicy(KEY, Allowlist.parse("1:1"), name="t"))
    got = []
    link.on_any(lambda m: got.append((m.get_type(), m.get_signed())))

    def frames(key, sysid=1, compid=1):
        mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        if key is not None:
            from companion.base.security import setup_signing
            setup_signing(mav, key)
        return [mav.heartbeat_encode(2, 12, 0, 0, 3).pack(mav),
                mav.attitude_encode(1, 0, 0, 0, 0, 0, 0).pack(mav)]

    for f in frames(None) + frames(WRONG):
        link.feed(f)
    assert got == [("HEARTBEAT", False), ("HEARTBEAT", False)]
    for f in frames(KEY):
        link.feed(f)
    assert got[2:] == [("HEARTBEAT", True), ("ATTITUDE", True)]
    for f in frames(KEY, sysid=7):
        link.feed(f)
    assert len(got) == 4
    st = link.security_stats()
    assert st["signing_rejected_unsigned"] == 1 and st["signing_rejected_bad_signature"] == 1
    assert st["rejected_signature"] == 2 and st["rejected_sender"] == 2 and st["allowlist_rejected"] == 2
    link.heartbeat()
    assert link.transport.sent and link.transport.sent[-1][2] & 1  # outgoing frames signed
    assert KEY.hex() not in repr(st) and KEY.hex() not in repr(link.policy.key)
