"""Resting on the ground: the ground carries what the thrust does not, a force no model here has.
Fault estimation holds while the vehicle rests (``FTCPipeline.set_ground_contact``, set by the live
companion's landing check), so the last half second of a landing is not read as lost motors."""
import json

import numpy as np
import pytest

from companion.app.logs import PHASE_CODES, read_log
from companion.assemble import detector_for, estimator_for
from companion.base.config import WaypointsRef, load
from companion.base.net import free_udp_port
from companion.core.model import NX, PZ, Model
from companion.core.pipeline import FTCPipeline
from companion.core.trajectories import make_trajectory
from companion.experiments.controllers import make_controller
from sim_bridge.plant.faults import FaultSchedule
from sim_bridge.plants import controller_vehicle, make_plant
from sim_bridge.process import SimProcess
from tests.harness.processes import CompanionProcess, companion_args, read_events

VEH = controller_vehicle("realistic", load("vehicle"))
MODEL = Model.from_config(VEH)
LANDED_Z_M = load("companion").sequence.landed_z_m


def _landing(guard: bool, seed: int = 0, h0: float = 0.5, t_end: float = 3.0):
    """In-process, the realistic plant: hold 0.5 m for 0.5 s, then down at 0.5 m/s to 0.15 m below
    the ground (as the live plan's landing reference ends) and on it until t_end. With ``guard`` the
    pipeline is told of the contact as the live companion's landing check tells it (the estimate
    below ``landed_z_m``). Returns the pipeline and per step (t, on the ground, max theta estimate,
    min command, max command)."""
    ref = make_trajectory(WaypointsRef(type="waypoints", waypoints=[
        {"t_s": 0.0, "position_m": [0.0, 0.0, h0]}, {"t_s": 0.5, "position_m": [0.0, 0.0, h0]},
        {"t_s": 0.5 + (h0 + 0.15) / 0.5, "position_m": [0.0, 0.0, -0.15]}]))
    x0 = np.zeros(NX)
    x0[PZ] = h0
    plant = make_plant("realistic", VEH, load("scenario", "hover_realistic").plant, FaultSchedule([], 6), seed=seed, x0=x0)
    est, cfg = estimator_for("aekf", MODEL, plant="realistic")
    pipe = FTCPipeline(MODEL, make_controller("nmpc", MODEL, load("controller"), None), ref, est, detector_for("esn"),
                       r_nominal=np.array(cfg.r_diag))
    pipe.reset(x0)
    rows = []
    for k in range(int(round(t_end / MODEL.dt))):
        t = k * MODEL.dt
        out = pipe.step(t, plant.measure(), vz=plant.vz_measured)
        plant.step(out.u, MODEL.dt)
        if guard:
            pipe.set_ground_contact(t > 0.5 and out.x_hat[PZ] < LANDED_Z_M)
        rows.append((t, plant.on_ground, out.theta_hat.max(), out.u.min(), out.u.max()))
    return pipe, np.array(rows, float)


@pytest.mark.parametrize("seed", [0, 1])
def test_resting_on_the_ground_is_not_read_as_lost_motors(seed):
    """Without the contact held, the estimates climb to a stopped rotor within the second on the
    ground and the NMPC drives the motors from 0 to over 5 N there (measured, seed 0: estimate 1.0,
    a rotor named lost, commands 0-5.5 N); held, they stay at what the air left (0.07) and the
    commands stay near the hover's."""
    for guard in (False, True):
        pipe, a = _landing(guard, seed)
        ground = a[:, 1] > 0
        assert ground.any() and a[ground, 0][0] < 2.0, "the vehicle did not reach the ground"
        first = np.flatnonzero(ground)[0]
        air = a[first - 10, 2]  # the estimate just before the contact (held from the last centimetres)
        on = a[first:]
        if not guard:
            assert on[:, 2].max() > 0.5 or pipe.any_lost, f"the hazard is gone without the guard: {on[:, 2].max()}"
            continue
        assert not pipe.any_lost and not pipe.isolations, (pipe.rotor_losses, pipe.isolations)
        assert on[:, 2].max() <= air + 0.02, (air, on[:, 2].max())
        assert on[:, 3].min() > 1.0 and on[:, 4].max() < 4.5, (on[:, 3].min(), on[:, 4].max())
        assert pipe.estimator.adaptation_held and pipe.on_ground
        pipe.reset(np.zeros(NX))
        assert not pipe.on_ground and not pipe.estimator.adaptation_held


def test_a_held_adaptation_filters_the_state_and_keeps_the_faults():
    """While held, theta, the disturbance and S stay, the state is still filtered; let go, the law
    runs again from Upsilon = 0 (not propagated while held)."""
    est, _ = estimator_for("aekf", MODEL, plant="realistic")
    x0 = np.zeros(NX)
    x0[PZ] = 1.0
    est.reset(x0)
    u = 0.8 * MODEL.hover_thrust()  # under the weight, and nothing moves: what the ground makes
    y = np.zeros(9)
    y[-1] = 1.0  # (z is the last measured channel)

    def steps(n):
        for _ in range(n):
            est.step(y, u, vz=0.0)

    steps(150)  # past the fault warm-up: the law adapts
    th0, s0, ups0, d0 = est.theta_internal.copy(), est.S.copy(), est.Upsilon.copy(), est.disturbance_raw.copy()
    est.hold_adaptation(True)
    x_before = est.x.copy()
    steps(50)
    assert np.array_equal(est.theta_internal, th0) and np.array_equal(est.S, s0)
    assert np.array_equal(est.Upsilon, ups0) and np.array_equal(est.disturbance_raw, d0)
    assert not np.array_equal(est.x, x_before)  # the state is still filtered
    est.hold_adaptation(False)
    assert not est.Upsilon.any()
    steps(20)
    assert not np.array_equal(est.theta_internal, th0)  # the law runs again
    ekf, _ = estimator_for("ekf", MODEL, plant="realistic")
    ekf.hold_adaptation(True)  # no law to hold: a no-op
    assert not ekf.adaptation_held


def test_a_live_healthy_flight_reports_no_motor_fault_at_takeoff_or_landing(tmp_path):
    """Lockstep over UDP on the realistic plant, the healthy vehicle's takeoff, hover and landing:
    no motor fault, isolation, lost rotor or controller alert from the takeoff to the disarm, and
    the commands stay near the hover's on the ground. Measured before (seeds 0-2, the same flight):
    before the contact was held, 3-6 motors reported in the 0.2 s before the touchdown was declared
    (estimates up to 0.68-1.0), commands from 0 to 7.2 N on the ground, and in one of four flights
    rotor 5 named lost and the estimator failsafe on the ground; before the
    start-up's identification was waited for, 2-6 motors reported 1.0-1.3 s after the takeoff, and
    "fault estimate outside [0, 1]" alerts with them (seeds 0-5)."""
    port = free_udp_port()
    out = tmp_path / "land"
    with SimProcess(f"udpout:127.0.0.1:{port}", None, clock="lockstep", extra=["--plant", "realistic", "--seed", "0"],
                    log_path=tmp_path / "sim.log"):
        with CompanionProcess(companion_args(f"udpin:127.0.0.1:{port}", "hover_realistic", out, "--clock", "lockstep",
                                             "--duration", "4"), log_path=tmp_path / "comp.log") as c:
            rc = c.wait(300)
    s = json.loads((out / "summary.json").read_text())
    events = read_events(out)
    assert rc == 0 and s["end"] == "COMPLETED", (rc, s["end"], [e["event"] for e in events])
    sig = read_log(out / "signals.csv")
    landing = sig["phase"] >= PHASE_CODES["land"]
    said = [(e["event"], e.get("text"), e["t"]) for e in events
            if e["event"] in ("motor_fault", "motor_isolated", "rotor_lost", "controller_alert")]
    assert not said, said
    assert any(e["event"] == "touchdown" for e in events)
    u = np.column_stack([sig[f"u{i}"] for i in range(1, 7)])[landing]
    assert u.min() > 1.0 and u.max() < 4.5, (u.min(), u.max())
