"""The anomaly detector: one 9-channel measurement screened per step against the predictor's
next-sample prediction (the peak rule of :mod:`companion.core.anomaly`), flagged channels' R
entries inflated. Pure: the trained state goes in and out as arrays (:meth:`Detector.to_arrays`,
:meth:`Detector.from_arrays`); the file around them is :mod:`companion.detector_files`."""
from __future__ import annotations

import json
from typing import Mapping

import numpy as np

from companion.core.anomaly.config import NORM, TRAINED_KEYS, AnomalyConfig, validate_cfg
from companion.core.anomaly.kernels import (esn_advance_step, esn_detect_run, esn_screen, ma_detect_run,
                                            ma_detect_step, pack_params)
from companion.core.anomaly.predictors import EsnPredictor, as_series, make_predictor
from companion.core.model import NY


class AnomalyFileError(ValueError):
    """A stored detector (a file, or its arrays) is missing, of another format version, of the
    wrong shape or of other network settings than asked for."""


class Detector:
    """Screens one 9-channel measurement per step; see the module docstring for the rule.

    >>> det = Detector(cfg).train(flights)          # or Detector.from_arrays(saved)
    >>> flags, r = det.step(y9, r_nominal_diag)     # r: R diagonal with flagged entries 1e4
    >>> det.y_filled                                # y9 with flagged entries -> prediction
    """

    def __init__(self, cfg: AnomalyConfig | None = None, r_nominal: np.ndarray | None = None):
        self.cfg = cfg = cfg or AnomalyConfig()
        self._predictor = make_predictor(cfg)
        self.r_nominal = np.ones(NY) if r_nominal is None else self._check_r(r_nominal)
        self.spread0 = np.zeros(NY)  # initial spread (normalised), from training residuals
        self._prm, self._iprm = pack_params(cfg)
        self._flags = np.zeros(NY, dtype=bool)
        self._m = np.zeros(NY)
        self._delta = np.zeros(NY)
        self._r = np.empty(NY)
        self._rls_ok = np.zeros(len(getattr(self._predictor, "gidx", ())), dtype=bool)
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
        flights = as_series(Y)
        if self._predictor is None:
            return self
        self._pending = False  # what the last screened sample would have taught is retrained anyway
        self._predictor.fit(flights)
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
        if isinstance(self._predictor, EsnPredictor):
            P = self._predictor
            saved = (P.Wout.copy(), P.P.copy())
            out = P.predict_series(y, adapt=False)
            P.Wout[:], P.P[:] = saved
            return out
        return self._predictor.predict_series(y)

    # ---------------------------------------------------------------- online
    def reset(self) -> None:
        """Forget the online state (reservoir, window, spread, counters); keep the training."""
        cfg = self.cfg
        self.spread = self.spread0.copy()
        self.consec = np.zeros(NY, dtype=np.int64)
        self.counters = np.zeros(2, dtype=np.int64)
        self._pred = np.zeros(NY)
        self._buf = np.zeros((cfg.lpf_window, NY))
        self._last = np.zeros(NY)
        self.y_filled = np.zeros(NY)
        self._pending = False  # the ESN's advance on the last screened sample is still to run

    @property
    def predictor(self):
        """The trained predictor (its readout and reservoir as the last sample left them)."""
        self.advance()
        return self._predictor

    @property
    def pred(self) -> np.ndarray:
        """The prediction of the next sample (normalised units), the advance on the last one done."""
        self.advance()
        return self._pred

    def advance(self) -> None:
        """The part of the last :meth:`step` that needs nothing of the next measurement: the ESN's
        readouts learn from the accepted sample, the reservoirs take it in, the next sample is
        predicted. :meth:`step` runs it first if it is still due, so calling it is never needed for
        the results; a live loop calls it between steps, taking it out of the time from
        telemetry to setpoint (the preparation phase, :meth:`FTCPipeline.prepare
        <companion.core.pipeline.FTCPipeline.prepare>`)."""
        if self._pending:
            p = self._predictor
            esn_advance_step(self._m, self._rls_ok, p.gidx, p.Win, p.Wres, self.cfg.reservoir_bias,
                             self.cfg.leak_rate, p.A, p.F, p.Wout, p.P, self._pred, self._prm, self._iprm)
            self._pending = False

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
        if self._pending:
            self.advance()
        fl, m = self._flags, self._m
        self.prediction = self._pred * NORM
        p = self._predictor
        if p is None:
            fin = np.isfinite(y)
            np.logical_not(fin, out=fl)
            self._last = np.where(fin, y, self._last)
            m[:] = self._last / NORM
            self.counters[0] += 1
        elif p.kind == "esn":
            self._pending = esn_screen(y, NORM, p.gidx, p.Win, p.Wres, self.cfg.reservoir_bias, p.A, p.F, p.Wout,
                                       self._pred, self.spread, self.consec, self.counters, self._prm, self._iprm,
                                       fl, m, self._delta, self._rls_ok)
        else:
            ma_detect_step(y, NORM, self._buf, self._pred, self.spread, self.consec, self.counters,
                           self._prm, self._iprm, fl, m, self._delta)
        np.multiply(m, NORM, out=self.y_filled)
        r = self._r
        r[:] = self.r_nominal if r_diag is None else r_diag
        r[fl] = self.cfg.flagged_variance
        return fl, r

    def screen(self, y9, r_diag: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`step` returning fresh arrays (the pipeline's :class:`~companion.core.pipeline.Screen`)."""
        flags, r = self.step(y9, r_diag)
        return flags.copy(), r.copy()

    def run(self, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Screen a (T, 9) series from the current state. Returns (flags (T, 9), predictions
        (T, 9) the samples were compared with, physical units; NaN where none existed)."""
        (y,) = as_series([Y])
        self.advance()
        T = y.shape[0]
        flags = np.zeros((T, NY), dtype=bool)
        preds = np.empty((T, NY))
        p = self._predictor
        if p is None:
            flags[:] = ~np.isfinite(y)
            preds[:] = np.nan
            return flags, preds
        if p.kind == "esn":
            esn_detect_run(y, NORM, p.gidx, p.Win, p.Wres, self.cfg.reservoir_bias, self.cfg.leak_rate,
                           p.A, p.F, p.Wout, p.P, self._pred, self.spread, self.consec, self.counters,
                           self._prm, self._iprm, flags, preds)
        else:
            ma_detect_run(y, NORM, self._buf, self._pred, self.spread, self.consec, self.counters,
                          self._prm, self._iprm, flags, preds)
        return flags, preds

    # ---------------------------------------------------------------- stored form
    def to_arrays(self) -> dict[str, np.ndarray]:
        """The trained detector as named arrays: its config (JSON), initial spread, nominal R and
        the predictor's trained state. :meth:`from_arrays` is the inverse; the file format around
        them is :mod:`companion.detector_files`."""
        self.advance()  # the readouts as the last sample left them
        arrays = {"config_json": np.array(self.cfg.model_dump_json()), "spread0": self.spread0,
                  "r_nominal": self.r_nominal}
        if self._predictor is not None:
            arrays.update(self._predictor.to_arrays())
        return arrays

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], cfg: AnomalyConfig | None = None,
                    source: str = "<detector arrays>") -> "Detector":
        """The detector of :meth:`to_arrays`. ``cfg``, if given, must agree with the stored one on
        the network (:data:`~companion.core.anomaly.config.TRAINED_KEYS`); its detection-rule,
        RLS and adaptation settings replace the stored ones. Raises :class:`AnomalyFileError`
        starting with ``source`` (the file's name, for a file) and saying what is wrong."""
        if "config_json" not in arrays:
            raise AnomalyFileError(f"{source}: not an anomaly detector (no config_json)")
        try:
            saved = AnomalyConfig.model_validate(json.loads(str(arrays["config_json"])))
        except Exception as err:  # noqa: BLE001 - report any config decoding problem
            raise AnomalyFileError(f"{source}: stored config is invalid: {err}") from None
        if cfg is None:
            cfg = saved
        for key in TRAINED_KEYS:
            if getattr(cfg, key) != getattr(saved, key):
                raise AnomalyFileError(f"{source}: file has {key}={getattr(saved, key)!r}, "
                                       f"config asks for {getattr(cfg, key)!r}")

        def get(key, shape, required=True):
            if key not in arrays:
                if not required:
                    return None
                raise AnomalyFileError(f"{source}: missing array '{key}'")
            a = np.asarray(arrays[key], dtype=float)
            a = np.ascontiguousarray(a) if a.ndim else a  # (ascontiguousarray makes a scalar 1-d)
            if a.shape != tuple(shape):
                raise AnomalyFileError(f"{source}: array '{key}' has shape {a.shape}, expected {tuple(shape)}")
            if not np.all(np.isfinite(a)):
                raise AnomalyFileError(f"{source}: array '{key}' contains NaN or inf")
            return a

        det = cls(cfg)
        det.spread0 = get("spread0", (NY,))
        det.r_nominal = get("r_nominal", (NY,))
        if det.predictor is not None:
            det.predictor.set_arrays(get)
        det.reset()
        return det


def make_detector(kind: str = "esn", cfg: AnomalyConfig | None = None, train=None,
                  r_nominal: np.ndarray | None = None) -> Detector:
    """A detector of ``kind`` (esn | lpf | none) with ``cfg`` (default: :class:`AnomalyConfig`'s
    defaults), trained on the (T, 9) flight(s) ``train`` if given, else untrained (an ESN then
    learns online from the first samples: nothing but NaN/inf is flagged during the warm-up, RLS
    runs after the washout). A trained detector from a file: :mod:`companion.detector_files`."""
    if kind not in ("esn", "lpf", "none"):
        raise ValueError(f"anomaly detector kind must be esn, lpf or none, got {kind!r}")
    det = Detector(with_method(cfg or AnomalyConfig(), kind))
    if train is not None:
        det.train(train)
    if r_nominal is not None:
        det.r_nominal = det._check_r(r_nominal)
    return det


def with_method(cfg: AnomalyConfig, kind: str) -> AnomalyConfig:
    """``cfg`` with ``method`` set to ``kind``, validated."""
    return validate_cfg(cfg.model_dump() | {"method": kind})
