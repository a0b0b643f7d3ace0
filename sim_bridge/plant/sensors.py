"""The plant's sensor block: truth with a per-channel delay, constant bias and seeded white noise.

Channels (three axes each): ``attitude`` roll, pitch, yaw [rad] of FRD in NED; ``gyro`` body rates
[rad/s] FRD; ``accel`` specific force [m/s^2] FRD; ``position`` [m] and ``velocity`` [m/s] NED.
A channel delayed by d reports the truth recorded at the latest plant time <= t - d (so a delay is
a whole number of plant steps when the plant steps at a fixed dt; 0 reports the current truth).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from sim_bridge.plant.config import SensorsConfig

CHANNELS = ("attitude", "gyro", "accel", "position", "velocity")
# slices of a truth row [roll pitch yaw | p q r | fx fy fz | pN pE pD | vN vE vD]
SLICES = {name: slice(3 * k, 3 * k + 3) for k, name in enumerate(CHANNELS)}
ROW = 15


@njit(cache=True)
def _record(hist_t, hist, head, t, s, sf):
    """Store the truth row of plant state s (and specific force sf) at time t; new head index."""
    cap = hist_t.shape[0]
    h = (head + 1) % cap
    hist_t[h] = t
    q0, q1, q2, q3 = s[6], s[7], s[8], s[9]
    hist[h, 0] = math.atan2(2.0 * (q0 * q1 + q2 * q3), 1.0 - 2.0 * (q1 * q1 + q2 * q2))
    hist[h, 1] = math.asin(min(1.0, max(-1.0, 2.0 * (q0 * q2 - q3 * q1))))
    hist[h, 2] = math.atan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3))
    for j in range(3):
        hist[h, 3 + j] = s[10 + j]
        hist[h, 6 + j] = sf[j]
        hist[h, 9 + j] = s[j]
        hist[h, 12 + j] = s[3 + j]
    return h


@njit(cache=True)
def _read(hist_t, hist, head, count, t, delay, bias, std, noise, out):
    """Each channel from the newest row at or before t - its delay, plus bias and std * noise."""
    cap = hist_t.shape[0]
    for ch in range(5):
        target = t - delay[ch] + 1e-12
        idx = head
        for j in range(count):
            idx = (head - j) % cap
            if hist_t[idx] <= target:
                break
        for a in range(3):
            k = 3 * ch + a
            out[k] = hist[idx, k] + bias[k] + std[k] * noise[k]
    out[2] = (out[2] + math.pi) % (2.0 * math.pi) - math.pi


class SensorBlock:
    BLOCK = 1024

    def __init__(self, cfg: SensorsConfig, rng: np.random.Generator, capacity: int = 64):
        self.cfg = cfg
        chans = [getattr(cfg, c) for c in CHANNELS]
        self.std = np.concatenate([c.noise_std for c in chans]).astype(float)
        self.bias = np.concatenate([c.bias for c in chans]).astype(float)
        self.delay = np.array([c.delay_s for c in chans], float)
        self.max_delay = float(self.delay.max())
        self.noisy = bool(np.any(self.std > 0))
        self.rng = rng
        self._zeros = np.zeros(ROW)
        self._noise = np.zeros((0, ROW))
        self._k = 0
        self.hist_t = np.full(capacity, -np.inf)
        self.hist = np.zeros((capacity, ROW))
        self.head, self.count = -1, 0

    def clear(self) -> None:
        self.hist_t[:] = -np.inf
        self.head, self.count = -1, 0

    def record(self, t: float, s: np.ndarray, sf: np.ndarray) -> None:
        """Remember the truth of plant state s at time t (call after every plant step)."""
        cap = self.hist_t.shape[0]
        if self.count == cap and self.hist_t[(self.head + 1) % cap] > t - self.max_delay - 1e-9:
            self._grow()  # the oldest row is still needed for the longest delay
        self.head = _record(self.hist_t, self.hist, self.head, t, s, sf)
        self.count = min(self.count + 1, self.hist_t.shape[0])

    def _grow(self) -> None:
        cap = self.hist_t.shape[0]
        order = [(self.head + 1 + j) % cap for j in range(cap)]
        self.hist_t = np.concatenate([self.hist_t[order], np.full(cap, -np.inf)])
        self.hist = np.concatenate([self.hist[order], np.zeros((cap, ROW))])
        self.head = cap - 1

    def read(self, t: float) -> np.ndarray:
        """One measurement row (15 values, channel order of :data:`CHANNELS`) at time t."""
        if self.count == 0:
            raise RuntimeError("sensor block has no truth recorded yet")
        if self.noisy:
            if self._k >= len(self._noise):
                self._noise = self.rng.standard_normal((self.BLOCK, ROW))
                self._k = 0
            n = self._noise[self._k]
            self._k += 1
        else:
            n = self._zeros
        out = np.empty(ROW)
        _read(self.hist_t, self.hist, self.head, self.count, t, self.delay, self.bias, self.std, n, out)
        return out

    @staticmethod
    def as_dict(y: np.ndarray) -> dict[str, np.ndarray]:
        return {name: y[SLICES[name]].copy() for name in CHANNELS}
