"""Algorithm 1 of the paper as one object: measurement in, thrusts out.

    1. screen the measurement Y_k for anomalies (detector: inflates R of flagged channels)
    2. state and fault estimate X_k, theta_k (EKF / AEKF; or the truth, when a run asks for it)
    3. solve the NMPC from X_k with theta_k held along the horizon
    4. apply the first move

The pipeline is pure: no clock, no I/O. The in-process experiments and the MAVLink companion
both drive this same object. It never returns a non-finite or out-of-range command: a failed or
invalid step yields the NMPC fallback (hover trim corrected by the fault estimate) and says so.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from companion.core.model import Model, NY
from companion.core.nmpc import NMPC, NMPCResult, SolveStatus
from companion.core.trajectories import Trajectory


class Estimator(Protocol):
    """What the pipeline needs of a state/fault estimator."""

    def reset(self, x0: np.ndarray) -> None: ...

    def step(self, y: np.ndarray, u_applied: np.ndarray, r_diag: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray]: ...


class Detector(Protocol):
    """What the pipeline needs of an anomaly detector: per-channel flags and R diagonal."""

    def screen(self, y: np.ndarray, r_diag: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


class Excitation:
    """Zero-mean multi-sine added to the NMPC's thrusts (see :class:`ExcitationConfig`)."""

    def __init__(self, cfg, n_motors: int, dt: float):
        self.cfg = cfg
        f = np.resize(np.asarray(cfg.frequencies_hz, float), n_motors)
        self.w = 2 * np.pi * f
        self.phase = 1.1 * np.arange(n_motors)
        self.window = max(1, int(round(cfg.trigger_window_s / dt)))
        self.hist: list[np.ndarray] = []
        self.burst_until = -np.inf

    def __call__(self, t: float, theta_hat: np.ndarray) -> np.ndarray:
        c = self.cfg
        if c.mode == "off":
            return np.zeros_like(self.w)
        amp = c.amplitude_n
        if c.mode == "on_change":
            self.hist.append(np.array(theta_hat, float))
            if len(self.hist) > self.window:
                self.hist.pop(0)
            if np.max(np.abs(self.hist[-1] - self.hist[0])) > c.trigger_theta:
                self.burst_until = t + c.burst_s
            if t < self.burst_until:
                amp = max(amp, c.burst_amplitude_n)
        return amp * np.sin(self.w * t + self.phase)

    @property
    def bursting(self) -> bool:
        return np.isfinite(self.burst_until)


class PassThrough:
    """No anomaly screening: every channel passes with its nominal variance (NaN still flagged)."""

    def screen(self, y, r_diag):
        flags = ~np.isfinite(y)
        return flags, r_diag


@dataclass
class StepOutput:
    u: np.ndarray
    x_hat: np.ndarray
    theta_hat: np.ndarray
    flags: np.ndarray
    result: NMPCResult


@dataclass
class FTCPipeline:
    model: Model
    nmpc: NMPC
    trajectory: Trajectory
    estimator: Estimator | None = None  # None: the caller passes the true state (``truth`` runs)
    detector: Detector = field(default_factory=PassThrough)
    r_nominal: np.ndarray | None = None

    def __post_init__(self):
        n = self.model.n_motors
        self.u_prev = self.model.hover_thrust()
        self.theta_hat = np.zeros(n)
        self.x_hat = np.zeros(12)
        if self.r_nominal is None:
            self.r_nominal = np.full(NY, 1e-4)
        self.n_fallback = 0
        self.n_anomalies = 0
        self.excite = Excitation(self.nmpc.cfg.excitation, n, self.model.dt)
        self.u_applied = self.u_prev.copy()
        self._warm_up()

    def _warm_up(self) -> None:
        """Run the detector and estimator kernels once on copies (JIT compile or cache load), so
        the first control period of a live flight does not stall; the originals are untouched."""
        x = np.zeros(12)
        x[10] = 1.0
        y = x[[0, 1, 2, 3, 4, 5, 6, 8, 10]]
        copy.deepcopy(self.detector).screen(y, self.r_nominal)
        if self.estimator is not None:
            est = copy.deepcopy(self.estimator)
            est.reset(x)
            est.step(y, self.u_prev, self.r_nominal)

    def reset(self, x0: np.ndarray, u0: np.ndarray | None = None) -> None:
        self.x_hat = np.asarray(x0, float).copy()
        self.u_prev = self.model.hover_thrust() if u0 is None else np.asarray(u0, float).copy()
        self.u_applied = self.u_prev.copy()
        self.theta_hat = np.zeros(self.model.n_motors)
        self.nmpc.reset(self.u_prev)
        if self.estimator is not None:
            self.estimator.reset(self.x_hat)

    def step(self, t: float, y: np.ndarray | None = None, x_true: np.ndarray | None = None,
             theta_true: np.ndarray | None = None, budget_ms: float | None = None) -> StepOutput:
        """One control period at time t. ``y`` is the 9-channel measurement (NaN = missing)."""
        flags = np.zeros(NY, dtype=bool)
        if self.estimator is None:
            if x_true is None:
                raise ValueError("a pipeline without an estimator needs x_true (truth run)")
            self.x_hat = np.asarray(x_true, float)
            self.theta_hat = np.zeros(self.model.n_motors) if theta_true is None else np.asarray(theta_true, float)
        else:
            y = np.asarray(y, float)
            flags, r_diag = self.detector.screen(y, self.r_nominal)
            self.n_anomalies += int(flags.any())
            x, th = self.estimator.step(y, self.u_applied, r_diag)
            self.x_hat, self.theta_hat = x, np.clip(th, 0.0, 1.0)
        c = self.nmpc.cfg
        ref = self.trajectory.horizon(t, self.model.dt, c.horizon_np, c.reference_preview)
        res = self.nmpc.solve(self.x_hat, self.u_prev, self.theta_hat, ref, budget_ms)
        if not res.usable:
            self.n_fallback += 1
        u = np.clip(np.nan_to_num(res.u, nan=0.0), self.model.u_min, self.model.u_max)
        if res.usable:
            u = np.clip(u + self.excite(t, self.theta_hat), self.model.u_min, self.model.u_max)
        # What the motors get is what the estimator is told, and the reference of the NMPC's
        # input-rate terms (measured: taking the NMPC's own move as that reference instead halves
        # the excitation that reaches the estimator: settled errors 0.015 against 0.005).
        self.u_applied = u
        self.u_prev = u
        return StepOutput(u=u, x_hat=self.x_hat, theta_hat=self.theta_hat, flags=flags, result=res)


__all__ = ["FTCPipeline", "PassThrough", "StepOutput", "Estimator", "Detector", "SolveStatus"]
