"""Known-answer and property tests of the EKF / AEKF (companion.core.estimation). Seeded.

Open loop means: the estimator is not in the loop. A small PD attitude/altitude hold on the plant's
true state (with the true fault, a test driver the estimator never sees) keeps the vehicle in the
air, and a seeded per-motor sinusoid supplies the excitation.
"""
from __future__ import annotations

import numpy as np
import pytest

from companion.base.config import ConfigError, FaultStep, load, PlantConfig, SensorNoise
from companion.core.estimation import (AEKF, EKF, EstimatorConfig, Status, make_estimator)
from companion.core.model import MEAS_IDX, Model
from sim_bridge.physics import FaultSchedule, Plant

VEH = load("vehicle")
MODEL = Model.from_config(VEH)
CFG = load("estimator")
NOISE = PlantConfig(sensor_noise=SensorNoise(angle_rad=0.002, rate_radps=0.005, position_m=0.01))
A_PINV = np.linalg.pinv(MODEL.A)
FREQ = np.array([1.3, 1.7, 2.3, 2.9, 3.1, 3.7])
TH1 = [0.10, 0.05, 0.20, 0.15, 0.10, 0.07]
TH2 = [0.15, 0.10, 0.10, 0.05, 0.12, 0.15]


def hold(x, theta_true, z_ref):
    """PD attitude and altitude hold on the true state; returns motor commands."""
    m, g = MODEL.params[0], MODEL.params[1]
    J = MODEL.params[2:5]
    T = m * (g + 4 * (z_ref - x[10]) - 3 * x[11]) / max(np.cos(x[0]) * np.cos(x[2]), 0.5)
    tau = [J[0] * (-36 * x[0] - 12 * x[1]), J[1] * (-36 * x[2] - 12 * x[3]), J[2] * (-16 * x[4] - 8 * x[5])]
    return (A_PINV @ np.r_[T, tau]) / (1.0 - theta_true)


def fly(ests, sched, n, amp=0.3, seed=1, z0=10.0, hook=None, vz_std=None):
    """Drive the plant n steps; every estimator in ests sees the same y and u (and with ``vz_std``
    the true vertical velocity with that white noise, as the rotor-level plants' velocity sensor
    gives it; the paper plant measures none). Returns arrays."""
    x0 = np.zeros(12)
    x0[10] = z0
    plant = Plant(VEH, NOISE, sched, seed=seed, x0=x0)
    for e in ests:
        e.reset(x0)
    ph = np.random.default_rng(seed).uniform(0, 2 * np.pi, 6)
    TH = np.empty((len(ests), n, 6))
    XH = np.empty((len(ests), n, 12))
    TR = np.empty((n, 6))
    X = np.empty((n, 12))
    vz_rng = np.random.default_rng(11)
    for k in range(n):
        t = k * MODEL.dt
        u = np.clip(hold(plant.state, sched(t), z0) + amp * np.sin(2 * np.pi * FREQ * t + ph), 0, 8)
        plant.step(u, MODEL.dt)
        y = plant.measure()
        for i, e in enumerate(ests):
            if hook is not None:
                XH[i, k], TH[i, k] = hook(k, e, y, u)
            elif vz_std is not None:
                XH[i, k], TH[i, k] = e.step(y, u, vz=plant.state[11] + vz_std * vz_rng.standard_normal())
            else:
                XH[i, k], TH[i, k] = e.step(y, u)
        TR[k], X[k] = sched(plant.t), plant.state
    return TH, XH, TR, X


def aekf(**over):
    return AEKF(MODEL, load("estimator", **over) if over else CFG)


# ----------------------------------------------------------------------------- convergence
def test_constant_fault_converges_open_loop():
    sched = FaultSchedule.constant(TH1, 6)
    TH, _, TR, X = fly([aekf()], sched, 400)
    assert X[:, 10].min() > 5.0  # stayed in the air
    err = np.abs(TH[0] - TR)
    assert err[-100:].max() < 0.02, err[-100:].max(axis=0)


def test_changing_fault_converges_in_each_segment():
    """The adaptive law alone follows fault changes within a 3 s segment at the paper's lambda
    (0.98). The configured lambda (0.995) remembers 2 s and leaves the onset of a change to the
    pipeline's single-motor isolator (tests/test_isolation.py; the eq. (15) flights of Fig. 4)."""
    sched = FaultSchedule([FaultStep(t_s=0.0, theta=[0] * 6), FaultStep(t_s=2.0, theta=TH1),
                           FaultStep(t_s=5.0, theta=TH2)], 6)
    TH, _, TR, _ = fly([aekf(forgetting=0.98)], sched, 800)
    err = np.abs(TH[0] - TR).max(axis=1)
    # last 0.5 s of each segment (0-2 s healthy, 2-5 s TH1, 5-8 s TH2)
    assert err[150:199].max() < 0.02
    assert err[450:499].max() < 0.02
    assert err[750:].max() < 0.02
    assert err[205] > 0.04  # the step was really seen as a change


def test_hover_only_fault_is_not_identifiable_per_motor():
    """No excitation: 6 faults act through 4 channels. The wrench the estimate explains is right,
    the per-motor split is not."""
    sched = FaultSchedule.constant(TH1, 6)
    est = aekf()
    TH, _, TR, _ = fly([est], sched, 500, amp=0.0)
    u = MODEL.hover_thrust(np.array(TH1))
    wrench_true = MODEL.A @ (np.array(TH1) * u)
    wrench_est = MODEL.A @ (est.theta_internal * u)
    np.testing.assert_allclose(wrench_est, wrench_true, atol=0.05 * np.abs(wrench_true).max())
    assert np.abs(TH[0, -1] - TR[-1]).max() > 0.05


# ----------------------------------------------------------------------------- EKF vs AEKF
def test_ekf_and_aekf_agree_without_fault():
    ekf, ae = EKF(MODEL, CFG), aekf()
    TH, XH, TR, X = fly([ekf, ae], FaultSchedule(None, 6), 600, seed=3)
    assert np.all(TH[0] == 0.0)
    assert np.abs(TH[1, 100:]).max() < 0.03
    d = np.abs(XH[0, 100:] - XH[1, 100:]).max(axis=0)
    assert d[[0, 2, 4]].max() < 2e-3   # angles [rad]
    assert d[[6, 8, 10]].max() < 1e-2  # positions [m]
    # both track the truth equally well
    e0 = np.sqrt(np.mean((XH[0, 100:] - X[100:]) ** 2, axis=0))
    e1 = np.sqrt(np.mean((XH[1, 100:] - X[100:]) ** 2, axis=0))
    np.testing.assert_allclose(e1, e0, rtol=0.3, atol=2e-3)


def test_make_estimator_kinds():
    assert make_estimator(MODEL, CFG.model_copy(update={"kind": "truth"})) is None
    assert make_estimator(MODEL, CFG.model_copy(update={"kind": "ekf"})).adaptive is False
    assert make_estimator(MODEL, CFG).adaptive is True


# ----------------------------------------------------------------------------- measurements
def _warm(est, n=150, seed=5):
    """A filter after n steps of hover data; returns it and the (y, u) it would see next."""
    sched = FaultSchedule.constant(TH1, 6)
    fly([est], sched, n, seed=seed)
    x = est.x.copy()
    y = x[MEAS_IDX] + 0.001
    u = MODEL.hover_thrust(np.array(TH1))
    return y, u


def _clone(est):
    """Second filter in the same internal state (same data replayed)."""
    other = AEKF(MODEL, est.cfg, adaptive=est.adaptive)
    for a, b in zip(other._buf, est._buf):
        for key in a:
            a[key][...] = b[key]
    other._u_last = est._u_last.copy()
    return other


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_measurement_is_dropped_like_a_masked_row(bad):
    est = aekf()
    y, u = _warm(est)
    ref = _clone(est)
    yb = y.copy()
    yb[3] = bad
    x1, t1 = est.step(yb, u)
    mask = np.ones(9, bool)
    mask[3] = False
    x2, t2 = ref.step(y, u, mask=mask)
    assert np.all(np.isfinite(x1)) and np.all(np.isfinite(t1)) and np.all(np.isfinite(est.P))
    np.testing.assert_array_equal(x1, x2)
    np.testing.assert_array_equal(t1, t2)
    assert not est.used[3] and est.used.sum() == 8
    assert np.all(est.K[:, 3] == 0.0) and np.all(est.Gamma[:, 3] == 0.0)
    assert est.status == Status.OK and est.healthy


def test_all_rows_missing_is_a_prediction():
    est = aekf()
    y, u = _warm(est)
    S_before = est.S.copy()
    x, _ = est.step(np.full(9, np.nan), u)
    assert est.status == Status.NO_MEASUREMENT and est.healthy
    np.testing.assert_array_equal(x, est.x_prior)
    np.testing.assert_array_equal(est.P, est.P_prior)
    np.testing.assert_array_equal(est.S, S_before)  # no forgetting without information


def test_partial_rows_equal_infinite_variance():
    est = aekf()
    y, u = _warm(est)
    ref = _clone(est)
    r = np.array(CFG.r_diag)
    r[[6, 7, 8]] = np.inf
    mask = np.ones(9, bool)
    mask[[6, 7, 8]] = False
    x1, t1 = est.step(y, u, r_diag=r)
    x2, t2 = ref.step(y, u, mask=mask)
    np.testing.assert_array_equal(x1, x2)
    np.testing.assert_array_equal(t1, t2)
    assert est.used.tolist() == [True] * 6 + [False] * 3


def test_per_channel_variance_makes_update_ignore_channel():
    est = aekf()
    y, u = _warm(est)
    plain, dropped = _clone(est), _clone(est)
    spike = y.copy()
    spike[0] += 0.5  # 0.5 rad spike on roll
    r = np.array(CFG.r_diag)
    r[0] = 1e4  # what the anomaly detector does
    x_r, th_r = est.step(spike, u, r_diag=r)
    x_p, th_p = plain.step(spike, u)
    mask = np.ones(9, bool)
    mask[0] = False
    x_d, th_d = dropped.step(spike, u, mask=mask)
    pull = np.abs(x_p - x_d).max() + np.abs(th_p - th_d).max()
    assert pull > 0.01                           # a trusted spike pulls the estimate
    assert np.abs(x_r - x_d).max() < 1e-3 * pull  # 1e4 variance: as good as dropped
    assert np.abs(th_r - th_d).max() < 1e-3 * pull
    assert est.innovation_cov[0, 0] > 1e4 - 1   # logged with this step's R


def test_a_step_without_a_vertical_velocity_is_the_nine_row_step():
    # fuse_vz on, no vz given (or not finite): the tenth row is not used and the step is the
    # nine-row filter's, bit for bit
    est, ref = aekf(fuse_vz=True), aekf()
    y, u = _warm(est)
    _warm(ref)
    for vz in (None, np.nan, np.inf):
        x1, t1 = est.step(y, u, vz=vz)
        x2, t2 = ref.step(y, u)
        np.testing.assert_array_equal(x1, x2)
        np.testing.assert_array_equal(t1, t2)
        np.testing.assert_array_equal(est.P, ref.P)
    assert est.n_vz_fused == 0 and est.used.shape == (9,) and est.innovation.shape == (9,)


def test_a_vertical_velocity_is_ignored_unless_fused():
    est, ref = aekf(), aekf()
    y, u = _warm(est)
    _warm(ref)
    x1, t1 = est.step(y, u, vz=3.0)
    x2, t2 = ref.step(y, u)
    np.testing.assert_array_equal(x1, x2)
    np.testing.assert_array_equal(t1, t2)
    assert est.n_vz_fused == 0


def test_the_measured_vertical_velocity_is_fused():
    # a uniform 0.3 loss at 1 s under the PD hold (which knows the loss: the vehicle holds its
    # height while the filter's model, healthy until it learns, predicts a climb). With a 5 cm/s
    # velocity sensor fused the filter's vertical velocity stays within half the error it has
    # from the 1 cm position alone, and the loss is learned no later (measured: 1.45 s against
    # 1.47; the adaptive law's gain, not the information, sets that pace here)
    sched = FaultSchedule([FaultStep(t_s=0.0, theta=[0] * 6), FaultStep(t_s=1.0, theta=[0.3] * 6)], 6)
    res = {}
    for fuse in (False, True):
        est = aekf(fuse_vz=fuse)
        TH, XH, TR, X = fly([est], sched, 300, vz_std=0.05 if fuse else None)
        mean_err = np.abs(TH[0].mean(axis=1) - TR.mean(axis=1))
        after = np.arange(300) >= 100
        learned = np.flatnonzero(after & (mean_err < 0.05))
        res[fuse] = (learned[0] - 100 if learned.size else 999,
                     float(np.sqrt(np.mean((XH[0, 100:150, 11] - X[100:150, 11]) ** 2))), est.n_vz_fused)
    (k_off, vz_off, _), (k_on, vz_on, n_on) = res[False], res[True]
    assert n_on == 300, res
    assert k_on <= k_off, res
    assert vz_on < 0.6 * vz_off, res


def test_bad_r_diag_raises():
    est = aekf()
    with pytest.raises(ValueError):
        est.step(np.zeros(9), MODEL.hover_thrust(), r_diag=np.zeros(9))


def test_nonfinite_input_reported_and_harmless():
    est = aekf()
    y, u = _warm(est)
    th = est.theta_internal.copy()
    x, t = est.step(y, np.full(6, np.nan))
    assert est.status == Status.BAD_INPUT and est.healthy
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(est.P))
    np.testing.assert_array_equal(est.theta_internal, th)  # no adaptation on an unknown input
    est.step(y, u)
    assert est.status == Status.OK


def test_divergence_detected_and_reset():
    est = AEKF(MODEL, CFG.model_copy(update={"p_max_trace": 1e-6}))
    x0 = np.zeros(12)
    x0[10] = 3.0
    est.reset(x0)
    x, _ = est.step(x0[MEAS_IDX], MODEL.hover_thrust())
    assert est.status == Status.DIVERGED and not est.healthy
    np.testing.assert_array_equal(x, x0)  # last good estimate, not garbage
    est.step(x0[MEAS_IDX], MODEL.hover_thrust())
    assert est.status == Status.DIVERGED
    est.reset(x0)
    assert est.healthy


def test_yaw_innovation_wraps():
    est = EKF(MODEL, CFG)
    x0 = np.zeros(12)
    x0[4] = np.pi - 0.01
    x0[10] = 5.0
    est.reset(x0)
    y = x0[MEAS_IDX].copy()
    y[4] = -np.pi + 0.01  # same heading, wrapped by the sensor
    x, _ = est.step(y, MODEL.hover_thrust())
    assert abs(est.innovation[4] - 0.02) < 1e-3
    assert abs(x[4] - (np.pi - 0.01)) < 0.03  # state stays continuous, no jump of 2 pi


# ----------------------------------------------------------------------------- numerics
def test_theta_internal_is_boxed_output_clipped():
    """Choice: internal theta projected onto [-0.5, 1.5], output clipped to [0, 1]. A healthy
    motor's internal estimate is free to go (slightly) negative, so it is not biased upwards."""
    def internal(k, e, y, u):
        x, _ = e.step(y, u)
        return x, e.theta_internal.copy()

    est = aekf()
    TH, _, _, _ = fly([est], FaultSchedule(None, 6), 300, seed=2, hook=internal)
    lo, hi = CFG.theta_internal
    assert TH.min() < 0.0 and TH.min() >= lo and TH.max() <= hi
    assert est.theta.min() >= 0.0 and est.theta.max() <= 1.0
    assert abs(np.mean(TH[0, 100:])) < 0.01  # unbiased around the healthy truth


def test_covariances_stay_spd_over_long_run_with_saturated_motor():
    """20k steps (200 s). Motor 1 completely lost and commanded at its 8 N limit (no excitation of
    its fault), motors 4-6 held constant too: S must not wind up, P and S stay SPD."""
    est = aekf()
    x0 = np.zeros(12)
    x0[10] = 10.0
    est.reset(x0)
    rng = np.random.default_rng(11)
    u0 = MODEL.hover_thrust()
    s_max_seen, min_eig_p, min_eig_s = 0.0, np.inf, np.inf
    for k in range(20000):
        u = u0.copy()
        u[0] = 8.0
        if (k // 5000) % 2 == 0:
            u[1:3] += 0.3 * np.sin(2 * np.pi * FREQ[1:3] * k * 0.01)
        y = x0[MEAS_IDX] + 1e-3 * rng.standard_normal(9)
        if k % 97 == 0:
            y[rng.integers(9)] = np.nan
        est.step(y, u)
        if k % 250 == 0 or k == 19999:
            for M in (est.P, est.S):
                assert np.array_equal(M, M.T)
            ep, es = np.linalg.eigvalsh(est.P), np.linalg.eigvalsh(est.S)
            min_eig_p, min_eig_s = min(min_eig_p, ep[0]), min(min_eig_s, es[0])
            s_max_seen = max(s_max_seen, es[-1])
            np.linalg.cholesky(est.P)
            np.linalg.cholesky(est.S)
    assert est.healthy
    assert min_eig_p > 0 and min_eig_s > 0
    assert s_max_seen <= CFG.s_max * (1 + 1e-9)
    assert np.trace(est.P) < 1.0


def test_without_cap_S_winds_up():
    """The guard matters: with the cap effectively off, S grows by 1/lambda per unexcited step."""
    est = aekf(s_max=1e12)
    x0 = np.zeros(12)
    x0[10] = 10.0
    est.reset(x0)
    u = MODEL.hover_thrust()
    steps = int(np.ceil(np.log(2e4) / -np.log(CFG.forgetting)))  # lambda^-steps = 2e4
    for _ in range(steps):
        est.step(x0[MEAS_IDX], u)
    assert np.linalg.eigvalsh(est.S)[-1] > 1e4 * CFG.s_max


def test_config_validation():
    with pytest.raises(ConfigError):
        from companion.base.config import validate
        validate(EstimatorConfig, {**CFG.model_dump(), "bogus": 1}, "estimator.yaml")
    with pytest.raises(ValueError):
        EstimatorConfig.model_validate({**CFG.model_dump(), "s0": 5.0})
    with pytest.raises(ValueError):
        EstimatorConfig.model_validate({**CFG.model_dump(), "r_diag": [1e-4] * 8})
