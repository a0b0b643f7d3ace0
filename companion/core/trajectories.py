"""References gamma_ref(t) = [psi, x, y, z] (paper eq. 12-13), vectorised over time."""
from __future__ import annotations

from abc import ABC, abstractmethod
from functools import lru_cache

import numpy as np

from companion.base.config import HoverRef, LemniscateRef, WaypointsRef


class Trajectory(ABC):
    """``sample(t)`` takes a scalar or an array of times and returns (..., 4) [psi, x, y, z]."""

    #: the same reference at every time (a hover): a horizon of it is one row repeated
    constant = False

    @abstractmethod
    def sample(self, t) -> np.ndarray:
        """The reference at time(s) t."""

    def __call__(self, t) -> np.ndarray:
        return self.sample(t)

    def horizon(self, t0: float, dt: float, n: int, preview: bool) -> np.ndarray:
        """n x 4 reference for predicted steps 1..n: sampled ahead, or held at t0 (paper eq. 7d)."""
        if preview:
            return self.sample(t0 + _steps(dt, n))
        return np.broadcast_to(self.sample(t0), (n, 4))


@lru_cache(maxsize=8)
def _steps(dt: float, n: int) -> np.ndarray:
    """dt * [1 .. n], made once per horizon (read-only)."""
    a = dt * np.arange(1, n + 1)
    a.setflags(write=False)
    return a


class Lemniscate(Trajectory):
    def __init__(self, cfg: LemniscateRef):
        self.c = cfg

    def sample(self, t):
        c = self.c
        t = np.asarray(t, float)
        wt = c.omega_radps * t
        s = np.sin(wt)
        out = np.empty(t.shape + (4,))  # filled column by column: the same products as the formulas
        out[..., 0] = c.yaw_rad
        x = out[..., 1]
        np.multiply(c.amplitude_m, s, out=x)
        np.multiply(x, np.cos(wt), out=out[..., 2])   # A sin(wt) cos(wt)
        np.multiply(c.climb_mps, t, out=out[..., 3])
        out[..., 3] += c.z0_m                          # z0 + climb t
        return out


class Hover(Trajectory):
    constant = True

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


class HoldThenLand(Trajectory):
    """The reference after a rotor is lost: hold ``point`` [psi, x, y, z] from t0; from ``t_land``
    (None: not yet commanded, see :meth:`land`) straight down at ``speed`` to ``z_ground``; before
    t0 the reference it replaced."""

    def __init__(self, before: Trajectory, t0: float, point, speed: float = 0.5, z_ground: float = 0.0):
        if not speed > 0:
            raise ValueError(f"landing speed must be positive, got {speed!r}")
        self.before, self.t0 = before, float(t0)
        self.point = np.asarray(point, float).copy()
        self.speed, self.z_ground = float(speed), float(z_ground)
        self.t_land: float | None = None

    def land(self, t: float) -> None:
        """Command the landing at time t (once; a later call keeps the first)."""
        if self.t_land is None:
            self.t_land = max(float(t), self.t0)

    @property
    def t_touchdown(self) -> float | None:
        """When the reference reaches the ground (None until the landing is commanded)."""
        if self.t_land is None:
            return None
        return self.t_land + max(0.0, self.point[3] - self.z_ground) / self.speed

    def phase(self, t: float) -> str:
        """``rotor_loss`` while holding, ``land`` while the reference descends, ``landed`` after."""
        if self.t_land is None or t < self.t_land:
            return "rotor_loss"
        return "land" if t < self.t_touchdown else "landed"

    def sample(self, t):
        t = np.asarray(t, float)
        out = np.broadcast_to(self.point, t.shape + (4,)).copy()
        if self.t_land is not None:
            out[..., 3] = np.maximum(self.point[3] - self.speed * np.maximum(t - self.t_land, 0.0), self.z_ground)
        early = t < self.t0
        if np.any(early):
            out[early] = self.before.sample(t[early])
        return out


def make_trajectory(cfg) -> Trajectory:
    kinds = {"lemniscate": Lemniscate, "hover": Hover, "waypoints": Waypoints}
    return kinds[cfg.type](cfg)
