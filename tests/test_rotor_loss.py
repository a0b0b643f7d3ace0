"""A whole rotor stops: the reference after it, the NMPC's reconfiguration, detection and
isolation in closed loop, refusals, and the live companion against sim-bridge."""
import json
import threading
import time

import numpy as np
import pytest
from pymavlink import mavutil

from companion.base.config import HoverRef, load
from companion.core.model import Model
from companion.core.nmpc import NMPC
from companion.core.pipeline import FTCPipeline
from companion.core.trajectories import HoldThenLand, Hover
from companion.experiments.rotor_loss import aggregate, fly_rotor_loss, validate_args


def test_hold_then_land_holds_descends_and_keeps_the_past():
    before = Hover(HoverRef(type="hover", position_m=[1.0, 2.0, 3.0]))
    tr = HoldThenLand(before, 5.0, [0.3, 0.1, 0.2, 2.0], speed=0.5, z_ground=-0.15)
    assert np.allclose(tr.sample(4.0), [0.0, 1.0, 2.0, 3.0])
    assert np.allclose(tr.sample(9.0), [0.3, 0.1, 0.2, 2.0]) and tr.phase(9.0) == "rotor_loss"
    tr.land(10.0)
    tr.land(12.0)  # a later command keeps the first
    assert tr.t_land == 10.0 and tr.t_touchdown == pytest.approx(10.0 + 2.15 / 0.5)
    assert tr.sample(12.0)[3] == pytest.approx(1.0) and tr.phase(12.0) == "land"
    assert tr.sample(30.0)[3] == pytest.approx(-0.15) and tr.phase(30.0) == "landed"
    assert tr.sample(np.array([4.0, 12.0])).shape == (2, 4)
    with pytest.raises(ValueError, match="landing speed"):
        HoldThenLand(before, 0.0, [0, 0, 0, 1], speed=0.0)


@pytest.mark.parametrize("api", ["c", "python"])
def test_nmpc_pins_a_lost_rotor_and_restores(api):
    model = Model.from_config(load("vehicle"))
    nmpc = NMPC(model, load("controller", "default").model_copy(update={"nlopt_api": api}))
    x = np.zeros(12)
    x[10] = 2.0
    ref = np.array([0.0, 0.0, 0.0, 2.0])
    lost = np.array([True, False, False, False, False, False])
    nmpc.set_lost(lost)
    theta = lost.astype(float)
    u = model.hover_allocation(theta)[0]
    for _ in range(30):
        res = nmpc.solve(x, u, theta, ref)
        assert res.usable, res.message
        u = res.u
    assert u[0] == pytest.approx(model.u_min, abs=1e-6), u
    # the rest hover: the opposite rotor (2) near zero, the other four near m g / 4
    assert np.sum(u) == pytest.approx(model.weight, rel=0.05), u
    assert u[1] < 0.5 and np.all(np.abs(u[2:] - model.weight / 4) < 0.5), u
    assert nmpc.q[0] == nmpc.cfg.q_psi_rotor_lost
    nmpc.set_lost(np.zeros(6, bool))
    assert nmpc.q[0] == nmpc.cfg.q_tracking[0] and np.all(nmpc.ub == model.u_max)
    with pytest.raises(ValueError, match="6 booleans"):
        nmpc.set_lost([True])


def _pipeline():
    from companion.assemble import detector_for, estimator_for
    
    from companion.core.trajectories import make_trajectory

    scn = load("scenario", "motor_sweep_hover")
    model = Model.from_config(load("vehicle", scn.vehicle))
    est, cfg = estimator_for("aekf", model)
    return model, FTCPipeline(model, NMPC(model, load("controller", scn.controller)), make_trajectory(scn.reference),
                              est, detector_for("none"), r_nominal=np.array(cfg.r_diag))


def test_a_loss_that_leaves_no_hover_is_not_declared():
    model, pipe = _pipeline()
    x0 = np.zeros(12)
    x0[10] = 2.0
    pipe.reset(x0)
    pipe.declare_lost(1.0, [0, 2, 4])  # three rotors on one side: the rest cannot hover
    assert not pipe.lost.any() and pipe.rotor_losses == []
    pipe.declare_lost(1.0, [0])
    assert pipe.lost.tolist() == [True] + [False] * 5 and "rotor_lost" in pipe.alerts()
    assert isinstance(pipe.trajectory, HoldThenLand) and pipe.trajectory.t_land == pytest.approx(6.0)
    pipe.reset(x0)
    assert not pipe.lost.any() and not isinstance(pipe.trajectory, HoldThenLand)


@pytest.mark.parametrize("rotors,reference", [([3], "hover"), ([6], "lemniscate"), ([1, 2], "hover")])
def test_stopped_rotor_is_isolated_survived_and_landed(rotors, reference):
    """The paper's plant, AEKF behind the ESN detector: the rotor stops at 5 s; it is named (only it)
    within 0.5 s (a pair, found by the adaptive law once the other estimates fall below a quarter
    of the stopped level, within 1 s: docs/rotor_loss.md), the vehicle holds within 1 m from 3 s
    after and lands upright below 1 m/s."""
    s = fly_rotor_loss({"reference": reference, "plant": "paper", "rotors": rotors, "seed": 2001})["summary"]
    seen = {k: s[k] for k in ("declarations", "detection_s", "survived", "max_hold_error_m", "touchdown_speed_mps",
                              "touchdown_tilt_deg", "max_yaw_excursion_rad")}
    assert s["survived"] and s["isolation_correct"] and s["false_declarations"] == 0, seen
    assert s["detection_s"] is not None and s["detection_s"] <= (0.5 if len(rotors) == 1 else 1.0), seen
    assert s["max_hold_error_m"] <= 1.0, seen
    assert s["landed_upright"] and s["touchdown_speed_mps"] < 1.0, seen
    if len(rotors) == 2:
        assert s["max_yaw_excursion_rad"] <= 0.2, seen


def test_healthy_flight_declares_nothing():
    s = fly_rotor_loss({"reference": "lemniscate", "plant": "paper", "rotors": [], "seed": 2150})["summary"]
    assert s["survived"] and s["declarations"] == [] and s["false_declarations"] == 0, s
    agg = aggregate([s])
    assert agg["healthy"]["flights"] == 1 and agg["healthy"]["flight_s"] == pytest.approx(25.0)


@pytest.mark.parametrize("args,msg", [
    (dict(rotors=[0]), "--rotors: rotor 0 is out of range"),
    (dict(rotors=[2, 2]), "listed twice"),
    (dict(trials=0), "--trials"),
    (dict(reference="circle"), "--reference: unknown reference 'circle'"),
    (dict(plant="moon"), "--plant: unknown plant 'moon'"),
    (dict(healthy_s=float("nan")), "--healthy"),
])
def test_bad_arguments_are_refused_by_name(args, msg):
    kw = dict(rotors=[1], trials=1, reference="hover", plant="paper", healthy_s=0.0)
    kw.update(args)
    with pytest.raises(ValueError, match=msg):
        validate_args(**kw)


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_live_rotor_stopped_by_inject_failure_is_declared_and_landed(tmp_path, clock):
    """Lockstep or real time over UDP: the ground-station link stops rotor 4 with MAV_CMD_INJECT_FAILURE 7 s
    after arming; the companion reports it lost (event and STATUSTEXT), flies the rest in its
    rotor-loss mode (the log's phase), lands and disarms."""
    from companion.app.logs import PHASE_CODES, read_log
    from companion.base.net import free_udp_port
    from sim_bridge.process import SimProcess
    from tests.harness.processes import CompanionProcess, companion_args

    port, gcs = free_udp_port(), free_udp_port()
    out = tmp_path / "live"
    sent = {}
    stop = threading.Event()

    def operator():
        m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs}", source_system=255)
        armed_ms = None
        while not stop.is_set():
            msg = m.recv_match(blocking=True, timeout=0.5)
            if msg is None:
                continue
            if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 1 and msg.base_mode & 128:
                armed_ms = armed_ms if armed_ms is not None else sent.get("last_ms")
            if hasattr(msg, "time_boot_ms"):
                sent["last_ms"] = msg.time_boot_ms
                if armed_ms is not None and "at_ms" not in sent and msg.time_boot_ms >= armed_ms + 7000:
                    m.mav.command_long_send(1, 1, 420, 0, 101, 1, 4, 0, 0, 0, 0)
                    sent["at_ms"] = msg.time_boot_ms
            if msg.get_type() == "COMMAND_ACK" and msg.command == 420:
                sent["ack"] = msg.result
        m.close()

    th = threading.Thread(target=operator, daemon=True)
    with SimProcess(f"udpout:127.0.0.1:{port}", "app_rotor_loss.yaml", clock=clock, gcs_port=gcs,
                    log_path=tmp_path / "sim.log"):
        th.start()
        with CompanionProcess(companion_args(f"udpin:127.0.0.1:{port}", "app_rotor_loss", out, "--clock", clock),
                              log_path=tmp_path / "companion.log") as c:
            rc = c.wait(180)
        stop.set()
        th.join(5)
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    kinds = [e.get("event") for e in events]
    assert "at_ms" in sent and sent.get("ack") == 0, f"injection {sent}; events {kinds}"
    lost = [e for e in events if e.get("event") == "rotor_lost"]
    assert lost and lost[0]["motor"] == 4, f"rotor_lost {lost}; events {kinds}"
    assert rc == 0, f"exit {rc}; events {kinds}"
    a = read_log(out / "signals.csv")
    assert np.any(a["phase"] == PHASE_CODES["rotor_loss"]), "no rotor_loss phase in the log"
    assert "disarmed" in kinds, kinds
