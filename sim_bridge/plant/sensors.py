"""The plant's sensor block: truth with a per-channel delay, constant bias and seeded white noise.

Channels (three axes each): ``attitude`` roll, pitch, yaw [rad] of FRD in NED; ``gyro`` body rates
[rad/s] FRD; ``accel`` specific force [m/s^2] FRD; ``position`` [m] and ``velocity`` [m/s] NED.
A channel delayed by d reports the truth recorded at the latest plant time <= t - d (so a delay is
a whole number of plant steps when the plant steps at a fixed dt; 0 reports the current truth).
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

from sim_bridge.plant.config import SensorsConfig

CHANNELS = ("attitude", "gyro", "accel", "position", "velocity")
# slices of a truth row [roll pitch yaw | p q r | fx fy fz | pN pE pD | vN vE vD]
SLICES = {name: slice(3 * k, 3 * k + 3) for k, name in enumerate(CHANNELS)}
ROW = 15


class SensorBlock:
    def __init__(self, cfg: SensorsConfig, rng: np.random.Generator):
        self.cfg = cfg
        chans = [getattr(cfg, c) for c in CHANNELS]
        self.std = np.concatenate([c.noise_std for c in chans]).astype(float)
        self.bias = np.concatenate([c.bias for c in chans]).astype(float)
        self.delay = np.array([c.delay_s for c in chans], float)
        self.max_delay = float(self.delay.max())
        self.noisy = bool(np.any(self.std > 0))
        self.rng = rng
        self.hist: deque[tuple[float, np.ndarray]] = deque()

    def record(self, t: float, row: np.ndarray) -> None:
        """Remember the truth row at plant time t (call after every plant step)."""
        self.hist.append((t, row.copy()))
        # keep one sample at or before t - max_delay, drop the older ones
        while len(self.hist) > 2 and self.hist[1][0] <= t - self.max_delay + 1e-12:
            self.hist.popleft()

    def _at(self, t: float) -> np.ndarray:
        for ti, row in reversed(self.hist):
            if ti <= t + 1e-12:
                return row
        return self.hist[0][1]

    def read(self, t: float) -> np.ndarray:
        """One measurement row (15 values, channel order of :data:`CHANNELS`) at time t."""
        if not self.hist:
            raise RuntimeError("sensor block has no truth recorded yet")
        if self.max_delay == 0.0:
            y = self.hist[-1][1].copy()
        else:
            y = np.empty(ROW)
            for k, name in enumerate(CHANNELS):
                sl = SLICES[name]
                y[sl] = self._at(t - self.delay[k])[sl]
        y += self.bias
        if self.noisy:
            y += self.std * self.rng.standard_normal(ROW)
        y[2] = (y[2] + math.pi) % (2.0 * math.pi) - math.pi
        return y

    @staticmethod
    def as_dict(y: np.ndarray) -> dict[str, np.ndarray]:
        return {name: y[SLICES[name]].copy() for name in CHANNELS}
