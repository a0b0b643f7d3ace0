"""Time-stamped fusion in the pipeline (observe / command): rows fused at their own time, late
rows dropped, gaps predicted with the commands that were in force."""
import copy

import numpy as np
import pytest


from companion.base.config import load
from companion.core.nmpc import NMPC
from companion.core.pipeline import FTCPipeline
from companion.core.trajectories import make_trajectory
from companion.assemble import detector_for, estimator_for
from companion.experiments.flight import initial_state
from sim_bridge.physics import FaultSchedule, Plant


def _setup(model, seed=3, scenario="lemniscate", fault=0.2):
    scn = load("scenario", scenario)
    traj = make_trajectory(scn.reference)
    x0 = initial_state(scn, traj)
    plant = Plant(model_vehicle(), scn.plant, FaultSchedule.constant(fault, 6, 1.0), seed=seed, x0=x0)
    est, est_cfg = estimator_for("aekf", model)
    pipe = FTCPipeline(model, NMPC(model, load("controller", "default")), traj, est, detector_for("none"),
                       r_nominal=np.array(est_cfg.r_diag))
    return plant, pipe, x0


def model_vehicle():
    

    return load("vehicle")


def test_observe_then_command_is_step(model):
    """On the grid, observe + command is exactly step (the in-process and lockstep path)."""
    plant, a, x0 = _setup(model)
    b = copy.deepcopy(a)
    a.reset(x0)
    b.reset(x0, t=0.0)
    for k in range(1, 60):
        t = k * model.dt
        y = plant.measure()
        oa = a.step(t, y, budget_ms=float("inf"))
        assert b.observe(t, y)
        ob = b.command(t, budget_ms=float("inf"))
        assert np.array_equal(oa.u, ob.u) and np.array_equal(oa.x_hat, ob.x_hat)
        assert np.array_equal(oa.theta_hat, ob.theta_hat)
        plant.step(oa.u, model.dt)


def test_late_rows_are_dropped_and_gaps_predicted(model):
    plant, p, x0 = _setup(model)
    p.reset(x0, t=0.0)
    ys = {}
    for k in range(1, 40):
        t = k * model.dt
        ys[k] = plant.measure()
        if k % 4 == 0:  # every fourth row arrives; the others are lost
            assert p.observe(t, ys[k])
        out = p.command(t, budget_ms=float("inf"))
        plant.step(out.u, model.dt)
    assert p.t_est == pytest.approx(36 * model.dt)
    # an old row (before the estimate) is dropped and counted, the estimate untouched
    x_before = p.x_hat.copy()
    assert not p.observe(35 * model.dt, ys[35])
    assert not p.observe(36 * model.dt, ys[36])  # the same instant again
    assert p.n_late_rows == 2 and np.array_equal(p.x_hat, x_before)
    # the command plans from the estimate predicted to its time (3 steps past t_est here)
    x_pred = p.predicted_state(39 * model.dt)
    assert not np.array_equal(x_pred, p.x_hat)
    assert np.linalg.norm(x_pred[[6, 8, 10]] - plant.state[[6, 8, 10]]) < 0.05


def test_a_gap_is_predicted_with_the_commands_in_force(model):
    """A row three steps after the estimate: three filter steps, the first two without a
    measurement, each with the command that acted over that step (issued inside it)."""
    plant, p, x0 = _setup(model)
    p.reset(x0, t=0.0)
    est0 = copy.deepcopy(p.estimator)
    us = [model.hover_thrust() + 0.01 * i for i in range(3)]
    for i, u in enumerate(us):  # commands issued 3 ms into each step (a real-time tick)
        p._u_log.append((i * model.dt + 0.003, u))
    y = plant.measure()
    assert p.observe(3 * model.dt, y)
    nan = np.full(9, np.nan)
    for i, u in enumerate(us):
        x, th = est0.step(y if i == 2 else nan, u, p.r_nominal)
    assert np.allclose(p.x_hat, x) and np.allclose(p.theta_hat, np.clip(th, 0, 1))


@pytest.mark.parametrize("plant_preset", [None, "realistic"])
def test_the_preparation_changes_no_command(model, plant_preset):
    """FTCPipeline.prepare (the live loop's work between a setpoint and the next telemetry: the
    detector's advance, the estimator's time update) computes what the next observe would, so a
    flight with it flies the same commands bit for bit: on rows on the grid, after a lost row (a
    gap), a late row, a row of NaN, a fault seeded and a command replaced (set_applied) between the
    preparation and the row, each of which makes observe compute its own."""
    plant, a, x0 = _setup(model)
    est, cfg = estimator_for("aekf", model, plant=plant_preset)
    a.estimator, a.detector = est, detector_for("esn")
    a.__post_init__()  # the pipeline's own set-up for this estimator (isolator, NMPC variants)
    b = copy.deepcopy(a)
    a.reset(x0, t=0.0)
    b.reset(x0, t=0.0)
    n = 0
    rng = np.random.default_rng(3)
    for k in range(1, 160):
        t = k * model.dt
        y = plant.measure()
        # the vertical velocity a rotor-level plant measures, fused there (every 7th row without)
        vz = None if plant_preset is None or k % 7 == 0 else plant.state[11] + 0.05 * rng.standard_normal()
        if k % 37 == 0:
            continue  # a lost row: the next one closes a gap of two steps
        if k % 41 == 0:
            y = np.full(9, np.nan)
        for p in (a, b):
            assert p.observe(t, y, vz=vz)
            if k % 29 == 0:
                assert not p.observe(t - 0.5 * model.dt, y, vz=vz)  # late: dropped
        outs = [p.command(t + 0.003, budget_ms=float("inf")) for p in (a, b)]
        for o in outs[1:]:
            assert np.array_equal(o.u, outs[0].u), f"step {k}: commands differ"
            assert np.array_equal(o.x_hat, outs[0].x_hat) and np.array_equal(o.theta_hat, outs[0].theta_hat)
            assert np.array_equal(o.flags, outs[0].flags)
        u = outs[0].u
        if k % 23 == 0:  # the autopilot's allocation changed what the motors got
            u = np.clip(u * 0.99, model.u_min, model.u_max)
            for p in (a, b):
                p.set_applied(u)
        if k % 31 == 0:
            b.prepare()  # prepared, then the fault estimate is seeded: observe must make its own
            for p in (a, b):
                p.estimator.seed_fault(np.full(model.n_motors, 0.05))
        elif k % 23 != 1:
            b.prepare()
        n += 1
        plant.step(u, model.dt)
    for name in ("x", "P", "S", "Upsilon", "theta_internal"):
        assert np.array_equal(getattr(a.estimator, name), getattr(b.estimator, name)), name
    b.detector.advance()
    a.detector.advance()
    assert np.array_equal(a.detector.pred, b.detector.pred)
    assert np.array_equal(a.detector.predictor.Wout, b.detector.predictor.Wout)
    # the preparation was used, and was not where it could not be
    assert a.estimator.n_prepared == 0
    assert 0.8 * n < b.estimator.n_prepared < n, (b.estimator.n_prepared, n)
    # and on the rotor-level plant the measured vertical velocity was fused on the rows with one
    fused = b.estimator.n_vz_fused
    assert fused == a.estimator.n_vz_fused and (fused == 0 if plant_preset is None else 0.7 * n < fused < n), fused


@pytest.mark.parametrize("booked", [True, False])
def test_a_late_command_acts_from_when_it_was_written(model, booked):
    """A companion stopped for 0.3 s between its telemetry and its setpoint: the autopilot holds
    the command before for those 30 steps. Told when the late command acts
    (command_acts_from), the estimator fuses the 30 rows of the stop with the command that did
    act and learns no fault; booked at its planned time instead (the code before), the same
    rows teach it faults of a few tenths on healthy motors."""
    plant, p, x0 = _setup(model, seed=5, scenario="hover", fault=0.0)
    p.reset(x0, t=0.0)
    dt = model.dt
    u_held = None
    for k in range(1, 200):
        t = k * dt
        assert p.observe(t, plant.measure())
        u = p.command(t + 0.003, budget_ms=float("inf")).u
        if k == 150:  # this step's setpoint is written 0.3 s late, and it is a different one
            u = np.clip(u + 0.4 * np.array([1.0, -1.0, -1.0, 1.0, 1.0, -1.0]), model.u_min, model.u_max)
            p.set_applied(u)
            if booked:
                assert p.command_acts_from(t + 0.303)
                assert not p.command_acts_from(t + 0.1)  # never earlier than booked
            for _ in range(30):  # the stop: the autopilot holds the last command it was given
                plant.step(u_held, dt)
                t += dt
                assert p.observe(t, plant.measure())
            theta_after_stop = p.theta_hat.copy()
            break
        u_held = u
        plant.step(u, dt)
    worst = float(np.abs(theta_after_stop).max())
    if booked:
        assert worst < 0.05, theta_after_stop
    else:
        assert worst > 0.15, theta_after_stop
