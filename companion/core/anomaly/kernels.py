"""The detector's numba kernels: reservoir step and settling, readout, RLS, the detection rule,
and one step / one series of the ESN and moving-average detectors (:mod:`companion.core.anomaly`
describes the method).

The scalar settings travel as two arrays, ``prm`` (float) and ``iprm`` (int), whose slots are
named once here (``P_*``, ``I_*``) and filled by :func:`pack_params`; the kernels read them by
these names only. Everything is in normalised units (:data:`~companion.core.anomaly.config.NORM`).
"""
from __future__ import annotations

import math

import numpy as np
from companion.core.jit import kernel

_SQRT_HALF_PI = math.sqrt(math.pi / 2.0)  # E|x| = sigma sqrt(2/pi) for Gaussian x

# float slots of prm
P_K_SIGMA = 0        # threshold in spreads
P_SPREAD_RATE = 1    # EWMA rate of the winsorised |delta|
P_SPREAD_FLOOR = 2   # added to the threshold
P_RLS_FORGETTING = 3  # RLS forgetting factor lambda
N_PRM = 4
# int slots of iprm
I_WARMUP = 0            # samples after a reset in which only non-finite samples are flagged
I_MAX_CONSECUTIVE = 1   # consecutive flags after which a level change is assumed
I_ADAPT = 2             # 1: RLS-train the readout online
I_USE_INPUT = 3         # 1: the input is part of the readout features
I_RESYNC = 4            # samples accepted unscreened after a level change
I_WASHOUT = 5           # samples after a reset without RLS update
N_IPRM = 6


def pack_params(cfg) -> tuple[np.ndarray, np.ndarray]:
    """(prm, iprm) of an :class:`~companion.core.anomaly.config.AnomalyConfig`, in the slots above."""
    prm = np.empty(N_PRM)
    prm[P_K_SIGMA] = cfg.k_sigma
    prm[P_SPREAD_RATE] = cfg.spread_rate
    prm[P_SPREAD_FLOOR] = cfg.spread_floor
    prm[P_RLS_FORGETTING] = cfg.rls_forgetting
    iprm = np.empty(N_IPRM, dtype=np.int64)
    iprm[I_WARMUP] = cfg.warmup_samples
    iprm[I_MAX_CONSECUTIVE] = cfg.max_consecutive
    iprm[I_ADAPT] = int(cfg.adapt)
    iprm[I_USE_INPUT] = int(cfg.readout_input)
    iprm[I_RESYNC] = cfg.resync_samples
    iprm[I_WASHOUT] = cfg.washout_samples
    return prm, iprm


@kernel
def _reservoir_update(A, Win, Wres, b0, leak, u):
    """One leaky-tanh reservoir step in place: A = (1-l) A + l tanh(Win u + Wres A + b0)."""
    nx = A.shape[0]
    z = np.empty(nx)
    for i in range(nx):
        s = b0
        for j in range(u.shape[0]):
            s += Win[i, j] * u[j]
        for j in range(nx):
            s += Wres[i, j] * A[j]
        z[i] = s
    for i in range(nx):
        A[i] = (1.0 - leak) * A[i] + leak * math.tanh(z[i])


@kernel
def _settle(A, Win, Wres, b0, u):
    """Fixed point A = tanh(Win u + Wres A + b0) by Newton (the leak does not move it)."""
    nx = A.shape[0]
    c = Win @ u + b0
    A[:] = 0.0
    J = np.empty((nx, nx))
    for _ in range(8):
        t = np.tanh(c + Wres @ A)
        r = A - t
        if np.max(np.abs(r)) < 1e-14:
            break
        d = 1.0 - t * t
        for i in range(nx):
            for j in range(nx):
                J[i, j] = -d[i] * Wres[i, j]
            J[i, i] += 1.0
        A -= np.linalg.solve(J, r)


@kernel
def _features(f, A, u, use_input):
    nx = A.shape[0]
    for i in range(nx):
        f[i] = A[i]
    f[nx] = 1.0
    if use_input:
        for j in range(u.shape[0]):
            f[nx + 1 + j] = u[j]


@kernel
def _readout(out, Wout, f):
    for o in range(Wout.shape[0]):
        s = 0.0
        for j in range(f.shape[0]):
            s += Wout[o, j] * f[j]
        out[o] = s


@kernel
def _rls_update(P, Wout, f, target, lam):
    """RLS with forgetting, in place: k = P f/(lam + f'P f); P = (P - k f'P)/lam; Wout += e k'."""
    n = f.shape[0]
    Pf = np.empty(n)
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += P[i, j] * f[j]
        Pf[i] = s
    den = lam
    for i in range(n):
        den += f[i] * Pf[i]
    inv = 1.0 / den
    for o in range(Wout.shape[0]):
        e = target[o]
        for j in range(n):
            e -= Wout[o, j] * f[j]
        e *= inv
        for j in range(n):
            Wout[o, j] += e * Pf[j]
    il = 1.0 / lam
    for i in range(n):
        gi = Pf[i] * inv
        for j in range(i, n):
            v = (P[i, j] - gi * Pf[j]) * il
            P[i, j] = v
            P[j, i] = v


@kernel
def _esn_reset_at(u9, gidx, Win, Wres, b0, A, F, Wout, pred, use_input):
    """Put every network at its equilibrium for input u9 and compute the next prediction."""
    u = np.empty(3)
    out = np.empty(3)
    for g in range(gidx.shape[0]):
        for j in range(3):
            u[j] = u9[gidx[g, j]]
        _settle(A[g], Win[g], Wres[g], b0, u)
        _features(F[g], A[g], u, use_input)
        _readout(out, Wout[g], F[g])
        for j in range(3):
            pred[gidx[g, j]] = out[j]


@kernel
def _esn_advance(m9, rls_ok, gidx, Win, Wres, b0, leak, A, F, Wout, P, pred, lam, adapt, use_input):
    """RLS-update each network on target m9 (if allowed), then feed m9 and predict the next."""
    u = np.empty(3)
    out = np.empty(3)
    for g in range(gidx.shape[0]):
        for j in range(3):
            u[j] = m9[gidx[g, j]]
        if adapt and rls_ok[g]:
            _rls_update(P[g], Wout[g], F[g], u, lam)
        _reservoir_update(A[g], Win[g], Wres[g], b0, leak, u)
        _features(F[g], A[g], u, use_input)
        _readout(out, Wout[g], F[g])
        for j in range(3):
            pred[gidx[g, j]] = out[j]


@kernel
def _screen(yn, pred, spread, consec, n_seen, prm, iprm, flags, m, delta):
    """The detection rule on one normalised sample. Writes flags, accepted values m and delta.

    Reads prm[P_K_SIGMA], prm[P_SPREAD_RATE], prm[P_SPREAD_FLOOR] and iprm[I_WARMUP],
    iprm[I_MAX_CONSECUTIVE], iprm[I_RESYNC] (:func:`pack_params`).
    consec[c] > 0: consecutive flags; < 0: re-synchronisation samples left.
    """
    k_sigma, rate, floor = prm[P_K_SIGMA], prm[P_SPREAD_RATE], prm[P_SPREAD_FLOOR]
    warm, maxc, resync = iprm[I_WARMUP], iprm[I_MAX_CONSECUTIVE], iprm[I_RESYNC]
    for c in range(yn.shape[0]):
        v = yn[c]
        if not np.isfinite(v):
            flags[c] = True
            m[c] = pred[c]
            delta[c] = np.nan
            continue
        d = v - pred[c]
        delta[c] = d
        ad = abs(d)
        thr = k_sigma * _SQRT_HALF_PI * spread[c] + floor
        flag = False
        if consec[c] < 0:  # re-synchronising after a level change: accept
            consec[c] += 1
        elif n_seen >= warm and ad > thr:
            if consec[c] < maxc:
                flag = True
            else:
                consec[c] = -resync
        flags[c] = flag
        if flag:
            consec[c] += 1
            m[c] = pred[c]
        else:
            if consec[c] > 0:
                consec[c] = 0
            m[c] = v
            # winsorised EWMA of |delta|: an outlier moves the spread by at most rate * thr
            spread[c] = (1.0 - rate) * spread[c] + rate * min(ad, thr)


@kernel
def _normalised(y9, norm):
    yn = np.empty(y9.shape[0])
    for c in range(y9.shape[0]):
        yn[c] = y9[c] / norm[c]
    return yn


@kernel
def _first_sample(yn, consec, flags, m, delta):
    """The first sample after a reset: nothing to compare with; only a non-finite one is flagged
    (and replaced by 0)."""
    for c in range(yn.shape[0]):
        m[c] = yn[c] if np.isfinite(yn[c]) else 0.0
        flags[c] = not np.isfinite(yn[c])
        delta[c] = 0.0
        consec[c] = 0


@kernel
def esn_screen(y9, norm, gidx, Win, Wres, b0, A, F, Wout, pred, spread, consec, counters, prm, iprm,
               flags, m, delta, rls_ok):
    """The first half of :func:`esn_detect_step`: screen y9 (physical units) against the prediction.
    Writes flags, the accepted values m and, per network, whether its readout may learn from them
    (``rls_ok``); returns whether :func:`esn_advance_step` must follow (not after the first sample
    since a reset, which settles the reservoir at once)."""
    yn = _normalised(y9, norm)
    if counters[0] == 0:
        # first sample after a reset: settle the reservoir there; nothing to compare with yet
        _first_sample(yn, consec, flags, m, delta)
        _esn_reset_at(m, gidx, Win, Wres, b0, A, F, Wout, pred, iprm[I_USE_INPUT] != 0)
        counters[0] = 1
        return False
    _screen(yn, pred, spread, consec, counters[0], prm, iprm, flags, m, delta)
    for g in range(gidx.shape[0]):
        ok = counters[0] > iprm[I_WASHOUT]  # past the washout (inside the warm-up all samples are accepted)
        for j in range(3):
            if flags[gidx[g, j]]:
                ok = False
        rls_ok[g] = ok
    counters[0] += 1
    return True


@kernel
def esn_advance_step(m, rls_ok, gidx, Win, Wres, b0, leak, A, F, Wout, P, pred, prm, iprm):
    """The second half of :func:`esn_detect_step`: the readouts learn from the accepted values m,
    the reservoirs take them in, and the next sample is predicted. Needs nothing of the next
    measurement, so a live loop runs it between steps (:meth:`Detector.advance`)."""
    _esn_advance(m, rls_ok, gidx, Win, Wres, b0, leak, A, F, Wout, P, pred, prm[P_RLS_FORGETTING], iprm[I_ADAPT] != 0,
                 iprm[I_USE_INPUT] != 0)


@kernel
def esn_detect_step(y9, norm, gidx, Win, Wres, b0, leak, A, F, Wout, P, pred, spread, consec,
                    counters, prm, iprm, flags, m, delta):
    """One Detector step for the ESN: screen y9 (physical units), update, predict the next
    (:func:`esn_screen`, then :func:`esn_advance_step`).

    counters = [n_seen]; prm, iprm: the rule's and the RLS's settings in the slots of
    :func:`pack_params`; b0 and leak (the reservoir bias and leak rate) are passed as such.
    """
    rls_ok = np.empty(gidx.shape[0], dtype=np.bool_)
    if esn_screen(y9, norm, gidx, Win, Wres, b0, A, F, Wout, pred, spread, consec, counters, prm, iprm,
                  flags, m, delta, rls_ok):
        esn_advance_step(m, rls_ok, gidx, Win, Wres, b0, leak, A, F, Wout, P, pred, prm, iprm)


@kernel
def esn_detect_run(Y, norm, gidx, Win, Wres, b0, leak, A, F, Wout, P, pred, spread, consec,
                   counters, prm, iprm, flags_out, pred_out):
    """esn_detect_step over a (T, 9) series; pred_out[k] is the prediction screened at step k."""
    n = Y.shape[1]
    m = np.empty(n)
    delta = np.empty(n)
    fl = np.empty(n, dtype=np.bool_)
    for k in range(Y.shape[0]):
        for c in range(n):
            pred_out[k, c] = pred[c] * norm[c] if counters[0] > 0 else np.nan
        esn_detect_step(Y[k], norm, gidx, Win, Wres, b0, leak, A, F, Wout, P, pred, spread, consec,
                        counters, prm, iprm, fl, m, delta)
        flags_out[k] = fl


@kernel
def esn_predict_run(Yn, gidx, Win, Wres, b0, leak, A, F, Wout, P, lam, adapt, use_input,
                    washout, pred_out):
    """Open-loop one-step prediction over a normalised (T, 9) series from a reset.

    pred_out[k] = prediction of Yn[k] made after Yn[k-1] (pred_out[0] = NaN). With ``adapt`` the
    readout is RLS-trained on every target after the first ``washout`` samples (training)."""
    T, n = Yn.shape
    pred = np.empty(n)
    G = gidx.shape[0]
    ok = np.ones(G, dtype=np.bool_)
    no = np.zeros(G, dtype=np.bool_)
    _esn_reset_at(Yn[0], gidx, Win, Wres, b0, A, F, Wout, pred, use_input)
    pred_out[0, :] = np.nan
    for k in range(1, T):
        pred_out[k] = pred
        _esn_advance(Yn[k], ok if (adapt and k > washout) else no, gidx, Win, Wres, b0, leak, A,
                     F, Wout, P, pred, lam, adapt, use_input)


@kernel
def ma_detect_step(y9, norm, buf, pred, spread, consec, counters, prm, iprm, flags, m, delta):
    """One Detector step for the moving average. counters = [n_seen, write position]; prm, iprm
    as in :func:`esn_detect_step`."""
    n = y9.shape[0]
    W = buf.shape[0]
    yn = _normalised(y9, norm)
    if counters[0] == 0:
        _first_sample(yn, consec, flags, m, delta)
        for c in range(n):
            for w in range(W):
                buf[w, c] = m[c]
            pred[c] = m[c]
        counters[0] = 1
        counters[1] = 0
        return
    _screen(yn, pred, spread, consec, counters[0], prm, iprm, flags, m, delta)
    pos = counters[1]
    for c in range(n):
        buf[pos, c] = m[c]
    counters[1] = (pos + 1) % W
    for c in range(n):
        s = 0.0
        for w in range(W):
            s += buf[w, c]
        pred[c] = s / W
    counters[0] += 1


@kernel
def ma_detect_run(Y, norm, buf, pred, spread, consec, counters, prm, iprm, flags_out, pred_out):
    n = Y.shape[1]
    m = np.empty(n)
    delta = np.empty(n)
    fl = np.empty(n, dtype=np.bool_)
    for k in range(Y.shape[0]):
        for c in range(n):
            pred_out[k, c] = pred[c] * norm[c] if counters[0] > 0 else np.nan
        ma_detect_step(Y[k], norm, buf, pred, spread, consec, counters, prm, iprm, fl, m, delta)
        flags_out[k] = fl
