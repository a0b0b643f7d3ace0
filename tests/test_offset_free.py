"""Offset-free flight and latency compensation: the estimator's disturbance (an external
acceleration the NMPC's prediction uses), the measurement delay and motor lag the estimator
compensates, and the plant switch of the experiments. Seeded; no timing assertions."""
from __future__ import annotations

import numpy as np
import pytest

from companion.base.config import ConfigError, load
from companion.core.estimation import make_estimator
from companion.core.model import MEAS_IDX, Model
from companion.core.nmpc import NMPC

VEH = load("vehicle")
MODEL = Model.from_config(VEH)
A_PINV = np.linalg.pinv(MODEL.A)


def _hover_thrust_sum(nmpc, d, api):
    nmpc.nlopt_api = api
    nmpc.reset()
    x = np.zeros(12)
    x[10] = 1.0
    u = MODEL.hover_thrust()
    for _ in range(30):
        r = nmpc.solve(x, u, np.zeros(6), np.array([0.0, 0.0, 0.0, 1.0]), disturbance=d)
        u = r.u
    return float(u.sum()), r


@pytest.mark.parametrize("api", ["c", "python"])
def test_nmpc_cancels_a_downward_disturbance(api):
    nmpc = NMPC(MODEL, load("controller", "default"))
    if api == "c" and nmpc.nlopt_api != "c":
        pytest.skip("NLopt's C API not available")
    base, _ = _hover_thrust_sum(nmpc, None, api)
    down, r = _hover_thrust_sum(nmpc, [0.0, 0.0, -1.0], api)
    assert base == pytest.approx(MODEL.weight, rel=1e-3)
    assert down - base == pytest.approx(MODEL.mass * 1.0, rel=0.02)  # m * 1 m/s^2 more thrust
    assert np.all(np.isfinite(r.u))
    # a non-finite disturbance is ignored, not propagated
    bad, r = _hover_thrust_sum(nmpc, [np.nan, 0.0, 0.0], api)
    assert bad == pytest.approx(base, rel=1e-6)


def _fly_open_loop(cfg, d_true, n=600, delay=0, seed=3):
    """The model itself as plant with an external acceleration d_true, a PD hold on the truth,
    the measurement ``delay`` steps old; returns the estimator, truth and estimates."""
    est = make_estimator(MODEL, cfg)
    p = np.zeros(9)
    p[:len(MODEL.params)] = MODEL.params
    p[6:9] = d_true
    plant = Model(p, MODEL.A, MODEL.dt, MODEL.u_min, MODEL.u_max)
    x = np.zeros(12)
    x[10] = 5.0
    est.reset(x)
    rng = np.random.default_rng(seed)
    m, g = MODEL.params[0], MODEL.params[1]
    J = MODEL.params[2:5]
    u = MODEL.hover_thrust()
    hist = [x.copy()] * (delay + 1)
    xs, xh = [], []
    for k in range(n):
        T = m * (g - d_true[2] + 4 * (5.0 - x[10]) - 3 * x[11])
        tau = [J[0] * (-36 * x[0] - 12 * x[1]), J[1] * (-36 * x[2] - 12 * x[3]), J[2] * (-16 * x[4] - 8 * x[5])]
        u = np.clip(A_PINV @ np.r_[T, tau] + 0.3 * np.sin(2 * np.pi * np.array([1.3, 1.7, 2.3, 2.9, 3.1, 3.7]) * k * MODEL.dt),
                    MODEL.u_min, MODEL.u_max)
        x = plant.step(x, u)
        hist.append(x.copy())
        del hist[0]
        y = hist[0][MEAS_IDX] + 1e-4 * rng.standard_normal(9)
        x_hat, _ = est.step(y, u)
        xs.append(x.copy())
        xh.append(x_hat)
    return est, np.array(xs), np.array(xh)


def _cfg(**kw):
    base = load("estimator")
    return load("estimator", disturbance={**base.disturbance.model_dump(), "enabled": True},
                                 isolation={**base.isolation.model_dump(), "enabled": False}, **kw)


def test_aekf_estimates_a_steady_external_acceleration_not_a_fault():
    d_true = np.array([0.4, -0.3, -0.8])
    est, _, _ = _fly_open_loop(_cfg(), d_true)
    assert np.allclose(est.disturbance_raw, d_true, atol=0.05)
    assert np.allclose(est.disturbance, d_true, atol=0.08)
    assert est.theta.max() <= 0.03


def test_disturbance_off_by_default_and_for_the_ekf():
    assert make_estimator(MODEL, load("estimator")).disturbance is None
    ekf_cfg = _cfg(kind="ekf")
    assert make_estimator(MODEL, ekf_cfg).disturbance is None


def test_measurement_delay_is_predicted_out():
    """A one-step-old measurement: the estimate handed out is the present state."""
    d0 = np.zeros(3)
    _, xs, xh = _fly_open_loop(_cfg(measurement_delay_steps=1), d0, n=300, delay=1)
    _, xs0, xh0 = _fly_open_loop(_cfg(), d0, n=300, delay=1)
    err_comp = np.abs(xh[100:, 1] - xs[100:, 1]).mean()  # roll rate
    err_none = np.abs(xh0[100:, 1] - xs0[100:, 1]).mean()
    assert err_comp < 0.5 * err_none


def test_plant_switch_records_the_plant_and_refuses_an_unknown_one():
    from companion.experiments.flight import fly

    scn = load("scenario", "hover").model_copy(update={"duration_s": 0.3})
    res = fly(scn, plant="realistic", estimator="aekf")
    assert res.summary["plant"] == "realistic" and res.config["plant"] == "realistic"
    assert res.summary["crashed"] is False
    # the realistic vehicle's propellers give 5 % less than believed: an effective loss of 0.05
    assert np.allclose(res.arrays["theta"], 0.05)
    assert fly(scn).summary["plant"] == "paper"
    with pytest.raises(ConfigError, match="plant 'nowhere'.*expected 'paper'"):
        fly(scn, plant="nowhere")


def test_scenario_key_chooses_the_plant():
    from companion.experiments.flight import fly

    scn = load("scenario", "hover_realistic").model_copy(update={"duration_s": 0.2})
    assert fly(scn).summary["plant"] == "realistic"
