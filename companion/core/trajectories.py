"""References gamma_ref(t) = [psi, x, y, z] (paper eq. 12-13), vectorised over time."""
from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from companion.config import HoverRef, LemniscateRef, WaypointsRef


class Trajectory(ABC):
    """``sample(t)`` takes a scalar or an array of times and returns (..., 4) [psi, x, y, z]."""

    @abstractmethod
    def sample(self, t) -> np.ndarray:
        """The reference at time(s) t."""

    def __call__(self, t) -> np.ndarray:
        return self.sample(t)

    def horizon(self, t0: float, dt: float, n: int, preview: bool) -> np.ndarray:
        """n x 4 reference for predicted steps 1..n: sampled ahead, or held at t0 (paper eq. 7d)."""
        if preview:
            return self.sample(t0 + dt * np.arange(1, n + 1))
        return np.broadcast_to(self.sample(t0), (n, 4))


class Lemniscate(Trajectory):
    def __init__(self, cfg: LemniscateRef):
        self.c = cfg

    def sample(self, t):
        c = self.c
        t = np.asarray(t, float)
        s = np.sin(c.omega_radps * t)
        co = np.cos(c.omega_radps * t)
        out = np.stack([np.full_like(t, c.yaw_rad), c.amplitude_m * s, c.amplitude_m * s * co,
                        c.z0_m + c.climb_mps * t], axis=-1)
        return out


class Hover(Trajectory):
    def __init__(self, cfg: HoverRef):
        self.p = np.array([cfg.yaw_rad, *cfg.position_m])

    def sample(self, t):
        t = np.asarray(t, float)
        return np.broadcast_to(self.p, t.shape + (4,)).copy()


class Waypoints(Trajectory):
    """Linear interpolation between timed waypoints; before the first and after the last, held."""

    def __init__(self, cfg: WaypointsRef):
        self.t = np.array([w.t_s for w in cfg.waypoints])
        self.p = np.array([[w.yaw_rad, *w.position_m] for w in cfg.waypoints])

    def sample(self, t):
        t = np.asarray(t, float)
        return np.stack([np.interp(t, self.t, self.p[:, k]) for k in range(4)], axis=-1)


def make_trajectory(cfg) -> Trajectory:
    kinds = {"lemniscate": Lemniscate, "hover": Hover, "waypoints": Waypoints}
    return kinds[cfg.type](cfg)
