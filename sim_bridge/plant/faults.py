"""Fault schedules and sensor faults, shared by both plants (``sim_bridge.physics`` and the
rotor-level plant behind ``sim_bridge.plant.adapter``).

Nothing here imports ``companion.core``: the rotor-level plant stays independent of what the
controller believes. The measurement layout is the paper's 9 outputs (eq. 3), from
:mod:`companion.base.layout`.
"""
from __future__ import annotations

import numpy as np

from companion.base.layout import MEAS_NAMES, NY


class FaultSchedule:
    """Piecewise-constant actuator faults: theta(t) of the last step with t_s <= t, else zero;
    ``extra`` holds faults injected at run time (MAV_CMD_INJECT_FAILURE; the larger of the two
    applies)."""

    def __init__(self, steps, n_motors: int):
        steps = list(steps or [])
        self.n = n_motors
        self.times = np.array([s.t_s for s in steps], dtype=float)
        self.values = np.zeros((len(steps), n_motors))
        for k, s in enumerate(steps):
            if len(s.theta) != n_motors:
                raise ValueError(f"actuator_faults[{k}].theta has {len(s.theta)} entries, the vehicle "
                                 f"has {n_motors} motors")
            self.values[k] = s.theta
        self.extra = np.zeros(n_motors)

    @classmethod
    def constant(cls, theta, n_motors: int, t0: float = 0.0) -> "FaultSchedule":
        fs = cls(None, n_motors)
        fs.times = np.array([float(t0)])
        fs.values = np.broadcast_to(np.asarray(theta, float), (n_motors,)).reshape(1, n_motors).copy()
        return fs

    def __call__(self, t: float) -> np.ndarray:
        k = int(np.searchsorted(self.times, t + 1e-12, side="right")) - 1
        base = self.values[k] if k >= 0 else np.zeros(self.n)
        return np.maximum(base, self.extra)

    def change_times(self) -> list[float]:
        return [float(t) for t in self.times]


class SensorFaults:
    """Scenario sensor faults on the 9 measurements (``spike``, ``bias``, ``noise``, ``freeze``,
    ``dropout``); also says which samples it corrupted (the ground truth for detection scores)."""

    def __init__(self, faults, seed: int = 0):
        self.faults = list(faults or [])
        self.idx = [MEAS_NAMES.index(f.channel) for f in self.faults]
        self.rng = np.random.default_rng(seed + 7919)
        self.frozen: dict[int, float] = {}

    def apply(self, y: np.ndarray, t: float, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Return (corrupted y, bool mask of corrupted channels) for sample k at time t."""
        y = y.copy()
        mask = np.zeros(NY, dtype=bool)
        for j, (f, i) in enumerate(zip(self.faults, self.idx)):
            if not (f.t_start_s <= t < f.t_end_s):
                continue
            hit = True
            if f.kind == "spike":
                hit = k % f.period_samples == 0
                if hit:
                    y[i] += f.beta * f.sigma
            elif f.kind == "bias":
                y[i] += f.value
            elif f.kind == "noise":
                y[i] += f.value * self.rng.standard_normal()
            elif f.kind == "freeze":
                y[i] = self.frozen.setdefault(j, y[i])
            elif f.kind == "dropout":
                y[i] = np.nan
            mask[i] = mask[i] or hit
        return y, mask
