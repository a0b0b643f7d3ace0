"""End to end: the companion process (``companion run``) against the simulator process
(``sim-bridge``), over UDP loopback and over a serial (pty) pair."""
import json

import numpy as np
import pytest
from pymavlink import mavutil

from companion.app.logs import PHASE_CODES, read_log
from companion.app.plan import FlightPlan

from companion.base.net import free_udp_port
from sim_bridge.process import SimProcess
from tests.harness.processes import CompanionProcess, PtyPair, companion_args
from companion.base.config import InitialState, load, ScenarioConfig, WaypointsRef
from companion.core.trajectories import make_trajectory
from companion.experiments.flight import fly

TIMEOUT = 120


def _fly_live(tmp_path, scenario, *extra, name="live"):
    port = free_udp_port()
    out = tmp_path / name
    with SimProcess(f"udpout:127.0.0.1:{port}", f"{scenario}.yaml", log_path=tmp_path / f"{name}.sim.log"):
        with CompanionProcess(companion_args(f"udpin:127.0.0.1:{port}", scenario, out, "--clock", "lockstep", *extra),
                              log_path=tmp_path / f"{name}.log") as c:
            rc = c.wait(TIMEOUT)
    return rc, out


def _plan_as_scenario(scn: ScenarioConfig, plan: FlightPlan) -> ScenarioConfig:
    """The live flight's whole reference (takeoff, settle, mission, landing) as a dense waypoint
    reference, flown in-process from the ground. Linear interpolation every 20 ms departs from the
    smooth lemniscate by a2 dt^2 / 8 < 0.1 mm."""
    ts = np.arange(0.0, plan.t_end + 0.02, 0.02)
    ref = plan.sample(ts)
    wps = [{"t_s": float(t), "position_m": [float(v) for v in r[1:]], "yaw_rad": float(r[0])} for t, r in zip(ts, ref)]
    data = scn.model_dump()
    data.update(name=scn.name + "_plan", duration_s=float(plan.t_end + 1.0),
                reference=WaypointsRef(type="waypoints", waypoints=wps).model_dump(),
                initial=InitialState(position_m=[0.0, 0.0, 0.0], on_ground=True).model_dump())
    return ScenarioConfig.model_validate(data)


def test_lockstep_udp_flight_matches_in_process_flight(tmp_path):
    """Lockstep over UDP: the live flight's mission-segment position RMSE is within 10 % of the
    in-process flight (``experiments.flight.fly``) of the same scenario and seed.

    The live flight takes off from the ground and flies its :class:`FlightPlan` (takeoff, 2 s
    settle at the reference's start, the mission with the NMPC's reference preview leading into
    it, landing). ``fly`` on the scenario itself would start in the air at rest on the moving
    lemniscate (0.40 m RMSE against the live 0.08 m: a start-up transient, not the controller), so
    the in-process flight flies the same plan from the same ground start (the plan as a dense
    waypoint reference) and both RMSEs are taken over the same reference segment, the mission.
    Remaining differences: LOCAL_POSITION_NED arrives at 50 Hz live (every step in-process) and
    the measurement crosses the MAVLink float32 fields and the frame conversions twice.

    Measured: live 0.0745 m against 0.0729 m in-process (2.2 %; with the earlier yaw weight
    q_psi = 1: 0.0868 against 0.0843 m, the same to the digit over five runs, two of them with two
    busy loops competing for the two cores). (Before the NMPC was driven
    through NLopt's C API, live runs varied from 0.087 to 0.096 m against 0.079 m: a step that took
    long enough let some wall-clock timing into the lockstep flight; see docs/companion.md.)"""
    rc, out = _fly_live(tmp_path, "app_lemniscate")
    s = json.loads((out / "summary.json").read_text())
    assert rc == 0, s
    assert s["end"] == "COMPLETED" and s["fallbacks"] == 0
    cfg = load("companion").sequence
    scn = load("scenario", "app_lemniscate")
    plan = FlightPlan(make_trajectory(scn.reference), scn.duration_s, [0.0, 0.0, 0.0], 0.0,
                      takeoff_speed_mps=cfg.takeoff_speed_mps, takeoff_min_s=cfg.takeoff_min_s, settle_s=cfg.settle_s,
                      land_speed_mps=cfg.land_speed_mps, land_below_m=cfg.land_below_m)
    assert s["plan"]["t_mission"] == pytest.approx(plan.t_mission)
    res = fly(_plan_as_scenario(scn, plan), estimator="aekf", anomaly=s["anomaly"], seed=scn.seed)
    a = res.arrays
    m = (a["t"] >= plan.t_mission - 1e-9) & (a["t"] < plan.t_land - 1e-9)
    err = a["x"][m][:, [6, 8, 10]] - a["ref"][m][:, 1:]
    rmse_in = float(np.sqrt(np.mean((err ** 2).sum(axis=1))))
    rmse_live = s["rmse_mission_m"]
    print(f"mission RMSE live {rmse_live:.4f} m, in-process {rmse_in:.4f} m, timeout ticks {s['timeout_ticks']}")
    assert abs(rmse_live - rmse_in) <= 0.10 * rmse_in

    # the logs: signals flushed, tlog readable by pymavlink with our reports in it
    sig = read_log(out / "signals.csv")
    assert np.sum(sig["phase"] == PHASE_CODES["mission"]) == pytest.approx(scn.duration_s * 100, abs=3)
    assert np.all(np.isfinite(sig["u1"]))
    mf = mavutil.mavlink_connection(str(out / "link.tlog"))
    seen = {}
    while True:
        msg = mf.recv_match()
        if msg is None:
            break
        seen[msg.get_type()] = seen.get(msg.get_type(), 0) + 1
    assert seen.get("SET_ACTUATOR_CONTROL_TARGET", 0) >= len(sig["t_s"])
    assert seen.get("NAMED_VALUE_FLOAT", 0) >= 6 * 5 * 10  # 6 motors at 5 Hz over >10 s
    assert seen.get("ATTITUDE", 0) > 1000 and seen.get("STATUSTEXT", 0) >= 2
    # companion plot LOG
    from companion.cli import main

    assert main(["plot", str(out / "signals.csv")]) == 0
    assert (out / "flight.png").exists() and (out / "trajectory3d.png").exists()


def test_rates_output_flies_and_lands(tmp_path):
    """--output rates (SET_ATTITUDE_TARGET body rates leading the NMPC's X_1 through the
    autopilot's rate loop, + thrust): the simulator's rate loop and allocation fly the hover and the
    flight ends landed and disarmed. The estimator is the EKF there (the autopilot allocates, so
    per-motor fault estimation is off)."""
    rc, out = _fly_live(tmp_path, "app_hover", "--output", "rates", "--duration", "3")
    s = json.loads((out / "summary.json").read_text())
    assert rc == 0 and s["end"] == "COMPLETED", s
    assert s["rmse_mission_m"] < 0.05 and s["estimator"] == "ekf"
    sig = read_log(out / "signals.csv")
    assert np.nanmin(sig["y_z"][sig["phase"] == PHASE_CODES["mission"]]) > 0.6


def test_serial_pty_flight(tmp_path):
    """The same companion over a serial link: simulator on one pty, companion on the other,
    joined like a null-modem cable; a short hover flight completes."""
    out = tmp_path / "serial"
    with PtyPair() as pp:
        with SimProcess(f"{pp.a},921600", "app_hover.yaml", log_path=tmp_path / "sim.log"):
            with CompanionProcess(companion_args(f"{pp.b},921600", "app_hover", out, "--clock", "lockstep",
                                                 "--duration", "2"), log_path=tmp_path / "comp.log") as c:
                rc = c.wait(TIMEOUT)
    s = json.loads((out / "summary.json").read_text())
    assert rc == 0 and s["end"] == "COMPLETED", s
    assert s["rmse_mission_m"] < 0.1
    assert s["link"].get("bad_frames", 0) == 0


def test_live_single_motor_fault_is_isolated_and_reported(tmp_path):
    """Lockstep over UDP: motor 1 loses 30 % of its thrust in the hover; the companion names it (an
    isolation event, sent as a STATUSTEXT), the flight completes and lands."""
    rc, out = _fly_live(tmp_path, "app_motor_fault", name="fault")
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    kinds = [e.get("event") for e in events]
    assert rc == 0, f"exit {rc}; events {kinds}"
    iso = [e for e in events if e.get("event") == "motor_isolated"]
    assert iso and iso[0]["motor"] == 1, f"isolations {iso}; events {kinds}"
    assert iso[0]["theta"] > 0.05, iso[0]
