"""Cross-check of the ESN against reservoirpy (a test dependency), on the same data.

Two checks:

1. Same matrices: our Win, Wres and bias injected into ``reservoirpy.nodes.Reservoir`` give the
   same states, and reservoirpy's ``RLS`` (forgetting 0.9999995, alpha 1e-6, fit_bias=False, the
   constant fed as a feature as we do) gives the same one-step predictions. Only round-off can
   differ: we require 1e-9 of the signal range (the RLS P starts at 1e6 I, so round-off in the
   weights is amplified, but the predictions are far better conditioned than the weights).
2. Same hyper-parameters, each library's own random draw (reservoirpy: ``uniform`` Win scaled by
   0.4 and ``uniform`` W scaled to sr 0.99, both connectivity 0.1, bias 0.001): the median
   one-step NRMSE over 8 seeds agrees within 20 %. Justification: over seeds the NRMSE of either
   implementation has a log standard deviation of at most ~0.12 (measured; the y channel, where
   the reservoir matters most; roll and roll rate sit on the sensor-noise floor and agree to <1 %),
   so the median of 8 has a standard error of about 0.05 in log; 20 % is about three standard
   errors of the difference of two medians, while a real implementation difference (a wrong leak,
   scaling or missing bias) changes the NRMSE by far more than that.
"""
from __future__ import annotations

import numpy as np
import pytest

from companion.core.anomaly import kernels as kn
from companion.core.anomaly import AnomalyConfig, make_reservoirs, normalise, nrmse
from tests.test_anomaly import flight

rpy_nodes = pytest.importorskip("reservoirpy.nodes")
mat_gen = pytest.importorskip("reservoirpy.mat_gen")

CFG = AnomalyConfig()
TRAIN = slice(100, 1999)


@pytest.fixture(scope="module")
def U():
    return normalise(flight(T=4000, seed=5))[:, [0, 1, 7]]  # group 0: phi, phid, y


def our_states(Win, Wres, U):
    A = np.zeros(Win.shape[0])
    S = np.empty((len(U), Win.shape[0]))
    for k in range(len(U)):
        kn._reservoir_update(A, Win, Wres, CFG.reservoir_bias, CFG.leak_rate, U[k])
        S[k] = A
    return S


def our_rls(X, U):
    P = np.eye(X.shape[1]) / CFG.rls_alpha
    W = np.zeros((3, X.shape[1]))
    for k in range(TRAIN.start, TRAIN.stop):
        kn._rls_update(P, W, X[k], U[k + 1].copy(), CFG.rls_forgetting)
    return W


def rpy_rls(X, U):
    rls = rpy_nodes.RLS(alpha=CFG.rls_alpha, forgetting=CFG.rls_forgetting, fit_bias=False)
    rls.partial_fit(X[TRAIN], U[TRAIN.start + 1:TRAIN.stop + 1])
    return rls.Wout.T


def with_const(S):
    return np.hstack([S, np.ones((len(S), 1))])


def test_same_matrices_same_states_and_predictions(U):
    Win, Wres = make_reservoirs(CFG)
    res = rpy_nodes.Reservoir(W=Wres[0].copy(), Win=Win[0].copy(), bias=np.full(50, CFG.reservoir_bias),
                              lr=CFG.leak_rate)
    S_rpy = res.run(U)
    S_our = our_states(Win[0], Wres[0], U)
    np.testing.assert_allclose(S_our, S_rpy, rtol=0, atol=1e-14)
    X = with_const(S_our)
    p_our = X[2000:-1] @ our_rls(X, U).T
    p_rpy = X[2000:-1] @ rpy_rls(X, U).T
    span = np.ptp(U, axis=0)
    assert np.all(np.abs(p_our - p_rpy).max(axis=0) < 1e-9 * span)
    # and the predictions are good ones (not two identical failures)
    for j in range(3):
        assert nrmse(p_our[:, j], U[2001:, j]) < 0.05


def test_same_hyperparameters_same_error_statistics(U):
    ours, theirs = [], []
    for seed in range(8):
        res = rpy_nodes.Reservoir(50, lr=CFG.leak_rate, sr=CFG.spectral_radius, rc_connectivity=CFG.wres_density,
                                  input_connectivity=CFG.win_density, input_scaling=CFG.win_scale,
                                  Win=mat_gen.uniform(low=-1.0, high=1.0), W=mat_gen.uniform(low=-1.0, high=1.0),
                                  bias=CFG.reservoir_bias, seed=seed)
        S = res.run(U)
        X = with_const(S)
        p = X[2100:-1] @ rpy_rls(X, U).T
        theirs.append([nrmse(p[:, j], U[2101:, j]) for j in range(3)])
        Win, Wres = make_reservoirs(AnomalyConfig(seed=seed))
        X = with_const(our_states(Win[0], Wres[0], U))
        p = X[2100:-1] @ our_rls(X, U).T
        ours.append([nrmse(p[:, j], U[2101:, j]) for j in range(3)])
    ratio = np.median(ours, axis=0) / np.median(theirs, axis=0)
    assert np.all(np.abs(np.log(ratio)) < np.log(1.2)), ratio
