"""Real time: the companion process at 100 Hz against the simulator process on its wall clock,
60 s of flight (takeoff 2 s, settle 2 s, 53.2 s hover mission, 2.3 s landing, 0.5 s on the
ground), deadline misses below 0.5 % of the steps.

Both processes ask for SCHED_FIFO (refused without privilege: they then run at normal priority,
and on a loaded 2-core machine the OS scheduler, not the companion, sets the miss rate: measured
2.1 % at load average 8 without it).

With ``--busy-wait`` the companion polls the link between steps without sleeping: a shorter
flight, with and without SCHED_FIFO (under which it sleeps a tenth of each period first), that must
still complete, having polled hundreds of times a step where the sleeping loop polls a few times."""
import json
from pathlib import Path

import numpy as np
import pytest

from companion.app.logs import read_log

from companion.base.net import free_udp_port
from sim_bridge.process import SimProcess
from tests.harness.processes import CompanionProcess, companion_args, read_events

# every flight here runs on the wall clock and is judged by its deadlines, latency or tracking:
# `make test` runs them after the parallel part, one at a time (measured: with three workers on
# two cores of a slow day, the 60 s flight's latency p99 6.9 ms and its RMSE 0.103 m, the
# busy-wait flight's 0.105 m, against the 0.1 m they are held to)
pytestmark = pytest.mark.serial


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


STALL_COMPANION = Path(__file__).resolve().parent / "harness" / "stall_companion.py"


def test_a_setpoint_written_late_is_booked_when_it_acts(tmp_path):
    """The companion stopped for 0.3 s between an ATTITUDE and its setpoint, three times
    (tests/harness/stall_companion.py), on the realistic plant: the autopilot holds the command
    before while the setpoint waits, and the live companion books the late one from when it was
    written (``setpoints_written_late``: one for every stop the flight lived through), so the rows
    of the stop are fused with the command that acted: the estimate at the first row after the
    first stop (the flight steady before it) has moved by little over the stop.

    What the booking does to the estimate either way is held in-process, without a clock's luck,
    by tests/test_pipeline_async.py (``test_a_late_command_acts_from_when_it_was_written``). Here
    the estimates after the later stops say nothing of it: the NMPC's recovery from the first stop
    drives the motors between 0 and 8 N with roll rates up to 7 rad/s, and during it the fault
    estimates swing to 0.5-1.0 on this plant whether the setpoint was booked when written or at its
    planned time (measured: with the booking, a healthy motor still at 0.42 when the second stop
    came). The flight itself may be lost: 0.3 s of a held command tilts this vehicle by up to 0.6 rad
    (docs/reliability.md, "A stalled companion"); what is checked is each stop it lived through."""
    port = free_udp_port()
    out = tmp_path / "stall"
    py, dash_m, module, *rest = companion_args(f"udpin:127.0.0.1:{port}", "hover_realistic", out, "--clock",
                                               "realtime", "--duration", "14")
    assert (dash_m, module) == ("-m", "companion")
    args = [py, str(STALL_COMPANION), "--stall-at", "4,7,10", "--stall-s", "0.3", *rest]
    with SimProcess(f"udpout:127.0.0.1:{port}", None, clock="realtime", extra=["--plant", "realistic"],
                    log_path=tmp_path / "sim.log"):
        with CompanionProcess(args, log_path=tmp_path / "comp.log") as c:
            rc = c.wait(150)
    s = json.loads((out / "summary.json").read_text())
    print(json.dumps({k: s.get(k) for k in ("end", "ticks", "setpoints_written_late", "deadline_misses")}))
    assert (rc, s["end"]) in ((0, "COMPLETED"), (22, "FAILSAFE_ESTIMATOR")), s
    sig = read_log(out / "signals.csv")
    t_boot, theta = sig["t_boot_ms"], np.column_stack([sig[f"theta_hat{i}"] for i in range(1, 7)])
    finite = np.isfinite(theta).all(axis=1)
    # (a rotor named stopped after a stop, which the recovery's spin-up can make happen, holds 1 from then on)
    lost = [e["t"] for e in read_events(out) if e["event"] == "rotor_lost"]
    stops = [i for i in np.flatnonzero(np.diff(t_boot) > 100.0) + 1 if not (lost and sig["t_s"][i] >= lost[0])]
    assert stops and s.get("setpoints_written_late", 0) >= len(stops), (len(stops), s.get("setpoints_written_late"))
    i = stops[0]
    before = next(j for j in range(i - 1, 0, -1) if finite[j])
    after = next(j for j in range(i, min(i + 3, len(t_boot))) if finite[j])
    # measured on the first stop, booked when written: 0.065-0.135 in 12 runs, moved by 0.02-0.03 in
    # the two where it was seen. This does not tell the booking from its absence (booked at the
    # planned time: 0.05-0.10, moved by 0.04-0.06, 3 runs); it holds the live path's fusion after
    # a stop, and the count above holds that the live companion books
    assert theta[after].max() < 0.2 and np.abs(theta[after] - theta[before]).max() < 0.1, (theta[before], theta[after])
