"""Each failsafe of the companion process, exercised against the simulator process (lockstep,
UDP loopback): stale telemetry, estimator NaN, link lost, SIGTERM, SIGKILL, no heartbeat."""
import json
import os
import re
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from companion.app.logs import read_log
from companion.base.net import free_udp_port
from companion.base.px4 import AutoSub, Main, custom_mode
from sim_bridge.process import SimProcess
from tests.harness.processes import CompanionProcess, companion_args, has_event, read_events, wait_for
from sim_bridge.peer import Client

TIMEOUT = 90
LAND_MODE = custom_mode(Main.AUTO, AutoSub.LAND)
FAILSAFE_MODE = custom_mode(Main.POSCTL)  # COM_OBL_RC_ACT 0 (PX4's default): Position, which without RC descends and lands
NAN_COMPANION = Path(__file__).resolve().parent / "harness" / "nan_companion.py"


class Rig:
    """Simulator (with a GCS link this test listens on) + companion, both child processes."""

    def __init__(self, tmp_path, scenario, *extra, nan_at: float | None = None, sim_extra=()):
        self.port, self.gport = free_udp_port(), free_udp_port()
        self.out = tmp_path / "comp"
        self.gcs = Client(f"udpin:127.0.0.1:{self.gport}")
        self.sim = SimProcess(f"udpout:127.0.0.1:{self.port}", f"{scenario}.yaml", gcs_port=self.gport,
                              log_path=tmp_path / "sim.log", extra=sim_extra)
        args = companion_args(f"udpin:127.0.0.1:{self.port}", scenario, self.out, "--clock", "lockstep", *extra)
        if nan_at is not None:  # the same companion run, its estimator's output NaN from flight time nan_at
            py, dash_m, module, *rest = args
            assert (dash_m, module) == ("-m", "companion"), args
            args = [py, str(NAN_COMPANION), "--nan-at", str(nan_at), *rest]
        self.comp = CompanionProcess(args, log_path=tmp_path / "comp.log")

    def __enter__(self):
        self.sim.__enter__()
        self.comp.__enter__()
        return self

    def __exit__(self, *exc):
        self.comp.__exit__(*exc)
        self.sim.__exit__(*exc)
        self.gcs.close()

    def summary(self):
        return json.loads((self.out / "summary.json").read_text())

    def wait_flying(self, after_s: float = 0.0):
        assert wait_for(lambda: has_event(self.out, "takeoff"), 30), "companion never took off"
        time.sleep(after_s)

    def wait_mode(self, custom_mode: int, timeout: float = 15.0, armed=None):
        def ok(m):
            return (m.custom_mode == custom_mode and m.get_srcComponent() == 1
                    and (armed is None or bool(m.base_mode & 128) == armed))
        return self.gcs.recv("HEARTBEAT", timeout, cond=ok)


def test_stale_telemetry_holds_then_lands(tmp_path):
    """The simulator stops sending ATTITUDE and LOCAL_POSITION_NED (sensor dropout at t = 6 s):
    the companion holds the last command for hold_s, commands AUTO.LAND, and exits 21 once the
    autopilot has landed and disarmed."""
    with Rig(tmp_path, "app_stale") as r:
        rc = r.comp.wait(TIMEOUT)
        s = r.summary()
    ev = [e["event"] for e in read_events(r.out)]
    assert rc == 21 and s["end"] == "FAILSAFE_STALE", s
    assert ev.index("stale") < ev.index("failsafe_stale") < ev.index("autopilot_mode") < ev.index("landed")
    hold = [e for e in read_events(r.out) if e["event"] in ("stale", "failsafe_stale")]
    assert hold[1]["boot_ms"] - hold[0]["boot_ms"] == pytest.approx(500, abs=30)  # hold_s on the autopilot clock
    assert s["measurement"]["stale_attitude_rows"] > 50


def test_estimator_nan_falls_back_and_lands(tmp_path):
    """A NaN in the estimator's output (tests/harness/nan_companion.py) -> fallback hover trim,
    STATUSTEXT, AUTO.LAND."""
    with Rig(tmp_path, "app_hover", nan_at=4.0) as r:
        r.wait_flying()
        assert r.gcs is not None
        rc = r.comp.wait(TIMEOUT)
        s = r.summary()
    assert rc == 22 and s["end"] == "FAILSAFE_ESTIMATOR", s
    fe = [e for e in read_events(r.out) if e["event"] == "failsafe_estimator"][0]
    assert fe["t"] == pytest.approx(4.0, abs=0.02) and "non-finite" in fe["text"]
    sig = read_log(r.out / "signals.csv")
    assert np.all(np.isfinite(sig["u1"])) and sig["fallback"][-1] == 1


def test_link_lost_stops_sending_and_autopilot_lands(tmp_path):
    """The simulator freezes (SIGSTOP): nothing arrives; the companion holds, then after
    link_lost_s stops sending and exits 23. Resumed, the simulator's own offboard-loss failsafe
    (COM_OF_LOSS_T) lands the vehicle."""
    with Rig(tmp_path, "app_hover") as r:
        r.wait_flying(3.0)
        os.kill(r.sim.proc.pid, signal.SIGSTOP)
        try:
            rc = r.comp.wait(10)
        finally:
            os.kill(r.sim.proc.pid, signal.SIGCONT)
        s = r.summary()
        assert rc == 23 and s["end"] == "LINK_LOST", s
        r.gcs.drain()
        assert r.wait_mode(FAILSAFE_MODE, 10) is not None, "simulator did not enter its offboard-loss failsafe"


def test_sigterm_lands_and_flushes_logs(tmp_path):
    with Rig(tmp_path, "app_hover") as r:
        r.wait_flying(3.0)
        r.comp.proc.send_signal(signal.SIGTERM)
        rc = r.comp.wait(10)
        s = r.summary()
        assert rc == 24 and s["end"] == "INTERRUPTED", s
        assert r.wait_mode(LAND_MODE, 5) is not None
    assert any(e["event"] == "signal" and "SIGTERM" in e["text"] for e in read_events(r.out))
    assert len(read_log(r.out / "signals.csv")["t_s"]) == s["ticks"]


def test_sigkill_leaves_a_readable_log(tmp_path):
    """SIGKILL mid-flight: signals.csv, events.jsonl and link.tlog are complete and readable up to
    the last flush (a torn last line / packet at most), and the simulator's own offboard-loss
    failsafe (COM_OF_LOSS_T) lands and disarms the vehicle."""
    with Rig(tmp_path, "app_hover", sim_extra=("-v",)) as r:  # -v: the vehicle's events in sim.log
        r.wait_flying(2.5)
        r.comp.proc.kill()
        r.comp.wait(5)
        t_kill = time.monotonic()
        r.gcs.drain()
        land = r.wait_mode(FAILSAFE_MODE, 30)
        land_s = time.monotonic() - t_kill
        assert land is not None, "simulator did not enter its offboard-loss failsafe"
        # Usually landed and disarmed 4-15 s after the kill. The NMPC's yaw limit cycle (+-1.3 rad,
        # found late in this session; see the README's known limitations) can leave the vehicle
        # spinning at the kill, and the simulator's own Land controller (no yaw-last
        # desaturation) then climbs before it descends at MPC_LAND_SPEED: seen at 13.9 m, 30 s
        # after the kill, still descending. The property is that it lands: wait 60 s.
        down = r.wait_mode(FAILSAFE_MODE, 60, armed=False)
        print(f"LAND after {land_s:.2f} s, landed and disarmed after {time.monotonic() - t_kill:.2f} s")
        if down is None:
            hb = r.gcs.recv("HEARTBEAT", 2.0, cond=lambda m: m.get_srcComponent() == 1)
            pos = r.gcs.recv("LOCAL_POSITION_NED", 2.0)
            raise AssertionError(f"simulator did not land and disarm within 60 s: last heartbeat {hb}, "
                                 f"position {pos}, simulator log {(tmp_path / 'sim.log').read_text()[-2000:]!r}")
        time.sleep(0.1)
        a = read_log(r.out / "signals.csv")
        sim_log = (tmp_path / "sim.log").read_text()
    # every row complete and in order; a lockstep step without new telemetry (its backstop, taken
    # more often on a loaded machine) logs the same flight time again, so time never goes back
    # but may repeat (seen once in CI: all steps 0.01 s but one)
    dt = np.diff(a["t_s"])
    assert len(a["t_s"]) > 100 and np.all(dt >= 0) and np.all(np.isfinite(a["u1"])), \
        f"rows {len(a['t_s'])}, backwards steps {np.flatnonzero(dt < 0)[:5]}"
    assert np.mean(dt > 0) > 0.9, f"flight time stood still in {np.sum(dt == 0)} of {dt.size} rows"
    assert not (r.out / "summary.json").exists()  # killed: no summary, the logs are what is left
    lines = (r.out / "events.jsonl").read_text().splitlines()
    ev = [json.loads(x) for x in lines]  # every line complete (flushed line by line)
    assert [e["event"] for e in ev][:2] == ["connecting", "heartbeat"] and "takeoff" in [e["event"] for e in ev]
    assert (r.out / "link.tlog").stat().st_size > 10000
    from pymavlink import mavutil

    mf = mavutil.mavlink_connection(str(r.out / "link.tlog"))
    seen, n, last_att_ms = {}, 0, 0
    while n < 200000:
        m = mf.recv_match()
        if m is None:
            break
        n += 1
        seen[m.get_type()] = seen.get(m.get_type(), 0) + 1
        if m.get_type() == "ATTITUDE":
            last_att_ms = max(last_att_ms, m.time_boot_ms)
    assert seen.get("BAD_DATA", 0) <= 1  # at most the packet torn by the kill
    assert seen.get("SET_ACTUATOR_CONTROL_TARGET", 0) >= len(a["t_s"]) and seen.get("ATTITUDE", 0) > 100
    # The failsafe took over about COM_OF_LOSS_T (1 s) after the companion's death, on the
    # vehicle's own boot clock (after the kill the simulator steps on its wall clock, which a
    # loaded machine starves, so no wall-clock bound): the vehicle's event in sim.log against the
    # newest autopilot time the companion logged before the kill (its last ATTITUDE in link.tlog,
    # its last row in signals.csv; both flushed a little behind, so the gap is at least 1 s).
    fs = re.findall(r"t=([0-9.]+) s failsafe: offboard setpoints lost", sim_log)
    assert len(fs) == 1, f"one offboard-loss failsafe expected in the simulator's events: {sim_log[-2000:]!r}"
    last_ms = max(last_att_ms, float(a["t_boot_ms"][-1]))
    gap_s = float(fs[0]) - last_ms / 1000.0
    print(f"offboard-loss failsafe {gap_s:.3f} s (vehicle clock) after the last logged autopilot time")
    assert 1.0 - 0.02 <= gap_s <= 1.0 + 1.0, (gap_s, fs[0], last_att_ms, a["t_boot_ms"][-1])


def test_no_heartbeat_says_so(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("heartbeat_timeout_s: 1.0\n")
    port = free_udp_port()
    out = tmp_path / "o"
    t0 = time.monotonic()
    with CompanionProcess(companion_args(f"udpin:127.0.0.1:{port}", "app_hover", out, "--config", str(cfg)),
                          log_path=tmp_path / "log") as c:
        rc = c.wait(30)
    assert rc == 10 and time.monotonic() - t0 < 20
    text = (tmp_path / "log").read_text()
    assert "no HEARTBEAT from system 1 component 1" in text and "connection string" in text
