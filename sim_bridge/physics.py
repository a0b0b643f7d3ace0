"""The ``paper`` plant: the controller's own equations (the paper's eq. 1), integrated finely.

Kept beside the rotor-level plant (``sim_bridge.plant``) because the paper's figures were flown on
it and the rotor plant's ``matched`` preset is not the same vehicle: a true rigid body, it differs
from eq. (1)'s Euler's equations applied to Euler-angle rates at second order in the motion
(docs/plant.md). ``sim_bridge.plants.make_plant`` chooses between them. It is a separate object from the controller's :class:`companion.core.model.Model`: by
default it has the same equations, but it integrates them with RK4 sub-steps, has ground contact
(cannot sink below z = 0, slides with friction when on the ground), per-motor fault schedules,
optional first-order motor lag and seeded sensor noise. The controller never reads its internals;
it gets :meth:`Plant.measure` (and, in "truth" runs, :attr:`Plant.state` by explicit choice).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from companion.base.config import PlantConfig, SensorFault, VehicleConfig
from companion.core.model import MEAS_IDX, NX, NY, PZ, VX, VY, VZ, allocation_matrix, rk4_substeps
from sim_bridge.plant.faults import FaultSchedule, SensorFaults

__all__ = ["FaultSchedule", "Plant", "SensorFaults"]


@njit(cache=True)
def _advance(x, u_act, u_cmd, omt, A, p, h, n, alpha, mu, u_min, u_max):
    """n sub-steps: motor lag, RK4, ground contact. Updates x and u_act in place."""
    out = np.empty(NX)
    g = p[1]
    for _ in range(n):
        for i in range(u_act.shape[0]):
            u_act[i] += alpha * (u_cmd[i] - u_act[i])
            u_act[i] = min(max(u_act[i], u_min), u_max)
        w = A @ (omt * u_act)
        rk4_substeps(x, w, p, h, 1, out)
        x[:] = out
        if x[PZ] <= 0.0:
            x[PZ] = 0.0
            if x[VZ] < 0.0:
                x[VZ] = 0.0
            # Coulomb friction on the ground plane: slow horizontal speed by mu g h.
            v = math.sqrt(x[VX] * x[VX] + x[VY] * x[VY])
            if v > 0.0:
                s = max(v - mu * g * h, 0.0) / v
                x[VX] *= s
                x[VY] *= s


class Plant:
    """A simulated hexacopter. ``step(u, dt)`` advances time; ``measure()`` gives Y = C X + v."""

    def __init__(self, vehicle: VehicleConfig, cfg: PlantConfig | None = None,
                 faults: FaultSchedule | None = None, seed: int = 0, x0: np.ndarray | None = None,
                 sensor_faults: list[SensorFault] | None = None):
        self.vehicle = vehicle
        self.cfg = cfg or PlantConfig()
        self.n = vehicle.n_motors
        self.params = np.array([vehicle.mass_kg, vehicle.gravity_mps2, vehicle.inertia.jxx_kgm2,
                                vehicle.inertia.jyy_kgm2, vehicle.inertia.jzz_kgm2])
        self.A = allocation_matrix(vehicle)
        self.faults = faults or FaultSchedule(None, self.n)
        self.rng = np.random.default_rng(seed)
        self.state = np.zeros(NX) if x0 is None else np.array(x0, dtype=float)
        if self.state.shape != (NX,) or not np.all(np.isfinite(self.state)):
            raise ValueError(f"initial state must be 12 finite numbers, got {x0!r}")
        self.t = 0.0
        hover = vehicle.mass_kg * vehicle.gravity_mps2 / self.n
        self.u_act = np.full(self.n, hover if self.state[PZ] > 0 else 0.0)
        sn = self.cfg.sensor_noise
        self.noise_std = np.array([sn.angle_rad, sn.rate_radps] * 3 + [sn.position_m] * 3)
        # Compile (or load from numba's cache) the integrator now, on scratch copies: a first
        # physics step that stalls for a JIT compile would stall a lockstep simulator's link.
        _advance(self.state.copy(), self.u_act.copy(), self.u_act.copy(), np.ones(self.n), self.A,
                 self.params, 1e-4, 1, 1.0, self.cfg.ground_friction, vehicle.thrust_min_n, vehicle.thrust_max_n)
        self.sensor_faults = SensorFaults(sensor_faults, seed)
        self.k = 0  # measurement sample counter
        self.last_anomaly_mask = np.zeros(NY, dtype=bool)

    @property
    def theta(self) -> np.ndarray:
        return self.faults(self.t)

    theta_effective = theta  # the controller's own equations: the injected loss is the loss

    def step(self, u_cmd: np.ndarray, dt: float) -> np.ndarray:
        """Hold the motor commands for dt seconds. Commands are clipped to the motor range."""
        u = np.asarray(u_cmd, dtype=float)
        if u.shape != (self.n,) or not np.all(np.isfinite(u)):
            raise ValueError(f"motor command must be {self.n} finite numbers, got {u_cmd!r}")
        v = self.vehicle
        u = np.clip(u, v.thrust_min_n, v.thrust_max_n)
        n = self.cfg.substeps
        h = dt / n
        tau = self.cfg.motor_tau_s
        alpha = 1.0 if tau <= 0 else 1.0 - math.exp(-h / tau)
        omt = 1.0 - self.faults(self.t)
        _advance(self.state, self.u_act, u, omt, self.A, self.params, h, n, alpha,
                 self.cfg.ground_friction, v.thrust_min_n, v.thrust_max_n)
        self.t += dt
        return self.state

    def measure(self) -> np.ndarray:
        """The paper's 9 measurements (eq. 3) with seeded Gaussian noise and the scenario's sensor
        faults. Which channels a sensor fault touched is left in :attr:`last_anomaly_mask`."""
        y = self.state[MEAS_IDX].copy()
        if np.any(self.noise_std > 0):
            y += self.noise_std * self.rng.standard_normal(NY)
        y, self.last_anomaly_mask = self.sensor_faults.apply(y, self.t, self.k)
        self.k += 1
        return y

    @property
    def on_ground(self) -> bool:
        return bool(self.state[PZ] <= 0.0)
