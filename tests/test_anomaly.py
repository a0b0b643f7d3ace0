"""Known-answer and property tests of the ESN anomaly detector (companion.core.anomaly)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from companion.base.config import ConfigError, load, validate
from companion.core import anomaly as an
from companion.core.anomaly import kernels as kn
from companion.core.anomaly import (GROUPS, NORM, AnomalyConfig, AnomalyFileError, Detector, EsnPredictor,
                                    MovingAveragePredictor, make_reservoirs, mcc, nrmse, spectral_radius)
from companion.core.model import MEAS_NAMES
from companion.detector_files import load_detector, open_detector, save_detector

DT = 0.01


def flight(T=6000, seed=0, noise=1e-3):
    """9-channel smooth lemniscate-like measurements (physical units) with small sensor noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(T) * DT
    Y = np.zeros((T, 9))
    Y[:, 0] = 0.11 * np.sin(2 * t / 3) + 0.01 * np.sin(2 * np.pi * 1.3 * t)
    Y[:, 1] = 0.11 * 2 / 3 * np.cos(2 * t / 3) + 0.01 * 2 * np.pi * 1.3 * np.cos(2 * np.pi * 1.3 * t)
    Y[:, 2] = 0.05 * np.sin(t / 3)
    Y[:, 3] = 0.05 / 3 * np.cos(t / 3)
    Y[:, 4] = 0.02 * np.sin(0.2 * t)
    Y[:, 5] = 0.004 * np.cos(0.2 * t)
    Y[:, 6] = 5 * np.sin(t / 3)
    Y[:, 7] = 5 * np.sin(t / 3) * np.cos(t / 3)
    Y[:, 8] = 1 + 0.5 * np.sin(0.05 * t)
    return Y + rng.normal(0.0, noise, Y.shape) * np.array([1, 5, 1, 5, 1, 5, 5, 5, 5])


@pytest.fixture(scope="module")
def Y():
    return flight()


@pytest.fixture(scope="module")
def trained(Y):
    return {m: Detector(AnomalyConfig(method=m)).train(Y[:3000]) for m in ("esn", "lpf")}


# --------------------------------------------------------------------------- config
def test_defaults_are_table_one():
    c = AnomalyConfig()
    assert (c.n_reservoir, c.win_scale, c.win_density, c.wres_density) == (50, 0.4, 0.1, 0.1)
    assert (c.spectral_radius, c.leak_rate, c.reservoir_bias, c.rls_forgetting) == (0.99, 0.1, 0.001, 0.9999995)
    assert c.lpf_window == 10 and c.flagged_variance == 1e4
    assert load("anomaly") == c, "configs/anomaly.yaml must hold the defaults"


def test_config_errors_name_the_key():
    with pytest.raises(ConfigError, match=r"anomaly.yaml: key 'leak_rat': unknown key"):
        validate(AnomalyConfig, {"leak_rat": 0.2}, "anomaly.yaml")
    with pytest.raises(ConfigError, match="method"):
        validate(AnomalyConfig, {"method": "kalman"}, "anomaly.yaml")


def test_groups_follow_measurement_order():
    names = [[MEAS_NAMES[i] for i in g] for g in GROUPS]
    assert names == [["phi", "phid", "y"], ["theta", "thetad", "x"], ["psi", "psid", "z"]]
    np.testing.assert_allclose(NORM, [math.pi / 2, math.pi] * 3 + [100.0] * 3)


# --------------------------------------------------------------------------- reservoir
def test_spectral_radius_sparsity_ranges_and_seed():
    cfg = AnomalyConfig(seed=3)
    Win, Wres = make_reservoirs(cfg)
    assert Win.shape == (3, 50, 3) and Wres.shape == (3, 50, 50)
    for g in range(3):
        assert spectral_radius(Wres[g]) == pytest.approx(0.99, rel=1e-9)
        assert np.count_nonzero(Win[g]) == 15  # 10 % of 150
        assert np.count_nonzero(Wres[g]) == 250  # 10 % of 2500
        assert np.all(np.abs(Win[g]) <= 0.4)
        assert np.all(np.count_nonzero(Win[g], axis=0) >= 1), "every input must reach the reservoir"
    # before scaling Wres was U[-1, 1]: the scale factor is 0.99 / rho(raw) for each network
    Win2, Wres2 = make_reservoirs(cfg)
    np.testing.assert_array_equal(Wres, Wres2)
    np.testing.assert_array_equal(Win, Win2)
    assert not np.array_equal(make_reservoirs(AnomalyConfig(seed=4))[1], Wres)
    assert not np.array_equal(Wres[0], Wres[1]), "the three networks are drawn independently"


def test_echo_state_property():
    """Two very different initial states converge under the same input sequence."""
    cfg = AnomalyConfig(seed=1)
    Win, Wres = make_reservoirs(cfg)
    rng = np.random.default_rng(0)
    u = 0.05 * np.sin(np.arange(30000)[:, None] * np.array([0.01, 0.03, 0.002])) + rng.normal(0, 0.01, (30000, 3))
    a = rng.uniform(-1, 1, 50)
    b = -a
    d0 = np.linalg.norm(a - b)
    for k in range(30000):
        kn._reservoir_update(a, Win[0], Wres[0], cfg.reservoir_bias, cfg.leak_rate, u[k])
        kn._reservoir_update(b, Win[0], Wres[0], cfg.reservoir_bias, cfg.leak_rate, u[k])
        if k == 999:
            d1000 = np.linalg.norm(a - b)
    d = np.linalg.norm(a - b)
    assert d1000 < d0 and d < 1e-6 * d0


def test_settle_is_the_fixed_point():
    cfg = AnomalyConfig()
    Win, Wres = make_reservoirs(cfg)
    u = np.array([0.05, -0.02, 0.03])
    A = np.zeros(50)
    kn._settle(A, Win[0], Wres[0], cfg.reservoir_bias, u)
    np.testing.assert_allclose(A, np.tanh(Win[0] @ u + Wres[0] @ A + cfg.reservoir_bias), atol=1e-13)
    B = A.copy()
    kn._reservoir_update(B, Win[0], Wres[0], cfg.reservoir_bias, cfg.leak_rate, u)
    np.testing.assert_allclose(B, A, atol=1e-13)


# --------------------------------------------------------------------------- RLS
@pytest.mark.parametrize("lam", [1.0, 0.9999995, 0.99])
def test_rls_learns_a_linear_map(lam):
    rng = np.random.default_rng(2)
    n, o = 12, 3
    W_true = rng.normal(size=(o, n))
    P = np.eye(n) / 1e-6
    W = np.zeros((o, n))
    for _ in range(400):
        f = rng.normal(size=n)
        kn._rls_update(P, W, f, W_true @ f, lam)
    np.testing.assert_allclose(W, W_true, atol=1e-6)
    np.testing.assert_allclose(P, P.T, rtol=0, atol=0)


def test_rls_matches_batch_least_squares_with_noise():
    """Without forgetting, RLS from P0 = I/alpha is ridge regression with penalty alpha."""
    rng = np.random.default_rng(3)
    n = 8
    X = rng.normal(size=(300, n))
    w = rng.normal(size=n)
    t = X @ w + rng.normal(0, 0.1, 300)
    P = np.eye(n) / 1e-3
    W = np.zeros((1, n))
    for k in range(300):
        kn._rls_update(P, W, X[k], t[k:k + 1], 1.0)
    ridge = np.linalg.solve(X.T @ X + 1e-3 * np.eye(n), X.T @ t)
    np.testing.assert_allclose(W[0], ridge, atol=1e-8)


# --------------------------------------------------------------------------- prediction
def test_esn_predicts_better_than_moving_average(Y):
    cfg = AnomalyConfig()
    esn = EsnPredictor(cfg).fit(Y[:3000])
    pe = esn.predict_series(Y[3000:])
    pm = MovingAveragePredictor(cfg).predict_series(Y[3000:])
    for c in (0, 1, 7):
        e, m = nrmse(pe[100:, c], Y[3100:, c]), nrmse(pm[100:, c], Y[3100:, c])
        assert e < 0.7 * m, (MEAS_NAMES[c], e, m)


def test_moving_average_is_the_window_mean():
    y = np.zeros((30, 9))
    y[:, 0] = np.arange(30.0)
    p = MovingAveragePredictor(AnomalyConfig()).predict_series(y)
    assert np.isnan(p[0, 0]) and p[5, 0] == pytest.approx(2.0) and p[25, 0] == pytest.approx(np.mean(np.arange(15, 25)))


def test_training_is_reproducible(Y):
    a = EsnPredictor(AnomalyConfig(seed=7)).fit(Y[:1500])
    b = EsnPredictor(AnomalyConfig(seed=7)).fit(Y[:1500])
    np.testing.assert_array_equal(a.Wout, b.Wout)


# --------------------------------------------------------------------------- detection
def spiky(Y, period=50, amp=None, start=400, channel=0, sign=1.0):
    Yt = Y.copy()
    truth = np.zeros(len(Y), bool)
    truth[start::period] = True
    amp = 5 * Y[:, channel].std() if amp is None else amp
    Yt[truth, channel] += sign * amp
    return Yt, truth


@pytest.mark.parametrize("method", ["esn", "lpf"])
@pytest.mark.parametrize("channel", [0, 1, 7])
def test_known_spikes_give_perfect_confusion_matrix(trained, Y, method, channel):
    import copy
    det = copy.deepcopy(trained[method])
    test = Y[3000:]
    Yt, truth = spiky(test, period=50, channel=channel)
    flags, _ = det.run(Yt)
    c = an.confusion(flags[:, channel], truth)
    assert c == {"tp": int(truth.sum()), "fp": 0, "tn": int((~truth).sum()), "fn": 0}
    assert mcc(flags[:, channel], truth) == 1.0
    others = np.delete(np.arange(9), channel)
    assert not flags[:, others].any(), "a spike on one channel must not flag the others"


def test_spikes_below_the_noise_are_missed(trained, Y):
    """Spikes of half the noise std cannot be told from noise: all false negatives, MCC 0."""
    import copy
    det = copy.deepcopy(trained["esn"])
    Yt, truth = spiky(Y[3000:], period=50, amp=0.5e-3, channel=0)
    flags, _ = det.run(Yt)
    c = an.confusion(flags[:, 0], truth)
    assert c["tp"] == 0 and c["fn"] == truth.sum()
    assert mcc(flags[:, 0], truth) == 0.0


def test_step_change_is_accepted_after_max_consecutive(trained, Y):
    import copy
    det = copy.deepcopy(trained["esn"])
    Yt = Y[3000:4000].copy()
    Yt[500:, 7] += 1.0  # the y position jumps by 1 m and stays
    flags, _ = det.run(Yt)
    mc = det.cfg.max_consecutive
    assert flags[500:500 + mc, 7].all() and not flags[500 + mc, 7]
    assert flags[600:, 7].mean() < 0.05, "the channel must not lock out after a level change"


def test_step_and_run_agree(trained, Y):
    import copy
    a, b = copy.deepcopy(trained["esn"]), copy.deepcopy(trained["esn"])
    Yt, _ = spiky(Y[3000:3600], period=37, channel=1)
    fr, pr = a.run(Yt)
    fs = np.array([b.step(y)[0].copy() for y in Yt])
    np.testing.assert_array_equal(fr, fs)
    b.advance()  # the last sample's learning, which a step leaves for the time after the setpoint
    np.testing.assert_array_equal(a.pred, b.pred)
    np.testing.assert_array_equal(a.predictor.Wout, b.predictor.Wout)


def test_flagged_variance_and_filled_measurement(trained, Y):
    import copy
    det = copy.deepcopy(trained["esn"])
    r0 = np.arange(1.0, 10.0) * 1e-4
    for y in Y[3000:3400]:
        det.step(y, r0)
    y = Y[3400].copy()
    y[1] += 2.0
    flags, r = det.step(y, r0)
    assert flags.tolist() == [False, True] + [False] * 7
    np.testing.assert_array_equal(r, np.where(flags, 1e4, r0))
    assert det.y_filled[1] == pytest.approx(det.prediction[1]) and det.y_filled[0] == y[0]


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_sample_is_flagged_and_never_enters_the_reservoir(trained, Y, bad):
    import copy
    det = copy.deepcopy(trained["esn"])
    for y in Y[3000:3300]:
        det.step(y)
    twin = copy.deepcopy(det)
    y = Y[3300].copy()
    y[[0, 8]] = bad
    flags, r = det.step(y)
    assert flags[0] and flags[8] and r[0] == 1e4 and r[8] == 1e4
    assert np.all(np.isfinite(det.y_filled)) and np.all(np.isfinite(det.predictor.A))
    # the twin is fed the prediction on those channels: identical reservoir afterwards
    y2 = y.copy()
    y2[[0, 8]] = twin.pred[[0, 8]] * NORM[[0, 8]]
    twin.step(y2)
    np.testing.assert_allclose(det.predictor.A, twin.predictor.A, atol=1e-15)
    # and a NaN in the first sample after a reset
    det.reset()
    y = Y[3400].copy()
    y[3] = np.nan
    flags, _ = det.step(y)
    assert flags[3] and np.all(np.isfinite(det.predictor.A)) and np.all(np.isfinite(det.y_filled))


def test_rls_skipped_when_group_flagged(trained, Y):
    import copy
    det = copy.deepcopy(trained["esn"])
    for y in Y[3000:3400]:
        det.step(y)
    W = det.predictor.Wout.copy()
    y = Y[3400].copy()
    y[0] = np.nan
    det.step(y)
    np.testing.assert_array_equal(det.predictor.Wout[0], W[0])  # group (phi, phid, y): no update
    assert not np.array_equal(det.predictor.Wout[1], W[1])


def test_method_none_flags_only_non_finite(Y):
    det = Detector(AnomalyConfig(method="none"))
    y = Y[0].copy()
    y[2] = 1e6
    y[4] = np.nan
    flags, r = det.step(y)
    assert flags.tolist() == [False] * 4 + [True] + [False] * 4 and r[4] == 1e4
    assert det.y_filled[4] == 0.0  # no earlier value: zero


def test_bad_shapes_raise():
    det = Detector(AnomalyConfig(method="lpf"))
    with pytest.raises(ValueError, match="9 channels"):
        det.step(np.zeros(8))
    with pytest.raises(ValueError, match=r"\(T, 9\)"):
        det.train(np.zeros((100, 3)))
    with pytest.raises(ValueError, match="nominal R"):
        Detector(r_nominal=np.ones(3))
    with pytest.raises(ValueError, match="NaN"):
        Detector().train(np.full((500, 9), np.nan))


def test_mcc_and_nrmse_known_values():
    truth = np.array([1, 1, 0, 0, 0, 0], bool)
    assert mcc(truth, truth) == 1.0 and mcc(~truth, truth) == -1.0
    pred = np.array([1, 0, 1, 0, 0, 0], bool)  # tp 1 fn 1 fp 1 tn 3
    assert mcc(pred, truth) == pytest.approx((3 - 1) / math.sqrt(2 * 2 * 4 * 4))
    assert nrmse(np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.0, 5.0])) == pytest.approx(math.sqrt(4 / 3) / 4)


# --------------------------------------------------------------------------- persistence
def test_save_load_round_trip(tmp_path, trained, Y):
    import copy
    det = copy.deepcopy(trained["esn"])
    path = save_detector(det, tmp_path / "esn.npz")
    back = load_detector(path)
    assert back.cfg == det.cfg
    for k in ("Win", "Wres", "Wout", "P"):
        np.testing.assert_array_equal(getattr(back.predictor, k), getattr(det.predictor, k))
    np.testing.assert_array_equal(back.spread0, det.spread0)
    Yt, _ = spiky(Y[3000:3500], channel=7)
    f1, p1 = det.run(Yt)
    f2, p2 = back.run(Yt)
    np.testing.assert_array_equal(f1, f2)
    np.testing.assert_array_equal(p1, p2)
    # lpf and a frozen-adaptation override
    lp = save_detector(trained["lpf"], tmp_path / "lpf.npz")
    assert load_detector(lp).predictor.kind == "lpf"
    frozen = load_detector(path, det.cfg.model_copy(update={"adapt": False, "k_sigma": 6.0}))
    assert frozen.cfg.adapt is False and frozen._iprm[kn.I_ADAPT] == 0


def test_arrays_round_trip_without_a_file(trained, Y):
    """The core's stored form is plain arrays; the file module only wraps them."""
    det = trained["esn"]
    back = Detector.from_arrays(det.to_arrays())
    Yt, _ = spiky(Y[3000:3400], channel=0)
    np.testing.assert_array_equal(back.run(Yt)[0], Detector.from_arrays(det.to_arrays()).run(Yt)[0])
    arrays = {k: v for k, v in det.to_arrays().items() if k != "Win"}
    with pytest.raises(AnomalyFileError, match="my source: missing array 'Win'"):
        Detector.from_arrays(arrays, source="my source")


def test_parameter_slots_follow_the_config():
    cfg = AnomalyConfig(k_sigma=4.0, spread_rate=0.02, spread_floor=3e-5, rls_forgetting=0.99,
                        warmup_samples=7, max_consecutive=3, adapt=False, readout_input=True,
                        resync_samples=11, washout_samples=13)
    prm, iprm = kn.pack_params(cfg)
    assert prm.shape == (kn.N_PRM,) and iprm.shape == (kn.N_IPRM,) and iprm.dtype == np.int64
    assert [prm[kn.P_K_SIGMA], prm[kn.P_SPREAD_RATE], prm[kn.P_SPREAD_FLOOR], prm[kn.P_RLS_FORGETTING]] == \
        [4.0, 0.02, 3e-5, 0.99]
    assert [iprm[kn.I_WARMUP], iprm[kn.I_MAX_CONSECUTIVE], iprm[kn.I_ADAPT], iprm[kn.I_USE_INPUT],
            iprm[kn.I_RESYNC], iprm[kn.I_WASHOUT]] == [7, 3, 0, 1, 11, 13]


def test_load_errors_are_clear(tmp_path, trained):
    det = trained["esn"]
    path = save_detector(det, tmp_path / "esn.npz")
    with pytest.raises(AnomalyFileError, match="cannot read"):
        load_detector(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(AnomalyFileError, match="junk.npz"):
        load_detector(tmp_path / "junk.npz")
    z = dict(np.load(path))
    np.savez(tmp_path / "v99.npz", **{**z, "format_version": np.array(99)})
    with pytest.raises(AnomalyFileError, match="format version 99, this code reads version 1"):
        load_detector(tmp_path / "v99.npz")
    np.savez(tmp_path / "shape.npz", **{**z, "Wout": np.zeros((3, 3, 7))})
    with pytest.raises(AnomalyFileError, match=r"'Wout' has shape \(3, 3, 7\), expected \(3, 3, 51\)"):
        load_detector(tmp_path / "shape.npz")
    np.savez(tmp_path / "noP.npz", **{k: v for k, v in z.items() if k != "P"})
    with pytest.raises(AnomalyFileError, match="missing array 'P'"):
        load_detector(tmp_path / "noP.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(AnomalyFileError, match="not an anomaly-detector file"):
        load_detector(tmp_path / "other.npz")
    with pytest.raises(AnomalyFileError, match="n_reservoir=50.*asks for 40"):
        load_detector(path, AnomalyConfig(n_reservoir=40))
    with pytest.raises(AnomalyFileError, match="leak_rate=0.1.*asks for 0.2"):
        load_detector(path, AnomalyConfig(leak_rate=0.2))
    with pytest.raises(AnomalyFileError, match="method='esn'.*asks for 'lpf'"):
        load_detector(path, AnomalyConfig(method="lpf"))


# --------------------------------------------------------------------------- pipeline hooks
def test_make_detector_and_screen(tmp_path, trained, Y):
    det = open_detector("lpf")
    assert det.cfg.method == "lpf" and det.cfg.k_sigma == load("anomaly").k_sigma
    for make in (open_detector, an.make_detector):
        with pytest.raises(ValueError, match="esn, lpf or none"):
            make("kalman")
    p = save_detector(trained["esn"], tmp_path / "esn.npz")
    d = open_detector("esn", path=p, r_nominal=np.full(9, 1e-3))
    flags, r = d.screen(Y[3000], None)
    assert flags.dtype == bool and r.tolist() == [1e-3] * 9
    f2, r2 = d.screen(Y[3001], None)
    assert f2 is not flags and r2 is not r  # fresh arrays each call


def test_untrained_esn_learns_during_warmup(Y):
    """Without training data the ESN RLS-trains online after the washout; after the warm-up it
    screens without false alarms and finds spikes."""
    det = an.make_detector("esn", load("anomaly"))
    assert det.predictor.n_trained == 0
    Yt, truth = spiky(Y[:3000], period=50, start=1000, channel=7)
    flags, _ = det.run(Yt)
    c = an.confusion(flags[400:, 7], truth[400:])
    assert c["fn"] == 0 and c["fp"] <= 2
    assert flags[400:, [0, 1, 2, 3, 4, 5, 6, 8]].sum() <= 5
