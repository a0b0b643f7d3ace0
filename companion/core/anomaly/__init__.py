"""Sensor-anomaly detection: Echo State Network predictor, moving-average baseline, peak rule.

Paper section II-D and Table I (Diget, Hasan, Manoonpong). Pure core: arrays in, arrays out; a
trained detector goes in and out as named arrays (:meth:`Detector.to_arrays` /
:meth:`Detector.from_arrays`), its file format and the shipped files are
:mod:`companion.detector_files`.

Rooms
    ``config.py`` the settings (:class:`AnomalyConfig`), channel groups, normalisation;
    ``kernels.py`` the numba kernels and their named parameter slots (:func:`pack_params`);
    ``predictors.py`` the ESN and moving-average predictors; ``detector.py`` the
    :class:`Detector` (peak rule, R inflation) and :func:`make_detector`; ``metrics.py`` MCC,
    NRMSE, confusion counts.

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

from companion.base.config import ConfigError
from companion.core.anomaly.config import GROUPS, NORM, TRAINED_KEYS, AnomalyConfig, validate_cfg
from companion.core.anomaly.detector import AnomalyFileError, Detector, make_detector, with_method
from companion.core.anomaly.kernels import esn_detect_step, pack_params
from companion.core.anomaly.metrics import confusion, mcc, nrmse
from companion.core.anomaly.predictors import (EsnPredictor, MovingAveragePredictor, make_predictor, make_reservoirs,
                                               normalise, spectral_radius)
from companion.core.model import NY

__all__ = ["AnomalyConfig", "AnomalyFileError", "Detector", "EsnPredictor", "MovingAveragePredictor",
           "GROUPS", "NORM", "NY", "TRAINED_KEYS", "make_detector", "make_predictor", "make_reservoirs",
           "spectral_radius", "normalise", "confusion", "mcc", "nrmse", "esn_detect_step", "pack_params",
           "validate_cfg", "with_method", "ConfigError"]
