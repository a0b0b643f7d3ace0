"""Trained anomaly detectors on disk: the ``.npz`` file format (a format version around the arrays
of :meth:`companion.core.anomaly.Detector.to_arrays`) and the shipped detectors
``configs/detectors/<kind>_default.npz`` (``companion experiment train-detector`` writes them).

- :func:`save_detector` / :func:`load_detector`: one file;
- :func:`default_detector_path`: where the shipped detector of a kind is (found among the
  installed configs, so also from a wheel);
- :func:`open_detector`: a detector of a kind from a file, from training data, or the shipped one.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from companion.base.config import CONFIG_DIR, load
from companion.core.anomaly import AnomalyConfig, AnomalyFileError, Detector, make_detector, with_method

#: Version of the file layout; a file of another version is refused with a clear error.
FORMAT_VERSION = 1
#: Where the shipped trained detectors live.
DETECTOR_DIR = CONFIG_DIR / "detectors"

_log = logging.getLogger(__name__)


def default_detector_path(kind: str = "esn") -> Path:
    """The shipped trained detector of ``kind``: ``configs/detectors/<kind>_default.npz``."""
    return DETECTOR_DIR / f"{kind}_default.npz"


def save_detector(det: Detector, path: str | Path) -> Path:
    """Write the trained detector (config, weights, RLS P, spread) to an .npz file."""
    path = Path(path)
    with open(path, "wb") as fh:
        np.savez_compressed(fh, format_version=np.array(FORMAT_VERSION), **det.to_arrays())
    return path


def load_detector(path: str | Path, cfg: AnomalyConfig | None = None) -> Detector:
    """Load a saved detector. ``cfg``, if given, must agree with the file on the network settings;
    its detection-rule, RLS and adaptation settings replace the saved ones
    (:meth:`Detector.from_arrays`). Raises :class:`AnomalyFileError` naming the file and what is
    wrong."""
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
        arrays = {k: z[k] for k in z.files if k != "format_version"}
    return Detector.from_arrays(arrays, cfg, source=str(path))


def open_detector(kind: str = "esn", cfg: AnomalyConfig | None = None, path: str | Path | None | bool = None,
                  train=None, r_nominal: np.ndarray | None = None) -> Detector:
    """A detector of ``kind`` (esn | lpf | none) with ``cfg`` (default: configs/anomaly.yaml).

    ``path``: load a trained detector saved by :func:`save_detector` (the file must match the
    network settings). ``train``: (T, 9) flight(s) to train on instead. With neither, the shipped
    trained detector :func:`default_detector_path` is loaded if it exists and matches ``cfg``'s
    network settings (else a warning is logged and the detector starts untrained).
    ``path=False`` asks for an untrained detector: an ESN then learns online from the first
    samples (nothing but NaN/inf is flagged during the warm-up, RLS runs after the washout)."""
    if kind not in ("esn", "lpf", "none"):
        raise ValueError(f"anomaly detector kind must be esn, lpf or none, got {kind!r}")
    if path is True:
        raise ValueError("path must be a file, None (the shipped default) or False (untrained)")
    cfg = with_method(cfg or load("anomaly"), kind)
    if path is None and train is None and kind != "none":
        default = default_detector_path(kind)
        if default.exists():
            try:
                return _with_r(load_detector(default, cfg), r_nominal)
            except AnomalyFileError as err:
                _log.warning("shipped detector not used, starting untrained: %s", err)
        else:
            _log.warning("no trained %s detector at %s (companion experiment train-detector); "
                         "starting untrained", kind, default)
    if path is not None and path is not False:
        return _with_r(load_detector(path, cfg), r_nominal)
    return make_detector(kind, cfg, train=train, r_nominal=r_nominal)


def _with_r(det: Detector, r_nominal) -> Detector:
    if r_nominal is not None:
        det.r_nominal = det._check_r(r_nominal)
    return det


__all__ = ["FORMAT_VERSION", "DETECTOR_DIR", "default_detector_path", "save_detector", "load_detector",
           "open_detector"]
