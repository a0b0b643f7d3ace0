"""Real time: the companion process at 100 Hz against the simulator process on its wall clock,
60 s of flight (takeoff 2 s, settle 2 s, 53.2 s hover mission, 2.3 s landing, 0.5 s on the
ground), deadline misses below 0.5 % of the steps.

Both processes ask for SCHED_FIFO (refused without privilege: they then run at normal priority,
and on a loaded 2-core machine the OS scheduler, not the companion, sets the miss rate: measured
2.1 % at load average 8 without it).

With ``--busy-wait`` the companion polls the link between steps without sleeping: a shorter
flight, with and without SCHED_FIFO (under which it sleeps a tenth of each period first), that must
still complete, having polled hundreds of times a step where the sleeping loop polls a few times."""
import pytest
import json

from companion.base.net import free_udp_port
from sim_bridge.process import SimProcess
from tests.harness.processes import CompanionProcess, companion_args


def test_realtime_100hz_60s_deadlines(tmp_path):
    port = free_udp_port()
    out = tmp_path / "rt"
    with SimProcess(f"udpout:127.0.0.1:{port}", "app_hover.yaml", clock="realtime", extra=["--rt-priority", "50"], log_path=tmp_path / "sim.log"):
        with CompanionProcess(companion_args(f"udpin:127.0.0.1:{port}", "app_hover", out, "--clock", "realtime",
                                             "--rate", "100", "--duration", "53.2", "--rt-priority", "40"),
                              log_path=tmp_path / "comp.log") as c:
            rc = c.wait(120)
    s = json.loads((out / "summary.json").read_text())
    print(json.dumps({k: s[k] for k in ("flight_s", "ticks", "deadline_misses", "deadline_miss_rate", "timeout_ticks",
                                        "compute_ms", "latency_ms", "solve_ms", "rmse_mission_m",
                                        "prepared_steps", "estimator_steps")}, indent=1))
    assert rc == 0 and s["end"] == "COMPLETED", s
    assert 59.5 <= s["flight_s"] <= 60.6
    assert s["ticks"] >= 0.97 * 100 * s["flight_s"]
    assert s["deadline_miss_rate"] < 0.005
    assert s["rmse_mission_m"] < 0.1
    # the rows without a position (50 Hz under the 100 Hz loop) are fused between steps, once their
    # fusion lag is over, and each step's time update was made after the last setpoint: most steps
    # find theirs prepared (a step with two rows to fuse, after a late one, prepares only the first)
    assert s["estimator_steps"] >= 0.97 * 100 * s["flight_s"], s["estimator_steps"]
    assert s["prepared_steps"] >= 0.5 * s["estimator_steps"], (s["prepared_steps"], s["estimator_steps"])
    # it sleeps between steps: a few polls of the link a step, a small share of one core
    assert s["wait_polls"] < 20 * s["ticks"], (s["wait_polls"], s["ticks"])
    assert s["cpu"]["fraction"] < 0.6, s["cpu"]


@pytest.mark.parametrize("fifo", [False, True], ids=["normal-priority", "sched-fifo"])
def test_realtime_busy_wait(tmp_path, fifo):
    port = free_udp_port()
    out = tmp_path / "busy"
    prio = ["--rt-priority", "40"] if fifo else []
    with SimProcess(f"udpout:127.0.0.1:{port}", "app_hover.yaml", clock="realtime", extra=["--rt-priority", "50"], log_path=tmp_path / "sim.log"):
        with CompanionProcess(companion_args(f"udpin:127.0.0.1:{port}", "app_hover", out, "--clock", "realtime",
                                             "--rate", "100", "--duration", "8", "--busy-wait", *prio),
                              log_path=tmp_path / "comp.log") as c:
            rc = c.wait(120)
    s = json.loads((out / "summary.json").read_text())
    events = {e["event"]: e for e in map(json.loads, (out / "events.jsonl").read_text().splitlines())}
    # the rest after each step: a tenth of the period where SCHED_FIFO was granted, else none
    granted = fifo and "refused" not in events["priority"]["text"]
    assert events["busy_wait"]["rest_ms"] == (1.0 if granted else 0.0), (events.get("priority"), events["busy_wait"])
    assert events["busy_wait"]["pinned"] is False and "--pin" in events["busy_wait"]["text"], events["busy_wait"]
    print(json.dumps({k: s[k] for k in ("flight_s", "ticks", "deadline_misses", "latency_ms", "cpu", "wait_polls",
                                        "rmse_mission_m")}, indent=1))
    assert rc == 0 and s["end"] == "COMPLETED", s
    assert s["config"]["busy_wait"] is True
    assert s["ticks"] >= 0.97 * 100 * s["flight_s"]
    assert s["rmse_mission_m"] < 0.1
    # it never sleeps: the link is polled with a zero timeout over and over between steps (each
    # poll a few microseconds: hundreds a step even on a loaded core, where the sleeping loop makes a few)
    assert s["wait_polls"] > 100 * s["ticks"], (s["wait_polls"], s["ticks"])
