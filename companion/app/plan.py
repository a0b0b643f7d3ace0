"""The whole flight as one reference for the NMPC: takeoff, settle, the scenario, landing.

Flight time t = 0 is the moment the companion starts flying (armed on the ground at ``p0``):

    [0, t_settle)          takeoff: a cosine blend from p0 to the mission's start point
    [t_settle, t_mission)  hold the mission's start point (the estimator and the NMPC settle)
    [t_mission, t_land)    the scenario reference, its own time tau = t - t_mission
    [t_land, t_end)        straight down from the mission's last point at the landing speed, to
                           ``land_below_m`` under the ground, the height of ``p0`` (the vehicle
                           settles on its legs; an autopilot's local frame need not have its
                           origin on the ground: PX4 SITL's was 1.8 m above it after one boot)
    [t_end, ...)           held there

Vectorised over t like every :class:`~companion.core.trajectories.Trajectory`.
"""
from __future__ import annotations

import math

import numpy as np

from companion.core.trajectories import Trajectory

PHASES = ("takeoff", "settle", "mission", "land", "landed")


class FlightPlan(Trajectory):
    def __init__(self, mission: Trajectory, duration_s: float, p0, yaw0: float = 0.0, *,
                 takeoff_speed_mps: float = 0.5, takeoff_min_s: float = 2.0, settle_s: float = 2.0,
                 land_speed_mps: float = 0.5, land_below_m: float = 0.15):
        self.mission = mission
        self.duration = float(duration_s)
        self.p0 = np.asarray(p0, float)
        self.start = np.asarray(mission.sample(0.0), float)  # [psi, x, y, z]
        self.end = np.asarray(mission.sample(self.duration), float)
        self.yaw0 = float(yaw0)
        dist = float(np.linalg.norm(self.start[1:] - self.p0))
        self.t_takeoff = max(takeoff_min_s, dist / takeoff_speed_mps)
        self.t_mission = self.t_takeoff + settle_s
        self.t_land = self.t_mission + self.duration
        self.z_final = float(self.p0[2]) - abs(land_below_m)
        self.land_speed = land_speed_mps
        self.t_end = self.t_land + max(0.0, self.end[3] - self.z_final) / land_speed_mps

        self._offsets: dict[tuple[float, int], np.ndarray] = {}
        self._held: dict[tuple[str, int], np.ndarray] = {}  # n rows of a point held, by phase

    def horizon(self, t0: float, dt: float, n: int, preview: bool) -> np.ndarray:
        """As :meth:`Trajectory.horizon`, with the horizon's time offsets made once, and a horizon
        inside one phase that holds a point (the settle, a hover mission) copied from one made
        once (the same numbers)."""
        if not preview:
            return super().horizon(t0, dt, n, preview)
        offs = self._offsets.get((dt, n))
        if offs is None:
            offs = self._offsets[(dt, n)] = dt * np.arange(1, n + 1)
        lo, hi = t0 + offs[0], t0 + offs[-1]  # the horizon's first and last times (as in t0 + offs)
        if self.t_takeoff <= lo and hi < self.t_mission:
            return self._held_rows("settle", n)
        if self.t_mission <= lo and hi < self.t_land:
            if self.mission.constant:
                return self._held_rows("mission", n)
            return np.asarray(self.mission.sample((t0 + offs) - self.t_mission), float)
        return self.sample(t0 + offs)

    def _held_rows(self, phase: str, n: int) -> np.ndarray:
        """n rows of the point ``phase`` holds (the settle: the mission's start; a constant mission:
        its point), made once, copied."""
        rows = self._held.get((phase, n))
        if rows is None:
            rows = self._held[(phase, n)] = np.empty((n, 4))
            rows[:] = self.start if phase == "settle" else self.mission.sample(0.0)
        return rows.copy()

    def sample(self, t) -> np.ndarray:
        t = np.asarray(t, float)
        scalar = t.ndim == 0
        t = np.atleast_1d(t)
        # the control loop samples one phase at a time (a horizon, a log row): compute only that
        # phase, with the same element-wise operations as the general case below
        if t.size:
            lo, hi = (t[0], t[0]) if t.size == 1 else (t.min(), t.max())
            if self.t_mission <= lo and hi < self.t_land:
                out = np.asarray(self.mission.sample(t - self.t_mission), float)
                return out[0] if scalar else out
            if self.t_takeoff <= lo and hi < self.t_mission:
                out = np.empty(t.shape + (4,))
                out[:] = self.start
                return out[0] if scalar else out
        out = np.empty(t.shape + (4,))
        # takeoff
        s = np.clip(t / self.t_takeoff, 0.0, 1.0)
        b = 0.5 * (1.0 - np.cos(math.pi * s))
        start = np.concatenate([[self.yaw0], self.p0])
        out[:] = start + b[:, None] * (self.start - start)
        m = t >= self.t_takeoff
        out[m] = self.start
        m = (t >= self.t_mission) & (t < self.t_land)
        if m.any():
            out[m] = self.mission.sample(t[m] - self.t_mission)
        m = t >= self.t_land
        if m.any():
            z = np.maximum(self.end[3] - self.land_speed * (t[m] - self.t_land), self.z_final)
            out[m] = self.end
            out[m, 3] = z
        return out[0] if scalar else out

    def phase(self, t: float) -> str:
        if t < self.t_takeoff:
            return "takeoff"
        if t < self.t_mission:
            return "settle"
        if t < self.t_land:
            return "mission"
        if t < self.t_end:
            return "land"
        return "landed"


__all__ = ["FlightPlan", "PHASES"]
