"""The detector's predictors of the next sample: three seeded Echo State Networks with RLS
readouts (:class:`EsnPredictor`) and the moving-average baseline (:class:`MovingAveragePredictor`);
:mod:`companion.core.anomaly` describes both."""
from __future__ import annotations

import numpy as np

from companion.core.anomaly.config import GROUPS, NORM, AnomalyConfig
from companion.core.anomaly.kernels import esn_predict_run
from companion.core.model import NY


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


def as_series(Y) -> list[np.ndarray]:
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
        for y in as_series(Y):
            if not np.all(np.isfinite(y)):
                raise ValueError("training measurements contain NaN or inf")
            self._run(normalise(y), adapt=True, washout=self.cfg.washout_samples)
            self.n_trained += max(0, y.shape[0] - 1 - self.cfg.washout_samples)
        return self

    def predict_series(self, Y: np.ndarray, adapt: bool = False) -> np.ndarray:
        """One-step predictions (T, 9), physical units, open loop from a reset (row 0 NaN).

        With ``adapt`` the readout keeps learning during the run (it is modified in place)."""
        (y,) = as_series([Y])
        return self._run(normalise(y), adapt=adapt, washout=0) * NORM

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The trained state (reservoirs, readouts, RLS P, training count) as named arrays."""
        return {"Win": self.Win, "Wres": self.Wres, "Wout": self.Wout, "P": self.P,
                "n_trained": np.array(self.n_trained)}

    def set_arrays(self, get) -> None:
        """Take the trained state from ``get(key, shape, required=True)`` (which checks and returns
        an array, or None for a missing optional one); the inverse of :meth:`to_arrays`."""
        G, nx, nf = len(GROUPS), self.cfg.n_reservoir, self.cfg.n_features
        self.Win = get("Win", (G, nx, 3))
        self.Wres = get("Wres", (G, nx, nx))
        self.Wout = get("Wout", (G, 3, nf))
        self.P = get("P", (G, nf, nf))
        n = get("n_trained", (), required=False)
        self.n_trained = 0 if n is None else int(n)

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

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {}  # nothing trained

    def set_arrays(self, get) -> None:
        pass

    def fit(self, Y) -> "MovingAveragePredictor":
        as_series(Y)
        return self

    def predict_series(self, Y: np.ndarray, adapt: bool = False) -> np.ndarray:
        (y,) = as_series([Y])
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
