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


def _fly_open_loop(cfg, d_true, n=600, delay=0, seed=3, d_log=None, yaw_torque=0.0):
    """The model itself as plant with an external acceleration d_true (or ``d_true(k)`` at step
    k) and a yaw torque ``yaw_torque`` [N m] the estimator is not told of, a PD hold on the truth,
    the measurement ``delay`` steps old; returns the estimator, truth and estimates (the raw
    disturbance estimate of each step appended to ``d_log``)."""
    d_of = d_true if callable(d_true) else (lambda k: d_true)
    d_true = d_of(0)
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
        p[6:9] = d_true = d_of(k)
        T = m * (g - d_true[2] + 4 * (5.0 - x[10]) - 3 * x[11])
        tau = [J[0] * (-36 * x[0] - 12 * x[1]), J[1] * (-36 * x[2] - 12 * x[3]), J[2] * (-16 * x[4] - 8 * x[5])]
        u = np.clip(A_PINV @ np.r_[T, tau] + 0.3 * np.sin(2 * np.pi * np.array([1.3, 1.7, 2.3, 2.9, 3.1, 3.7]) * k * MODEL.dt),
                    MODEL.u_min, MODEL.u_max)
        x = plant.step(x, u + A_PINV @ np.array([0.0, 0.0, 0.0, yaw_torque]))
        hist.append(x.copy())
        del hist[0]
        y = hist[0][MEAS_IDX] + 1e-4 * rng.standard_normal(9)
        x_hat, _ = est.step(y, u)
        if d_log is not None:
            d_log.append(est.disturbance_raw.copy())
        xs.append(x.copy())
        xh.append(x_hat)
    return est, np.array(xs), np.array(xh)


def _cfg(disturbance=None, **kw):
    """The estimator with the disturbance on (``disturbance``: its keys to change), isolator off."""
    base = load("estimator")
    return load("estimator", disturbance={**base.disturbance.model_dump(), "enabled": True, **(disturbance or {})},
                isolation={**base.isolation.model_dump(), "enabled": False}, **kw)


def test_aekf_estimates_a_steady_external_acceleration_not_a_fault():
    d_true = np.array([0.4, -0.3, -0.8])
    est, _, _ = _fly_open_loop(_cfg(), d_true)
    assert np.allclose(est.disturbance_raw, d_true, atol=0.05)
    assert np.allclose(est.disturbance, d_true, atol=0.08)
    assert est.theta.max() <= 0.03


def _rise_time(cfg, k_step=200, n=500):
    """Steps from the change of a 0.5 m/s^2 x acceleration until the estimate reaches 63 % of it."""
    step = np.array([0.5, 0.0, 0.0])
    log = []
    _fly_open_loop(cfg, lambda k: step if k >= k_step else np.zeros(3), n=n, d_log=log)
    dx = np.array(log)[k_step:, 0]
    reached = np.flatnonzero(dx >= 0.63 * step[0])
    assert reached.size, f"the estimate never reached 63 % of the step: last {dx[-5:]}"
    return int(reached[0])


def test_the_disturbance_random_walk_follows_a_changing_force_faster():
    walk = _cfg({"random_walk_mps2_per_sqrt_s": 0.3})
    still = _cfg({"random_walk_mps2_per_sqrt_s": 0.0})
    fast, slow = _rise_time(walk), _rise_time(still)
    assert fast < 0.7 * slow, (fast, slow)


def test_the_random_walk_grows_the_disturbance_block_of_s_only():
    cfg = _cfg({"random_walk_mps2_per_sqrt_s": 0.5, "yaw_torque_scale_nm": 0.05,
                "yaw_torque_random_walk_nm_per_sqrt_s": 0.01})
    est = make_estimator(MODEL, cfg)
    est.reset(np.zeros(12))
    assert est.S.shape == (10, 10)  # six faults, the force's three axes, the yaw torque
    S0 = est.S.copy()
    est.step(np.full(9, np.nan), MODEL.hover_thrust())  # no measurement: S is not forgotten
    grow = (0.5 / cfg.disturbance.scale_mps2) ** 2 * MODEL.dt
    assert np.allclose(np.diag(est.S)[6:9] - np.diag(S0)[6:9], grow, rtol=1e-9, atol=0)
    assert est.S[9, 9] - S0[9, 9] == pytest.approx((0.01 / 0.05) ** 2 * MODEL.dt, rel=1e-9)
    assert np.array_equal(est.S[:6, :6], S0[:6, :6])
    est.seed_fault(np.zeros(6), hold_s=1.0)  # motor faults held: no walk (a stopped rotor's recovery)
    S1 = est.S.copy()
    est.step(np.full(9, np.nan), MODEL.hover_thrust())
    assert np.allclose(np.diag(est.S)[6:], np.diag(S1)[6:], rtol=1e-12)


def _spin_split(theta):
    """The part of a fault estimate that a yaw torque looks like: the mean loss on the rotors of
    one spin direction minus the other's."""
    spin = np.sign(MODEL.A[3])
    return float(theta[spin > 0].mean() - theta[spin < 0].mean())


def test_a_yaw_torque_is_estimated_as_a_torque_not_as_a_split_by_spin():
    """Rotor drag at unequal rotor speeds leaves a yaw moment the model does not have: with the
    yaw-torque parameter it is estimated as one; without, it is read as a loss on the rotors of one
    spin direction (the multi-sine lets the law tell a torque from a loss)."""
    tau = 0.004  # N m: the rotor-drag yaw moment of the realistic vehicle along the figure-eight
    with_tau = _cfg({"yaw_torque_scale_nm": 0.05})
    est, _, _ = _fly_open_loop(with_tau, np.zeros(3), n=1500, yaw_torque=tau)
    assert est.yaw_torque == pytest.approx(tau, abs=0.001)
    assert abs(_spin_split(est.theta_internal)) < 0.002, est.theta_internal  # measured 2e-5
    without, _, _ = _fly_open_loop(_cfg({"yaw_torque_scale_nm": 0.0}), np.zeros(3), n=1500, yaw_torque=tau)
    assert without.yaw_torque is None
    assert abs(_spin_split(without.theta_internal)) > 0.01, without.theta_internal  # measured 0.015
    # no torque there: none estimated
    calm, _, _ = _fly_open_loop(with_tau, np.zeros(3), n=1500)
    assert abs(calm.yaw_torque) < 0.0005 and abs(_spin_split(calm.theta_internal)) < 0.002


def test_the_model_is_driven_by_the_lagged_thrust_averaged_over_the_step():
    """A first-order motor lag: the thrust that acted over a step is the response's mean over it
    (what the velocity integrates), the thrust acting at its end the response's end value."""
    tau = 0.03
    est = make_estimator(MODEL, _cfg(motor_time_constant_s=tau))
    est.reset(np.zeros(12))
    t0 = MODEL.hover_thrust()
    u = t0 + np.linspace(0.2, 1.2, 6)
    s = np.linspace(0.0, MODEL.dt, 20001)
    resp = u[:, None] + (t0 - u)[:, None] * np.exp(-s / tau)[None, :]  # T(s) from T0 towards u
    est.step(np.full(9, np.nan), u)
    assert np.allclose(est.u_measured, np.trapezoid(resp, s, axis=1) / MODEL.dt, atol=1e-7)
    assert np.allclose(est.u_acting, resp[:, -1], atol=1e-12)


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


def _envelope(exc, t):
    """The excitation's amplitude at t (the multi-sine divided by its unit sines)."""
    s = np.sin(exc.w * t + exc.phase)
    out = exc(t, np.zeros(6))
    k = np.argmax(np.abs(s))
    return float(out[k] / s[k])


@pytest.mark.parametrize("offset_free, ramp_cfg, ramp", [(True, None, 1.0), (False, None, 0.0), (True, 0.0, 0.0),
                                                         (False, 0.5, 0.5)])
def test_the_excitation_burst_ramps_down_on_a_vehicle_not_its_own_model(offset_free, ramp_cfg, ramp):
    """The burst falls back to the floor linearly over burst_ramp_s (unset: 1 s when the estimator
    estimates a disturbance, at once on the paper's plant): an abrupt end kicked the vehicle."""
    from companion.base.config import ExcitationConfig
    from companion.core.pipeline import Excitation

    cfg = ExcitationConfig(mode="on_change", amplitude_n=0.2, burst_amplitude_n=0.8, burst_s=2.0,
                           burst_ramp_s=ramp_cfg)
    exc = Excitation(cfg, 6, MODEL.dt, offset_free=offset_free)
    exc(0.0, np.zeros(6))
    exc(0.01, np.full(6, 0.1))  # the estimate moves: the burst runs until 2.01 s
    assert exc.ramp_s == ramp
    assert _envelope(exc, 1.0) == pytest.approx(0.8)
    if ramp:
        assert _envelope(exc, 2.01 + ramp / 2) == pytest.approx(0.5, abs=0.01)
        assert _envelope(exc, 2.01 + 0.9 * ramp) == pytest.approx(0.26, abs=0.01)
    else:
        assert _envelope(exc, 2.02) == pytest.approx(0.2)
    assert _envelope(exc, 2.02 + ramp) == pytest.approx(0.2)


def test_a_change_of_the_faults_is_marked_once_per_burst_and_not_in_the_start_up():
    """The change the pipeline's covariance resetting answers: a trigger starting a burst (the
    estimate moving by trigger_theta, or the vertical drop) when none runs, outside the start-up
    (there the estimator's own start moves the estimate); a trigger inside a running burst only
    extends the burst."""
    from companion.base.config import ExcitationConfig
    from companion.core.pipeline import Excitation

    cfg = ExcitationConfig(mode="on_change", amplitude_n=0.2, burst_amplitude_n=0.8, burst_s=2.0, startup_s=3.0,
                           drop_cusum=20.0, drop_std_mps=0.05, drop_slack=2.0)
    exc = Excitation(cfg, 6, MODEL.dt)
    told = []
    exc.on_change = told.append
    theta = np.zeros(6)

    def hold(t0, t1, value):  # the estimate at value, a call per control step from t0 to t1
        theta[3] = value
        for t in np.arange(t0, t1 - 1e-9, MODEL.dt):
            exc(round(float(t), 2), theta)

    hold(0.0, 1.0, 0.0)
    hold(1.0, 5.0, 0.1)  # the start-up's own transient at 1 s: a burst, no change
    assert exc.bursting and exc.n_changes == 0
    hold(5.0, 6.0, 0.2)  # a change at 5 s: the burst starts
    assert exc.change_times == [5.0]
    hold(6.0, 9.0, 0.3)  # within the burst: extended (the window sees the step until 6.48 s), no new change
    assert exc.n_changes == 1 and exc.burst_until == pytest.approx(8.48)
    hold(9.0, 10.0, 0.2)  # after it: a new change
    assert exc.change_times == [5.0, 9.0]
    hold(9.0, 20.0, 0.2)
    # the vertical-drop trigger's burst is a change too (a sudden thrust loss): 0.5 m/s below the
    # prediction adds 8 a step to the sum, which passes 20 at the third
    fired = [exc.observe_vz(20.0 + k * MODEL.dt, -0.5, 0.0) for k in range(3)]
    assert fired == [False, False, True] and exc.change_times[2:] == [pytest.approx(20.02)]
    assert told == ["estimate", "estimate", "drop"]  # each with its trigger
    exc.reset()
    assert exc.n_changes == 0


def test_covariance_resetting_restarts_the_fault_block_of_s_and_keeps_the_estimates():
    est, _, _ = _fly_open_loop(_cfg(), np.array([0.3, 0.0, -0.5]), n=300)
    S, th, d = est.S.copy(), est.theta_internal.copy(), est.disturbance_raw.copy()
    assert np.trace(S[:6, :6]) < 0.5 * 6 * est.cfg.s0  # shrunk by the data
    est.restart_fault_gain()
    assert np.array_equal(est.S[:6, :6], est.cfg.s0 * np.eye(6))
    assert not est.S[:6, 6:].any() and not est.S[6:, :6].any()
    assert np.array_equal(est.S[6:, 6:], S[6:, 6:])  # the disturbance keeps its own
    assert np.array_equal(est.theta_internal, th) and np.array_equal(est.disturbance_raw, d)
    est.restart_fault_gain(disturbance=True)  # all of S, the disturbance's block too
    assert np.array_equal(est.S, est.cfg.s0 * np.eye(len(est.S)))
    assert np.array_equal(est.theta_internal, th) and np.array_equal(est.disturbance_raw, d)


def test_the_pipeline_restarts_all_of_s_when_the_estimate_moved_and_the_motor_block_at_a_drop():
    """The pipeline's answer to a change (FTCPipeline._fault_change): the fault estimate's trigger
    restarts S whole, the vertical drop its motor block only (a stopped rotor's thrust must not go
    to a disturbance restarted with it); a copy of the pipeline (fly_branches flies copies)
    restarts its own estimator's, not the original's."""
    import copy

    from companion.assemble import detector_for, estimator_for
    from companion.core.pipeline import FTCPipeline
    from companion.core.trajectories import make_trajectory

    est, est_cfg = estimator_for("aekf", MODEL, plant="realistic")
    assert est_cfg.reset_on_change and est.n_dist
    pipe = FTCPipeline(MODEL, NMPC(MODEL, load("controller", "default")),
                       make_trajectory(load("scenario", "hover").reference), est, detector_for("none"),
                       r_nominal=np.array(est_cfg.r_diag))
    x0 = np.zeros(12)
    x0[10] = 1.0
    pipe.reset(x0)
    rng = np.random.default_rng(0)
    a = rng.normal(size=est.S.shape) * 1e-3
    shrunk = a @ a.T + 1e-4 * np.eye(len(a))  # an S the data have shrunk, with cross terms
    n = MODEL.n_motors
    for trigger, whole in (("estimate", True), ("drop", False)):
        est.S[:, :] = shrunk
        twin = copy.deepcopy(pipe)
        pipe.excite.on_change(trigger)
        want = est.cfg.s0 * np.eye(len(a))
        if not whole:
            want[n:, n:] = shrunk[n:, n:]
        assert np.array_equal(est.S, want), trigger
        assert np.array_equal(twin.estimator.S, shrunk)  # the copy untouched
        twin.excite.on_change(trigger)
        assert np.array_equal(twin.estimator.S, want) and twin.estimator is not est


def test_offset_free_estimator_has_the_long_memory_with_resetting_and_the_paper_plant_keeps_its_own():
    from companion.assemble import estimator_config

    base = load("estimator")
    rotor_level = estimator_config("aekf", MODEL.dt, "realistic")
    assert rotor_level.forgetting == base.offset_free.forgetting == 0.998 and rotor_level.reset_on_change
    paper = estimator_config("aekf", MODEL.dt, "paper")
    assert paper.forgetting == base.forgetting and not paper.reset_on_change


def test_a_partial_fault_change_on_the_realistic_plant_is_found_within_3_s_on_every_motor():
    """Paper eq. (15)'s first two changes on the realistic plant (Fig. 4's seed 2000): every motor's
    estimate within 0.03 of the plant's effective loss from 3 s after each change to the next.
    With one memory (forgetting 0.995, no reset) this flight's rotor 4 took 5.4 s after the 0.10
    drop at 40 s, and excursions of the weakly excited directions crossed 0.03 later still."""
    from companion.experiments.campaigns import flight_task

    r = flight_task({"scenario": "asymmetric", "estimator": "aekf", "seed": 2000, "stride": 1,
                     "keep": ("t", "theta", "theta_hat"), "duration_s": 45.0, "plant": "realistic"})
    t, truth, est = r["t"], r["theta"], r["theta_hat"]
    assert not r["summary"]["crashed"]
    for t_change, t_next in ((10.0, 40.0), (40.0, 45.0)):
        seg = (t >= t_change + 3.0) & (t < t_next)
        err = np.abs(est[seg] - truth[seg]).max(axis=0)
        assert err.max() <= 0.03, f"after the change at {t_change} s: largest error per motor {np.round(err, 3)}"


def test_the_first_change_on_the_matched_plant_is_not_held_off_by_a_uniform_excess():
    """Fig. 4's first change on the matched plant, seed 2003: every motor within 0.03 of the truth
    from 5 s after it. A uniform loss and an upward force look the same in hover; restarting S's
    motor block alone at the change kept the split the start-up had made (every motor 0.02-0.05
    high, a 0.3 m/s^2 upward force), and this flight took 18.9 s; with the disturbance's block
    restarted too, 2.9 s."""
    from companion.experiments.campaigns import flight_task

    r = flight_task({"scenario": "asymmetric", "estimator": "aekf", "seed": 2003, "stride": 1,
                     "keep": ("t", "theta", "theta_hat"), "duration_s": 25.0, "plant": "matched"})
    t, truth, est = r["t"], r["theta"], r["theta_hat"]
    assert not r["summary"]["crashed"] and r["summary"]["fault_changes"], r["summary"]["fault_changes"]
    seg = t >= 15.0
    err = np.abs(est[seg] - truth[seg]).max(axis=0)
    assert err.max() <= 0.03, f"from 15 s: largest error per motor {np.round(err, 3)}"
