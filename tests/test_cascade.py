"""The PX4-style cascaded baseline: trim, loop steps, desaturation, bad input, closed loop."""
import math

import numpy as np
import pytest

from companion.base.config import ConfigError, load, PlantConfig, resolve
from companion.core.cascade import Allocator, CascadeStatus, PX4Cascade
from companion.core.nmpc import SolveStatus
from companion.experiments.controllers import CascadeSolver, make_controller
from companion.experiments.flight import fly
from sim_bridge.physics import Plant


@pytest.fixture(scope="module")
def cfg():
    return load("cascade")


def _hover_state(z=2.0):
    x = np.zeros(12)
    x[10] = z
    return x


def test_hover_trim_is_equal_thrust_and_zero_torque(model, cfg):
    c = PX4Cascade(model, cfg)
    for _ in range(50):  # and it stays there: nothing integrates at the trim
        out = c.update(_hover_state(), np.array([0.0, 0.0, 2.0]), 0.0)
    assert out.status is CascadeStatus.OK
    np.testing.assert_allclose(out.u, model.weight / model.n_motors, rtol=1e-9)
    np.testing.assert_allclose(out.wrench, [model.weight, 0.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(model.A @ out.u, [model.weight, 0, 0, 0], atol=1e-9)


def test_tilt_and_thrust_follow_the_desired_acceleration(model, cfg):
    # a position error north (x) must tilt the thrust north: the model's x'' has cos(phi) sin(theta)
    c = PX4Cascade(model, cfg)
    out = c.update(_hover_state(), np.array([1.0, 0.0, 2.0]), 0.0)
    assert out.attitude_sp[1] > 0.0 and abs(out.attitude_sp[0]) < 1e-12
    out = PX4Cascade(model, cfg).update(_hover_state(), np.array([0.0, 1.0, 2.0]), 0.0)
    assert out.attitude_sp[0] < 0.0  # y (west) needs a negative roll in the z-up frame
    phi, theta, T = PX4Cascade.attitude_from_thrust(np.array([3.0, -2.0, 14.0]), 0.4)
    b = np.array([math.cos(phi) * math.sin(theta) * math.cos(0.4) + math.sin(phi) * math.sin(0.4),
                  math.cos(phi) * math.sin(theta) * math.sin(0.4) - math.sin(phi) * math.cos(0.4),
                  math.cos(phi) * math.cos(theta)])
    np.testing.assert_allclose(b * T, [3.0, -2.0, 14.0], atol=1e-12)


def _fly_inner(model, vehicle, cfg, kind, sp, seconds):
    plant = Plant(vehicle, PlantConfig(), x0=_hover_state(10.0))
    c = PX4Cascade(model, cfg)
    hist = []
    for _ in range(int(seconds / model.dt)):
        x = plant.state
        if kind == "attitude":
            out = c.attitude_step(x, sp, model.weight / (math.cos(x[0]) * math.cos(x[2])))
        else:
            out = c.update(x, sp, 0.0)
        plant.step(out.u, model.dt)
        hist.append(plant.state.copy())
    return np.array(hist)


def test_attitude_step_settles(model, vehicle, cfg):
    h = _fly_inner(model, vehicle, cfg, "attitude", np.array([math.radians(10), 0.0, 0.0]), 1.5)
    phi = h[:, 0] / math.radians(10)
    t = np.arange(1, len(phi) + 1) * model.dt
    assert phi.max() < 1.15  # overshoot below 15 %
    assert np.all(np.abs(phi[t >= 0.5] - 1.0) < 0.05)  # within 5 % from 0.5 s (measured: 0.22 s)


def test_position_step_settles(model, vehicle, cfg):
    h = _fly_inner(model, vehicle, cfg, "position", np.array([1.0, 0.0, 10.0]), 8.0)
    t = np.arange(1, len(h) + 1) * model.dt
    assert h[:, 6].max() < 1.25  # measured 12 % overshoot
    assert np.all(np.abs(h[t >= 6.0, 6] - 1.0) < 0.05)  # measured: within 5 % from 4 s
    assert np.all(np.abs(h[:, 10] - 10.0) < 0.1) and np.all(np.abs(h[:, 8]) < 1e-6)


def test_desaturation_keeps_roll_and_pitch_and_cuts_yaw_first(model):
    al = Allocator(model.A, model.u_min, model.u_max, 0.15)
    w = np.array([44.0, 1.2, -0.8, 0.2])  # near full thrust: the plain pseudo-inverse leaves [0, 8]
    raw = al.P @ w
    assert raw.max() > model.u_max
    u = al.allocate(w)
    assert np.all(u >= model.u_min) and np.all(u <= model.u_max)
    got = model.A @ u
    np.testing.assert_allclose(got[1:3], w[1:3], atol=1e-9)  # roll and pitch torque kept
    assert got[0] < w[0]  # paid for with thrust
    clipped = model.A @ np.clip(raw, model.u_min, model.u_max)
    assert np.max(np.abs(clipped[1:3] - w[1:3])) > 0.05  # what plain clipping would have lost
    # a yaw demand beyond what is left is cut, roll and pitch still kept (without the headroom
    # PX4 grants yaw above u_max, which the final clip takes back from every axis)
    w2 = np.array([30.0, 1.5, 0.0, 2.0])
    got2 = model.A @ Allocator(model.A, model.u_min, model.u_max, 0.0).allocate(w2)
    np.testing.assert_allclose(got2[1:3], w2[1:3], atol=1e-9)
    assert 0.0 <= got2[3] < w2[3]



def test_saturated_allocation_is_reported(model, cfg):
    c = PX4Cascade(model, cfg)
    out = c.rate_step(_hover_state(), np.array([20.0, 0.0, 0.0]), model.weight)  # far beyond authority
    assert "allocation saturated" in out.message and "roll" in out.message
    assert np.all(out.u >= model.u_min) and np.all(out.u <= model.u_max)
    assert c.sat_pos[0] and not c.sat_neg[0]  # the roll integrator now stops growing that way
    assert PX4Cascade(model, cfg).rate_step(_hover_state(), np.zeros(3), model.weight).message == ""


def test_nan_input_gives_hover_trim_and_a_failure_status(model, cfg):
    c = PX4Cascade(model, cfg)
    c.update(_hover_state(), np.array([0.5, 0.0, 2.0]), 0.0)  # build up some integrator
    before = (c.vel_int.copy(), c.rate_int.copy())
    x = _hover_state()
    x[3] = np.nan
    out = c.update(x, np.array([0.0, 0.0, 2.0]), 0.0)
    assert out.status is CascadeStatus.INVALID_INPUT and "state" in out.message
    np.testing.assert_allclose(out.u, model.hover_thrust())
    np.testing.assert_array_equal(c.vel_int, before[0])
    np.testing.assert_array_equal(c.rate_int, before[1])
    out = c.update(_hover_state(), np.array([np.inf, 0.0, 2.0]), 0.0)
    assert out.status is CascadeStatus.INVALID_INPUT and "position setpoint" in out.message
    out = c.update(np.zeros(5), np.zeros(3), 0.0)
    assert out.status is CascadeStatus.INVALID_INPUT and "mis-shaped" in out.message
    # through the pipeline's interface
    s = CascadeSolver(model, cfg)
    ref = np.tile([0.0, 0.0, 0.0, 2.0], (3, 1))
    res = s.solve(x, model.hover_thrust(), np.zeros(6), ref)
    assert res.status is SolveStatus.INVALID_INPUT and not res.usable
    assert np.all(np.isfinite(res.u)) and np.all((res.u >= model.u_min) & (res.u <= model.u_max))
    res = s.solve(_hover_state(), model.hover_thrust(), np.zeros(6), np.full((3, 4), np.nan))
    assert res.status is SolveStatus.INVALID_INPUT and np.all(np.isfinite(res.u))
    ok = s.solve(_hover_state(), model.hover_thrust(), np.zeros(6), ref)
    assert ok.status is SolveStatus.CONVERGED


def test_the_cascade_is_fault_unaware(model, cfg):
    ref = np.tile([0.0, 0.3, 0.0, 2.0], (3, 1))
    a = CascadeSolver(model, cfg).solve(_hover_state(), model.hover_thrust(), np.zeros(6), ref)
    b = CascadeSolver(model, cfg).solve(_hover_state(), model.hover_thrust(), np.full(6, 0.4), ref)
    np.testing.assert_array_equal(a.u, b.u)


def test_the_px4_defaults_file_holds_px4s_defaults():
    d = load("cascade", "cascade_px4_defaults.yaml")
    p, a, r = d.position, d.attitude, d.rate
    assert (p.mpc_xy_p, p.mpc_xy_vel_p_acc, p.mpc_xy_vel_i_acc, p.mpc_xy_vel_d_acc) == (0.95, 1.8, 0.4, 0.2)
    assert (p.mpc_z_p, p.mpc_z_vel_p_acc, p.mpc_z_vel_i_acc, p.mpc_z_vel_d_acc) == (1.0, 4.0, 2.0, 0.0)
    assert (a.mc_roll_p, a.mc_pitch_p, a.mc_yaw_p) == (6.5, 6.5, 2.8)
    assert (r.mc_rollrate_p, r.mc_rollrate_i, r.mc_rollrate_d) == (0.15, 0.2, 0.003)
    assert (r.mc_pitchrate_p, r.mc_pitchrate_i, r.mc_pitchrate_d) == (0.15, 0.2, 0.003)
    assert (r.mc_yawrate_p, r.mc_yawrate_i, r.mc_rr_int_lim) == (0.2, 0.1, 0.3)
    # the tuned set differs only where docs/baseline.md says it does
    t = load("cascade")
    assert t.position == d.position and t.allocation == d.allocation
    assert (t.attitude.mc_roll_p, t.attitude.mc_pitch_p, t.attitude.mc_yaw_p) == (10.0, 10.0, 2.8)
    changed = {k for k, v in t.rate.model_dump().items() if v != getattr(d.rate, k)}
    assert changed == {"mc_rollrate_p", "mc_pitchrate_p", "mc_yawrate_p", "mc_yawrate_i"}


def test_config_errors_name_the_file_and_the_key(tmp_path):
    good = load("cascade")
    assert good.rate.mc_rollrate_p > 0
    text = resolve("cascade.yaml").read_text()
    bad = tmp_path / "bad.yaml"
    bad.write_text(text.replace("mc_roll_p:", "mc_rol_p:"))
    with pytest.raises(ConfigError, match=r"bad.yaml.*attitude.mc_rol_p.*unknown key"):
        load("cascade", bad)
    bad.write_text(text.replace("mpc_thr_min: 0.12", "mpc_thr_min: 1.5"))
    with pytest.raises(ConfigError, match=r"position.mpc_thr_min"):
        load("cascade", bad)
    with pytest.raises(ValueError, match="unknown controller kind 'pid'"):
        make_controller("pid", None)


def test_lemniscate_with_the_true_state(cfg):
    # Measured: RMSE 0.250 m, max tilt 15 deg (the NMPC on the same flight: 0.25 m). The bound
    # leaves 20 % for numerical differences between machines and small gain changes; a cascade
    # that lags the moving reference (without feedforward: measured 1.66 m) or oscillates fails it.
    scn = load("scenario", "lemniscate")
    res = fly(scn, load("controller", "default"), estimator="truth", controller_kind="px4-cascade", cascade=cfg)
    s = res.summary
    assert not s["crashed"] and s["fallbacks"] == 0
    assert s["rmse_xyz_m"] < 0.30
    assert s["max_tilt_deg"] < 25.0
    assert s["controller"] == "px4-cascade" and s["controller_kind"] == "px4-cascade"
    u = res.arrays["u"]
    assert np.all(np.isfinite(u)) and u.min() >= 0.0 and u.max() <= 8.0


def test_flight_cli_selects_the_cascade(tmp_path, capsys):
    import json

    from companion.cli import main

    out = tmp_path / "f"
    assert main(["experiment", "flight", "--scenario", "hover", "--controller-kind", "px4-cascade",
                 "--estimator", "aekf", "--out", str(out), "--no-plots"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["controller_kind"] == "px4-cascade" and s["estimator"] == "aekf" and not s["crashed"]
    assert s["final_error_m"] < 0.05
    rec = json.loads((out / "config.json").read_text())
    assert rec["controller_kind"] == "px4-cascade" and rec["controller"]["rate"]["mc_rollrate_p"] == load("cascade").rate.mc_rollrate_p
    bad = tmp_path / "bad.yaml"
    bad.write_text("position: {}\n")
    assert main(["experiment", "flight", "--scenario", "hover", "--controller-kind", "px4-cascade",
                 "--cascade-config", str(bad), "--out", str(tmp_path / "g")]) == 2
    assert "bad.yaml" in capsys.readouterr().err


def test_allocation_is_the_pseudo_inverse_when_it_fits_and_always_in_bounds(model):
    rng = np.random.default_rng(7)
    for headroom in (0.15, 0.0):
        al = Allocator(model.A, model.u_min, model.u_max, headroom)
        n_fit = 0
        for _ in range(2000):
            w = np.array([rng.uniform(0, 50), *rng.normal(0, [1.0, 1.0, 0.1])])
            u = al.allocate(w)
            assert np.all(np.isfinite(u)) and np.all(u >= model.u_min) and np.all(u <= model.u_max)
            raw, no_yaw = al.P @ w, al.P[:, :3] @ w[:3]
            fits = [np.all((v >= model.u_min) & (v <= model.u_max)) for v in (raw, no_yaw)]
            if all(fits):  # (PX4 desaturates thrust, roll and pitch before yaw is added)
                n_fit += 1
                np.testing.assert_allclose(u, raw, atol=1e-12)  # nothing to desaturate: untouched
            elif headroom == 0.0:
                # without yaw headroom the steps end in bounds, so the final clip changes nothing:
                # desaturation only gives up thrust and torque, never adds any (with PX4's headroom
                # the clip of what yaw left above u_max can, as in PX4)
                got = model.A @ u
                assert got[0] <= w[0] + 1e-9
                assert np.all(np.abs(got[1:]) <= np.abs(w[1:]) + 1e-9)
        assert n_fit > 200  # both branches exercised
