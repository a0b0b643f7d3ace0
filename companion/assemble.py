"""Builds the pipeline's parts from the configs: the one place where the live app and the
in-process experiments choose an estimator and an anomaly detector, so both fly the same ones.

- :func:`estimator_config`: ``configs/estimator.yaml`` for a kind, made offset-free on a
  rotor-level plant (:func:`offset_free`);
- :func:`estimator_for`: that config and the estimator it builds;
- :func:`detector_for`: the screening detector (``none``, or the shipped trained ``esn`` / ``lpf``,
  read by :mod:`companion.detector_files`).
"""
from __future__ import annotations

from companion.base.config import load
from companion.core.estimation import EstimatorConfig, make_estimator
from companion.core.model import Model


def offset_free(plant: str | None, dt: float) -> dict:
    """Estimator overrides for a vehicle that is not its own model (a rotor-level preset): an
    external acceleration estimated with the faults (``configs/estimator.yaml``'s ``disturbance``,
    its random walk included) and fed to the NMPC's prediction, the
    measurement delay and motor time constant the controller knows of the vehicle, the measured
    vertical velocity fused (``fuse_vz``: these plants measure it, as PX4 does), the long memory
    with covariance resetting of ``configs/estimator.yaml``'s ``offset_free`` block, and the onset
    isolator for stopped rotors only (partial faults of a few percent are not told apart from the
    turbulence and model error there: with its paper settings it isolated healthy motors 8 times in
    5 s of realistic hover; docs/rotor_loss.md). None on ``paper`` (or no plant): the paper's
    figures fly the estimator as configured."""
    from sim_bridge.plants import PAPER, known_latency

    if plant is None or plant == PAPER:
        return {}
    delay_s, tau_s = known_latency(plant)
    base = load("estimator")
    return {"disturbance": {**base.disturbance.model_dump(), "enabled": True},
            "measurement_delay_steps": int(round(delay_s / dt)), "motor_time_constant_s": tau_s,
            "isolation": base.isolation.stopped_only().model_dump(), "fuse_vz": True,
            **base.offset_free.model_dump()}


def estimator_config(kind: str, dt: float, plant: str | None = None, **overrides) -> EstimatorConfig:
    """``configs/estimator.yaml`` for ``kind`` (truth | ekf | aekf), offset-free on a rotor-level
    ``plant``; keyword overrides (top-level keys) on top."""
    return load("estimator", kind=kind, **(offset_free(plant, dt) | overrides))


def estimator_for(kind: str, model: Model, plant: str | None = None):
    """(estimator, or None for truth runs; its config) for ``kind`` on ``plant``."""
    cfg = estimator_config(kind, model.dt, plant)
    return make_estimator(model, cfg), cfg


def detector_for(kind: str):
    """The pipeline's anomaly detector for ``kind`` (none | esn | lpf). esn / lpf start from the
    shipped trained file ``configs/detectors/<kind>_default.npz`` (``companion experiment
    train-detector`` regenerates it) with the settings of configs/anomaly.yaml."""
    if kind == "none":
        from companion.core.pipeline import PassThrough

        return PassThrough()
    from companion.detector_files import default_detector_path, open_detector

    return open_detector(kind, path=default_detector_path(kind))
