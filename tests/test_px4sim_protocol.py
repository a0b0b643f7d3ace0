"""``sim-bridge --px4-sim`` against a stand-in for PX4's simulator_mavlink client (no firmware needed).

The stand-in connects over TCP as PX4 does, reads HIL_SENSOR / HIL_GPS / HIL_STATE_QUATERNION,
answers each HIL_SENSOR with HIL_ACTUATOR_CONTROLS (lockstep), sends garbage and bad values among
them, and finally drops the link: the simulator keeps stepping on good input, counts the bad, and
ends with one line saying the link dropped (exit 3). Also: PX4 never connecting, and the sensor
models (specific force at rest, magnetic field, barometer) in the first HIL_SENSOR.
"""
import json
import math
import socket
import subprocess
import sys
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from tests.harness.px4sitl import REPO

PORT_INSTANCE = 41  # TCP 4601


def _start(tmp_path, *extra):
    log = tmp_path / "sim.log"
    fh = open(log, "w")
    p = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--px4-sim", "--instance", str(PORT_INSTANCE),
                          "--plant", "matched", "--speed", "0", "--stats-json", str(tmp_path / "stats.json"),
                          "--ground-truth", str(tmp_path / "gt.csv"), *extra],
                         cwd=REPO, stdout=fh, stderr=subprocess.STDOUT)
    t_end = time.monotonic() + 60
    while b"waiting for PX4" not in log.read_bytes():
        assert p.poll() is None and time.monotonic() < t_end, log.read_text()
        time.sleep(0.05)
    return p, log


def test_lockstep_exchange_bad_input_and_a_dropped_link(tmp_path):
    p, log = _start(tmp_path)
    try:
        s = socket.create_connection(("127.0.0.1", 4560 + PORT_INSTANCE), timeout=10)
        mav = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
        mav.robust_parsing = True
        seen = {"HIL_SENSOR": [], "HIL_GPS": 0, "HIL_STATE_QUATERNION": 0}
        answered = 0
        t_end = time.monotonic() + 60
        while answered < 600 and time.monotonic() < t_end:
            for m in mav.parse_buffer(s.recv(65536)) or []:
                t = m.get_type()
                if t == "HIL_SENSOR":
                    seen[t].append(m)
                    armed = answered >= 200
                    c = [0.5] * 6 + [0.0] * 10 if armed else [0.0] * 16
                    if answered == 300:
                        s.sendall(b"\xfd\x09garbage-not-mavlink\x00\x01")
                    if answered == 310:
                        c = [math.nan] * 16  # refused, counted
                    s.sendall(mav.hil_actuator_controls_encode(m.time_usec, c, 129 if armed else 1, 1).pack(mav))
                    answered += 1
                elif t in seen:
                    seen[t] += 1
        s.close()  # PX4 goes away
        rc = p.wait(30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)
    text = log.read_text()
    assert answered == 600, f"only {answered} steps answered\n{text}"
    assert rc == 3 and ("PX4 closed the simulator link" in text or "dropped" in text), text
    stats = json.loads((tmp_path / "stats.json").read_text())
    assert stats["controls_in"] >= 595 and stats["controls_rejected"] >= 1 and stats["bad_data"] >= 1, stats
    assert stats["answer_timeouts"] <= 3, stats  # the refused NaN answer and the frame the garbage hid: waited out
    first = seen["HIL_SENSOR"][0]
    # at rest, level: the accelerometer reads -g on z (FRD), the gyro nothing
    assert abs(first.zacc + 9.81) < 1e-3 and abs(first.xacc) < 1e-6 and abs(first.xgyro) < 1e-9, first
    # magnetometer: the home's field (inclination 63.15 deg, 0.482 gauss by default), body = NED at rest
    mags = [m for m in seen["HIL_SENSOR"] if m.fields_updated & (0b111 << 6)]
    m = mags[0]
    strength = math.sqrt(m.xmag ** 2 + m.ymag ** 2 + m.zmag ** 2)
    assert abs(strength - 0.482) < 0.01 and abs(math.degrees(math.atan2(m.zmag, math.hypot(m.xmag, m.ymag))) - 63.15) < 1
    baro = [m for m in seen["HIL_SENSOR"] if m.fields_updated & (1 << 9)][0]
    assert abs(baro.abs_pressure - 955.0) < 1.0 and abs(baro.pressure_alt - 488.0) < 0.5, baro
    assert seen["HIL_GPS"] > 10 and seen["HIL_STATE_QUATERNION"] > 10, seen
    # steps advance PX4's clock by 4 ms each
    dts = np.diff([x.time_usec for x in seen["HIL_SENSOR"]])
    assert np.all(dts == 4000), set(dts.tolist())
    # the armed half-throttle command reached the plant: it climbs (matched hexa: 6 x 4 N > 14.7 N)
    gt = np.genfromtxt(tmp_path / "gt.csv", delimiter=",", names=True)
    assert gt["armed"][-1] == 1 and gt["pD"][-1] < -0.05 and np.allclose(gt["c1"][-1], 0.5), gt[-1]


def test_px4_that_never_connects_is_reported(tmp_path):
    p, log = _start(tmp_path, "--px4-connect-timeout", "1")
    rc = p.wait(30)
    text = log.read_text()
    assert rc == 3 and "did not connect" in text and "4601" in text, text


def test_bad_options_are_refused(tmp_path):
    for extra, what in ((["--motor-map", "1,2,3"], "--motor-map"), (["--mag", "1,2"], "--mag"),
                        (["--px4-link", "udp:1.2.3.4:5"], "--px4-link"), (["--plant", "nosuch"], "nosuch")):
        r = subprocess.run([sys.executable, "-m", "sim_bridge", "--px4-sim", "--instance", str(PORT_INSTANCE),
                            "--px4-connect-timeout", "1", *extra], cwd=REPO, capture_output=True, text=True,
                           timeout=60)
        assert r.returncode in (2, 3) and what in r.stderr, (extra, r.returncode, r.stderr)


def test_timing_log_records_each_step_and_each_command_received(tmp_path):
    """``--px4-timing-log``: a 'step' row per plant step and an 'rx' row per HIL_ACTUATOR_CONTROLS
    with its controls as received, on the wall clock (the latency bench of docs/px4.md reads it)."""
    from tests.harness.px4hil import read_timing

    timing = tmp_path / "timing.csv"
    p, log = _start(tmp_path, "--px4-timing-log", str(timing))
    t_before = time.time()
    sent = []
    try:
        s = socket.create_connection(("127.0.0.1", 4560 + PORT_INSTANCE), timeout=10)
        mav = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
        t_end = time.monotonic() + 60
        while len(sent) < 100 and time.monotonic() < t_end:
            for m in mav.parse_buffer(s.recv(65536)) or []:
                if m.get_type() == "HIL_SENSOR" and len(sent) < 100:
                    c = [0.1 + 0.001 * len(sent)] + [0.2] * 5 + [0.0] * 10
                    s.sendall(mav.hil_actuator_controls_encode(m.time_usec, c, 129, 1).pack(mav))
                    sent.append(c[0])
        s.close()
        p.wait(30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)
    steps, rx = read_timing(timing)
    text = log.read_text()
    n = len(rx["wall_s"])  # the last answers may still be in flight when the link closes
    assert len(sent) == 100 and 95 <= n <= 100, f"{len(sent)} sent, {n} rx rows\n{text}"
    assert np.allclose(rx["c"][:, 0], sent[:n], atol=1e-5) and np.allclose(rx["c"][:, 1:], 0.2, atol=1e-5), rx["c"][:5]
    assert len(steps["t_s"]) >= 100 and np.all(np.diff(steps["t_s"]) > 0), steps["t_s"][:5]
    for w in (steps["wall_s"], rx["wall_s"]):
        assert np.all(np.diff(w) >= 0) and w[0] >= t_before - 1.0, w[:5]
