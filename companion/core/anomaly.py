"""Sensor-anomaly detection: Echo State Network predictor, moving-average baseline, peak rule.

Paper section II-D and Table I (Diget, Hasan, Manoonpong). Pure core: arrays in, arrays out; the
only file I/O is the explicit :meth:`Detector.save` / :meth:`Detector.load` pair.

Channels
    The 9 measurement channels are in :data:`companion.core.model.MEAS_NAMES` order
    ``phi, phid, theta, thetad, psi, psid, x, y, z``. Three networks see the groups
    (phi, phid, y), (theta, thetad, x), (psi, psid, z) (:data:`GROUPS`). Inputs are normalised:
    angles / (pi/2), rates / pi, positions / 100 (:data:`NORM`). Every internal quantity (state,
    prediction, prediction error, spread) is in these normalised units.

ESN (eq. 11)
    ``A_k = (1 - l) A_{k-1} + l tanh(Win M_k + Wres A_{k-1} + b0)``, prediction of the next
    sample ``N_{k+1} = Wout f_k``. Nx = 50; Win ~ U[-0.4, 0.4] and Wres ~ U[-1, 1], each with
    exactly ``round(0.1 * size)`` non-zero entries at random positions (redrawn if an input column
    would be all zero, so that every input reaches the reservoir); Wres scaled to spectral radius
    0.99; l = 0.1; b0 = 0.001 added to every neuron.

    Readout features ``f_k``: decision, documented here. The paper writes ``N = Wout A``. We
    append a constant 1 (a readout bias) always: the positions have a large non-zero mean and a
    reservoir bias of 0.001 is too weak a constant to carry it. Optionally (``readout_input``) the
    current input ``M_k`` is appended as well, the standard "[1; u; x]" ESN readout
    (Lukosevicius 2012). Default off, as in the paper: measured on our development signals, the
    input in the readout predicts clean signals about 7x better but passes input noise straight
    through (roll NRMSE 0.86 against 0.15 without it at 100 % noise, readout frozen), and the
    reservoir alone (leak 0.1, a bank of slow filters) is what lets the ESN beat the moving
    average under noise (``docs/anomaly.md``).

    Readout training: recursive least squares with forgetting 0.9999995 and P0 = I / alpha
    (alpha = 1e-6), one P per network (the three outputs of a network share its features):
    ``k = P f / (lam + f' P f)``; ``P = (P - k f' P) / lam`` (then symmetrised);
    ``Wout += (target - Wout f) k'``. Seeded: network g uses ``SeedSequence(seed).spawn(3)[g]``.

Moving average (baseline, paper's "LPF")
    Prediction of the next sample = mean of the last ``lpf_window`` (10) accepted samples.

Detection rule (the paper names none; ours)
    Per channel c and step k, with prediction error ``delta = M_k - N_k`` (normalised):

    * a non-finite sample is always flagged;
    * ``s`` is a robust running spread of the error: an exponentially weighted mean of
      ``|delta|`` (rate ``spread_rate``), winsorised at the current threshold, scaled by
      sqrt(pi/2) so that it estimates a Gaussian standard deviation; it is updated only with
      accepted samples, so a spike cannot raise its own threshold;
    * the channel is flagged when ``|delta| > k_sigma * s + spread_floor``;
    * peaks are short: after ``max_consecutive`` consecutive finite flagged samples the signal has
      really moved (a level change, not a peak): that channel's next ``resync_samples`` samples
      are accepted unscreened while the predictor re-synchronises, instead of locking the channel
      out for ever (a persistent bias is therefore not an anomaly for this rule);
    * during the first ``warmup_samples`` after a reset only non-finite samples are flagged.

    A flagged sample never enters the predictor: the prediction is fed instead (for the ESN the
    reservoir state, for the moving average its window), and the RLS update of that network is
    skipped for that step. The same rule, with the same parameters, screens both predictors.
    A flagged channel's variance in the estimator's R becomes ``flagged_variance`` (1e4) for that
    step. Method ``none`` flags only non-finite samples.

Hot path: one numba kernel call per :meth:`Detector.step` (3 networks, predict, screen, RLS).
"""
from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Literal

import numpy as np
from numba import njit
from pydantic import Field

from companion.base.config import CONFIG_DIR, ConfigError, Frozen, load
from companion.core.model import MEAS_NAMES

NY = 9
FORMAT_VERSION = 1
#: Indices into MEAS_NAMES of each network's (angle, rate, position) inputs.
GROUPS = np.array([[0, 1, 7], [2, 3, 6], [4, 5, 8]], dtype=np.int64)
#: Normalisation divisor per channel: angles / (pi/2), rates / pi, positions / 100.
NORM = np.array([math.pi / 2, math.pi, math.pi / 2, math.pi, math.pi / 2, math.pi, 100.0, 100.0, 100.0])
_SQRT_HALF_PI = math.sqrt(math.pi / 2.0)  # E|x| = sigma sqrt(2/pi) for Gaussian x

_log = logging.getLogger(__name__)

assert MEAS_NAMES == ("phi", "phid", "theta", "thetad", "psi", "psid", "x", "y", "z")


class AnomalyConfig(Frozen):
    """Anomaly detector settings; defaults are the paper's Table I and our detection rule."""

    method: Literal["esn", "lpf", "none"] = "esn"
    adapt: bool = Field(True, description="keep training the RLS readout online")
    seed: int = 0
    # ESN (Table I)
    n_reservoir: int = Field(50, ge=2, le=1000)
    win_scale: float = Field(0.4, gt=0)
    win_density: float = Field(0.1, gt=0, le=1)
    wres_density: float = Field(0.1, gt=0, le=1)
    spectral_radius: float = Field(0.99, gt=0)
    leak_rate: float = Field(0.1, gt=0, le=1)
    reservoir_bias: float = 0.001
    rls_forgetting: float = Field(0.9999995, gt=0.9, le=1)
    rls_alpha: float = Field(1e-6, gt=0)
    readout_input: bool = Field(False, description="append the current input to the readout features")
    washout_samples: int = Field(100, ge=0, description="training samples not used for RLS after each reset")
    # moving-average baseline
    lpf_window: int = Field(10, ge=1, le=10000)
    # detection rule
    k_sigma: float = Field(5.0, gt=0)
    spread_rate: float = Field(0.01, gt=0, le=1)
    spread_floor: float = Field(1e-5, ge=0, description="added to the threshold, normalised units")
    max_consecutive: int = Field(5, ge=1)
    resync_samples: int = Field(200, ge=0, description="samples accepted unscreened after a level change")
    warmup_samples: int = Field(300, ge=0, description="after a reset only non-finite samples are flagged (reservoir transient, 3 s at 100 Hz)")
    flagged_variance: float = Field(1e4, gt=0)

    @property
    def n_features(self) -> int:
        return self.n_reservoir + 1 + (3 if self.readout_input else 0)


class AnomalyFileError(ValueError):
    """A saved detector file is missing, of another format version, or of the wrong shape."""


# =========================================================================== numba kernels
@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
def _features(f, A, u, use_input):
    nx = A.shape[0]
    for i in range(nx):
        f[i] = A[i]
    f[nx] = 1.0
    if use_input:
        for j in range(u.shape[0]):
            f[nx + 1 + j] = u[j]


@njit(cache=True)
def _readout(out, Wout, f):
    for o in range(Wout.shape[0]):
        s = 0.0
        for j in range(f.shape[0]):
            s += Wout[o, j] * f[j]
        out[o] = s


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
def _screen(yn, pred, spread, consec, n_seen, prm, iprm, flags, m, delta):
    """The detection rule on one normalised sample. Writes flags, accepted values m and delta.

    prm = [k_sigma, spread_rate, spread_floor, ...]; iprm = [warmup, max_consecutive, ., ., resync].
    consec[c] > 0: consecutive flags; < 0: re-synchronisation samples left.
    """
    k_sigma, rate, floor = prm[0], prm[1], prm[2]
    warm, maxc, resync = iprm[0], iprm[1], iprm[4]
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


@njit(cache=True)
def esn_detect_step(y9, norm, gidx, Win, Wres, b0, leak, A, F, Wout, P, pred, spread, consec,
                    counters, prm, iprm, flags, m, delta):
    """One Detector step for the ESN: screen y9 (physical units), update, predict the next.

    counters = [n_seen]; prm = [k_sigma, spread_rate, spread_floor, lam, b0, leak];
    iprm = [warmup, max_consecutive, adapt, use_input, resync_samples, washout_samples].
    """
    n = y9.shape[0]
    yn = np.empty(n)
    for c in range(n):
        yn[c] = y9[c] / norm[c]
    use_input = iprm[3] != 0
    if counters[0] == 0:
        # first sample after a reset: settle the reservoir there; nothing to compare with yet
        for c in range(n):
            m[c] = yn[c] if np.isfinite(yn[c]) else 0.0
            flags[c] = not np.isfinite(yn[c])
            delta[c] = 0.0
            consec[c] = 0
        _esn_reset_at(m, gidx, Win, Wres, b0, A, F, Wout, pred, use_input)
        counters[0] = 1
        return
    _screen(yn, pred, spread, consec, counters[0], prm, iprm, flags, m, delta)
    G = gidx.shape[0]
    rls_ok = np.empty(G, dtype=np.bool_)
    for g in range(G):
        ok = counters[0] > iprm[5]  # past the washout (inside the warm-up all samples are accepted)
        for j in range(3):
            if flags[gidx[g, j]]:
                ok = False
        rls_ok[g] = ok
    _esn_advance(m, rls_ok, gidx, Win, Wres, b0, leak, A, F, Wout, P, pred, prm[3], iprm[2] != 0,
                 use_input)
    counters[0] += 1


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
def ma_detect_step(y9, norm, buf, pred, spread, consec, counters, prm, iprm, flags, m, delta):
    """One Detector step for the moving average. counters = [n_seen, write position]."""
    n = y9.shape[0]
    W = buf.shape[0]
    yn = np.empty(n)
    for c in range(n):
        yn[c] = y9[c] / norm[c]
    if counters[0] == 0:
        for c in range(n):
            m[c] = yn[c] if np.isfinite(yn[c]) else 0.0
            flags[c] = not np.isfinite(yn[c])
            delta[c] = 0.0
            consec[c] = 0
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


@njit(cache=True)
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


# =========================================================================== predictors
def _sparse_uniform(rng: np.random.Generator, shape: tuple[int, int], scale: float, density: float,
                    min_per_col: int = 0) -> np.ndarray:
    size = shape[0] * shape[1]
    nnz = max(1, int(round(density * size)))
    for _ in range(1000):
        W = np.zeros(size)
        idx = rng.choice(size, size=nnz, replace=False)
        W[idx] = rng.uniform(-scale, scale, size=nnz)
        W = W.reshape(shape)
        if min_per_col == 0 or np.all(np.count_nonzero(W, axis=0) >= min_per_col):
            return W
    raise ValueError(f"cannot draw a {shape} matrix of density {density} with every column connected")


def spectral_radius(W: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(W))))


def make_reservoirs(cfg: AnomalyConfig, n_groups: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Seeded Win (G, Nx, 3) and Wres (G, Nx, Nx) of Table I."""
    nx = cfg.n_reservoir
    Win = np.empty((n_groups, nx, 3))
    Wres = np.empty((n_groups, nx, nx))
    for g, ss in enumerate(np.random.SeedSequence(cfg.seed).spawn(n_groups)):
        rng = np.random.default_rng(ss)
        Win[g] = _sparse_uniform(rng, (nx, 3), cfg.win_scale, cfg.win_density, min_per_col=1)
        for _ in range(100):
            W = _sparse_uniform(rng, (nx, nx), 1.0, cfg.wres_density)
            rho = spectral_radius(W)
            if rho > 1e-9:
                break
        else:  # pragma: no cover - only for absurd densities
            raise ValueError("reservoir matrix is nilpotent for every draw; raise wres_density")
        Wres[g] = W * (cfg.spectral_radius / rho)
    return Win, Wres


def normalise(Y: np.ndarray) -> np.ndarray:
    return np.asarray(Y, dtype=float) / NORM


def _as_series(Y) -> list[np.ndarray]:
    if isinstance(Y, np.ndarray) and Y.ndim == 2:
        Y = [Y]
    out = []
    for y in Y:
        y = np.ascontiguousarray(y, dtype=float)
        if y.ndim != 2 or y.shape[1] != NY:
            raise ValueError(f"measurements must be (T, {NY}) arrays in MEAS_NAMES order, got {y.shape}")
        out.append(y)
    return out


class EsnPredictor:
    """Three ESNs with RLS readouts (see the module docstring). All arrays are public."""

    kind = "esn"

    def __init__(self, cfg: AnomalyConfig):
        self.cfg = cfg
        self.gidx = GROUPS.copy()
        self.Win, self.Wres = make_reservoirs(cfg, len(GROUPS))
        G, nf = len(GROUPS), cfg.n_features
        self.Wout = np.zeros((G, 3, nf))
        self.P = np.repeat((np.eye(nf) / cfg.rls_alpha)[None], G, axis=0)
        self.A = np.zeros((G, cfg.n_reservoir))
        self.F = np.zeros((G, nf))
        self.n_trained = 0

    def fit(self, Y) -> "EsnPredictor":
        """RLS-train the readouts on one (T, 9) flight or a list of them (physical units)."""
        for y in _as_series(Y):
            if not np.all(np.isfinite(y)):
                raise ValueError("training measurements contain NaN or inf")
            self._run(normalise(y), adapt=True, washout=self.cfg.washout_samples)
            self.n_trained += max(0, y.shape[0] - 1 - self.cfg.washout_samples)
        return self

    def predict_series(self, Y: np.ndarray, adapt: bool = False) -> np.ndarray:
        """One-step predictions (T, 9), physical units, open loop from a reset (row 0 NaN).

        With ``adapt`` the readout keeps learning during the run (it is modified in place)."""
        (y,) = _as_series([Y])
        return self._run(normalise(y), adapt=adapt, washout=0) * NORM

    def _run(self, Yn, adapt, washout):
        out = np.empty_like(Yn)
        c = self.cfg
        esn_predict_run(Yn, self.gidx, self.Win, self.Wres, c.reservoir_bias, c.leak_rate, self.A,
                        self.F, self.Wout, self.P, c.rls_forgetting, adapt, c.readout_input,
                        washout, out)
        return out


class MovingAveragePredictor:
    """Mean of the last ``lpf_window`` samples as the prediction of the next (no training)."""

    kind = "lpf"

    def __init__(self, cfg: AnomalyConfig):
        self.cfg = cfg
        self.n_trained = 0

    def fit(self, Y) -> "MovingAveragePredictor":
        _as_series(Y)
        return self

    def predict_series(self, Y: np.ndarray, adapt: bool = False) -> np.ndarray:
        (y,) = _as_series([Y])
        W = self.cfg.lpf_window
        c = np.cumsum(np.vstack([np.zeros((1, NY)), y]), axis=0)
        out = np.full_like(y, np.nan)
        k = np.arange(1, y.shape[0])
        lo = np.maximum(k - W, 0)
        out[1:] = (c[k] - c[lo]) / (k - lo)[:, None]
        return out


def make_predictor(cfg: AnomalyConfig):
    if cfg.method == "esn":
        return EsnPredictor(cfg)
    if cfg.method == "lpf":
        return MovingAveragePredictor(cfg)
    return None


# =========================================================================== detector
class Detector:
    """Screens one 9-channel measurement per step; see the module docstring for the rule.

    >>> det = Detector(cfg).train(flights)          # or Detector.load("esn.npz")
    >>> flags, r = det.step(y9, r_nominal_diag)     # r: R diagonal with flagged entries 1e4
    >>> det.y_filled                                # y9 with flagged entries -> prediction
    """

    def __init__(self, cfg: AnomalyConfig | None = None, r_nominal: np.ndarray | None = None):
        self.cfg = cfg = cfg or AnomalyConfig()
        self.predictor = make_predictor(cfg)
        self.r_nominal = np.ones(NY) if r_nominal is None else self._check_r(r_nominal)
        self.spread0 = np.zeros(NY)  # initial spread (normalised), from training residuals
        self._prm = np.array([cfg.k_sigma, cfg.spread_rate, cfg.spread_floor, cfg.rls_forgetting])
        self._iprm = np.array([cfg.warmup_samples, cfg.max_consecutive, int(cfg.adapt),
                               int(cfg.readout_input), cfg.resync_samples, cfg.washout_samples],
                              dtype=np.int64)
        self._flags = np.zeros(NY, dtype=bool)
        self._m = np.zeros(NY)
        self._delta = np.zeros(NY)
        self._r = np.empty(NY)
        self.reset()

    @staticmethod
    def _check_r(r) -> np.ndarray:
        r = np.asarray(r, dtype=float).reshape(-1)
        if r.shape != (NY,):
            raise ValueError(f"nominal R diagonal must have {NY} entries, got {r.shape}")
        return r.copy()

    # ---------------------------------------------------------------- training
    def train(self, Y) -> "Detector":
        """Train the predictor on (T, 9) flight measurements (physical units, MEAS_NAMES order)
        and set the initial error spread from the trained predictor's residuals on that data."""
        flights = _as_series(Y)
        if self.predictor is None:
            return self
        self.predictor.fit(flights)
        res = []
        for y in flights:
            p = self._predict_frozen(y)
            skip = max(1, self.cfg.washout_samples if self.cfg.method == "esn" else self.cfg.lpf_window)
            res.append(np.abs((y[skip:] - p[skip:]) / NORM))
        res = np.vstack(res) if res else np.zeros((0, NY))
        if res.shape[0]:
            self.spread0 = res.mean(axis=0)
        self.reset()
        return self

    def _predict_frozen(self, y):
        if isinstance(self.predictor, EsnPredictor):
            P = self.predictor
            saved = (P.Wout.copy(), P.P.copy())
            out = P.predict_series(y, adapt=False)
            P.Wout[:], P.P[:] = saved
            return out
        return self.predictor.predict_series(y)

    # ---------------------------------------------------------------- online
    def reset(self) -> None:
        """Forget the online state (reservoir, window, spread, counters); keep the training."""
        cfg = self.cfg
        self.spread = self.spread0.copy()
        self.consec = np.zeros(NY, dtype=np.int64)
        self.counters = np.zeros(2, dtype=np.int64)
        self.pred = np.zeros(NY)
        self._buf = np.zeros((cfg.lpf_window, NY))
        self._last = np.zeros(NY)
        self.y_filled = np.zeros(NY)

    def step(self, y9, r_diag: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Screen one measurement (9,) in MEAS_NAMES order, physical units.

        Returns ``(flags, r)``: flags (9,) bool, and the R diagonal to use this step: ``r_diag``
        (default: the constructor's ``r_nominal``) with flagged channels set to
        ``flagged_variance``. ``self.y_filled`` is y9 with flagged channels replaced by the
        prediction (finite always), ``self.prediction`` the prediction y9 was compared with.
        The returned arrays are reused by the next call: copy them to keep them.
        """
        y = np.asarray(y9, dtype=float)
        if y.shape != (NY,):
            raise ValueError(f"a measurement has {NY} channels in MEAS_NAMES order, got shape {y.shape}")
        fl, m = self._flags, self._m
        self.prediction = self.pred * NORM
        p = self.predictor
        if p is None:
            fin = np.isfinite(y)
            np.logical_not(fin, out=fl)
            self._last = np.where(fin, y, self._last)
            m[:] = self._last / NORM
            self.counters[0] += 1
        elif p.kind == "esn":
            esn_detect_step(y, NORM, p.gidx, p.Win, p.Wres, self.cfg.reservoir_bias, self.cfg.leak_rate,
                            p.A, p.F, p.Wout, p.P, self.pred, self.spread, self.consec, self.counters,
                            self._prm, self._iprm, fl, m, self._delta)
        else:
            ma_detect_step(y, NORM, self._buf, self.pred, self.spread, self.consec, self.counters,
                           self._prm, self._iprm, fl, m, self._delta)
        np.multiply(m, NORM, out=self.y_filled)
        r = self._r
        r[:] = self.r_nominal if r_diag is None else r_diag
        r[fl] = self.cfg.flagged_variance
        return fl, r

    def screen(self, y9, r_diag: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`step` returning fresh arrays (the pipeline's ``Detector`` protocol)."""
        flags, r = self.step(y9, r_diag)
        return flags.copy(), r.copy()

    def run(self, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Screen a (T, 9) series from the current state. Returns (flags (T, 9), predictions
        (T, 9) the samples were compared with, physical units; NaN where none existed)."""
        (y,) = _as_series([Y])
        T = y.shape[0]
        flags = np.zeros((T, NY), dtype=bool)
        preds = np.empty((T, NY))
        p = self.predictor
        if p is None:
            flags[:] = ~np.isfinite(y)
            preds[:] = np.nan
            return flags, preds
        if p.kind == "esn":
            esn_detect_run(y, NORM, p.gidx, p.Win, p.Wres, self.cfg.reservoir_bias, self.cfg.leak_rate,
                           p.A, p.F, p.Wout, p.P, self.pred, self.spread, self.consec, self.counters,
                           self._prm, self._iprm, flags, preds)
        else:
            ma_detect_run(y, NORM, self._buf, self.pred, self.spread, self.consec, self.counters,
                          self._prm, self._iprm, flags, preds)
        return flags, preds

    # ---------------------------------------------------------------- persistence
    def save(self, path: str | Path) -> Path:
        """Write the trained detector (config, weights, RLS P, spread) to an .npz file."""
        path = Path(path)
        arrays = {"format_version": np.array(FORMAT_VERSION), "config_json": np.array(self.cfg.model_dump_json()),
                  "spread0": self.spread0, "r_nominal": self.r_nominal}
        p = self.predictor
        if isinstance(p, EsnPredictor):
            arrays.update(Win=p.Win, Wres=p.Wres, Wout=p.Wout, P=p.P, n_trained=np.array(p.n_trained))
        with open(path, "wb") as fh:
            np.savez_compressed(fh, **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path, cfg: AnomalyConfig | None = None) -> "Detector":
        """Load a saved detector. ``cfg``, if given, must agree with the file on the network
        (:data:`_TRAINED_KEYS`); its detection-rule, RLS and adaptation settings replace the saved
        ones. Raises :class:`AnomalyFileError` naming the file and what is wrong."""
        path = Path(path)
        try:
            z = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise AnomalyFileError(f"{path}: cannot read anomaly-detector file: {err}") from None
        with z:
            if "format_version" not in z.files or "config_json" not in z.files:
                raise AnomalyFileError(f"{path}: not an anomaly-detector file (no format_version/config_json)")
            ver = int(z["format_version"])
            if ver != FORMAT_VERSION:
                raise AnomalyFileError(f"{path}: format version {ver}, this code reads version {FORMAT_VERSION}")
            try:
                saved = AnomalyConfig.model_validate(json.loads(str(z["config_json"])))
            except Exception as err:  # noqa: BLE001 - report any config decoding problem
                raise AnomalyFileError(f"{path}: stored config is invalid: {err}") from None
            if cfg is None:
                cfg = saved
            for key in _TRAINED_KEYS:
                if getattr(cfg, key) != getattr(saved, key):
                    raise AnomalyFileError(f"{path}: file has {key}={getattr(saved, key)!r}, "
                                           f"config asks for {getattr(cfg, key)!r}")
            det = cls(cfg)
            det.spread0 = _get(z, path, "spread0", (NY,))
            det.r_nominal = _get(z, path, "r_nominal", (NY,))
            p = det.predictor
            if isinstance(p, EsnPredictor):
                G, nx, nf = len(GROUPS), cfg.n_reservoir, cfg.n_features
                p.Win = _get(z, path, "Win", (G, nx, 3))
                p.Wres = _get(z, path, "Wres", (G, nx, nx))
                p.Wout = _get(z, path, "Wout", (G, 3, nf))
                p.P = _get(z, path, "P", (G, nf, nf))
                p.n_trained = int(z["n_trained"]) if "n_trained" in z.files else 0
        det.reset()
        return det


#: Settings a trained file fixes: a config given to :meth:`Detector.load` must agree on these.
_TRAINED_KEYS = ("method", "n_reservoir", "readout_input", "seed", "win_scale", "win_density", "wres_density",
                 "spectral_radius", "leak_rate", "reservoir_bias")


#: Where the shipped trained detectors live (``companion experiment train-detector`` writes them).
DETECTOR_DIR = CONFIG_DIR / "detectors"


def default_detector_path(kind: str = "esn") -> Path:
    """The shipped trained detector of ``kind``: ``configs/detectors/<kind>_default.npz``."""
    return DETECTOR_DIR / f"{kind}_default.npz"


def make_detector(kind: str = "esn", cfg: AnomalyConfig | None = None, path: str | Path | None | bool = None,
                  train=None, r_nominal: np.ndarray | None = None) -> Detector:
    """A detector of ``kind`` (esn | lpf | none) with ``cfg`` (default: configs/anomaly.yaml).

    ``path``: load a trained detector saved by :meth:`Detector.save` (the file must match the
    network settings). ``train``: (T, 9) flight(s) to train on instead. With neither, the shipped
    trained detector :func:`default_detector_path` is loaded if it exists and matches ``cfg``'s
    network settings (else a warning is logged and the detector starts untrained).
    ``path=False`` asks for an untrained detector: an ESN then learns online from the first
    samples (nothing but NaN/inf is flagged during the warm-up, RLS runs after the washout)."""
    if kind not in ("esn", "lpf", "none"):
        raise ValueError(f"anomaly detector kind must be esn, lpf or none, got {kind!r}")
    cfg = validate_cfg((cfg or load("anomaly")).model_dump() | {"method": kind})
    if path is True:
        raise ValueError("path must be a file, None (the shipped default) or False (untrained)")
    if path is False:
        path = None
    elif path is None and train is None and kind != "none":
        default = default_detector_path(kind)
        if default.exists():
            try:
                return _finish(Detector.load(default, cfg), r_nominal)
            except AnomalyFileError as err:
                _log.warning("shipped detector not used, starting untrained: %s", err)
        else:
            _log.warning("no trained %s detector at %s (companion experiment train-detector); "
                         "starting untrained", kind, default)
    if path is not None:
        det = Detector.load(path, cfg)
    else:
        det = Detector(cfg)
        if train is not None:
            det.train(train)
    return _finish(det, r_nominal)


def _finish(det: Detector, r_nominal) -> Detector:
    if r_nominal is not None:
        det.r_nominal = det._check_r(r_nominal)
    return det


def validate_cfg(data: dict, src: str = "<anomaly config>") -> AnomalyConfig:
    from companion.base.config import validate

    return validate(AnomalyConfig, data, src)


def _get(z, path, key, shape) -> np.ndarray:
    if key not in z.files:
        raise AnomalyFileError(f"{path}: missing array '{key}'")
    a = np.ascontiguousarray(z[key], dtype=float)
    if a.shape != tuple(shape):
        raise AnomalyFileError(f"{path}: array '{key}' has shape {a.shape}, expected {tuple(shape)}")
    if not np.all(np.isfinite(a)):
        raise AnomalyFileError(f"{path}: array '{key}' contains NaN or inf")
    return a


# =========================================================================== metrics
def confusion(pred: np.ndarray, truth: np.ndarray) -> dict[str, int]:
    pred, truth = np.asarray(pred, bool), np.asarray(truth, bool)
    return {"tp": int(np.sum(pred & truth)), "fp": int(np.sum(pred & ~truth)),
            "tn": int(np.sum(~pred & ~truth)), "fn": int(np.sum(~pred & truth))}


def mcc(pred: np.ndarray, truth: np.ndarray) -> float:
    """Matthews correlation coefficient, paper eq. (18); 0 when a marginal is empty."""
    c = confusion(pred, truth)
    tp, fp, tn, fn = (float(c[k]) for k in ("tp", "fp", "tn", "fn"))
    den = math.sqrt((tp + fp) * (tp + fn) * (tn + fp) * (tn + fn))
    return 0.0 if den == 0 else (tp * tn - fp * fn) / den


def nrmse(pred: np.ndarray, target: np.ndarray) -> float:
    """Paper eq. (16): RMS error over the target's range (finite pairs only)."""
    pred, target = np.asarray(pred, float), np.asarray(target, float)
    ok = np.isfinite(pred) & np.isfinite(target)
    rng = np.max(target[ok]) - np.min(target[ok])
    return float(np.sqrt(np.mean((pred[ok] - target[ok]) ** 2)) / rng) if rng > 0 else float("nan")


__all__ = ["AnomalyConfig", "AnomalyFileError", "Detector", "EsnPredictor", "MovingAveragePredictor",
           "GROUPS", "NORM", "FORMAT_VERSION", "DETECTOR_DIR", "default_detector_path", "make_detector", "make_predictor", "make_reservoirs",
           "spectral_radius", "normalise", "confusion", "mcc", "nrmse", "ConfigError"]
