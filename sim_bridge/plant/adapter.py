"""The rotor-level plant behind the interface of :class:`sim_bridge.physics.Plant`.

This is the shell between the plant (NED/FRD, normalised motor commands) and the controller's
world (the core's 12-state z-up layout, thrusts in newtons):

- ``step(u_cmd_newtons, dt)``: thrusts clipped to the controller's [thrust_min_n, thrust_max_n]
  and sent as normalised commands c = (u - min) / (max - min), PX4's linear thrust curve
  (THR_MDL_FAC = 0), exactly what the companion puts in SET_ACTUATOR_CONTROL_TARGET; the
  vehicle's ESC map turns c into rotor-speed setpoints. What thrust results is the plant's
  business (mismatch, lag, faults, battery).
- ``state``: the truth in the core's layout [phi phid theta thetad psi psid x xd y yd z zd]
  (world NWU, body FLU, ZYX Euler angles and their rates; psi continuous, not wrapped).
- ``measure()``: the paper's 9 measurements (angles, angle rates, x y z) from the plant's sensor
  block (its bias, delay and noise), plus the scenario's ``sensor_noise`` and sensor faults, as
  the old plant did.
- ``theta``, ``t``, ``on_ground``, ``last_anomaly_mask``, ``u_act`` (rotor thrusts [N] before the
  fault), ``faults`` (a :class:`FaultSchedule` whose ``extra`` run-time faults the simulator sets),
  and ``velocity_measured_ned`` / ``vz_measured``: the velocity sensor's reading (NED) and its
  vertical one (core frame, up) taken with the last ``measure()`` (the paper's plant has no such
  sensor).

Frames: NED/FRD and the core's NWU/FLU differ by a rotation of pi about x: roll is the same,
pitch, yaw, east and down change sign, FLU rates are (p, -q, -r) of the FRD rates. The
conversion is written out here because the plant imports nothing from ``companion.core``.

Switching the experiments over is ``from sim_bridge.plant.adapter import FaultSchedule, RotorPlantAdapter``
(``preset="matched"`` by default) and, for a mismatched preset, building the controller's model
from :func:`~sim_bridge.plant.config.controller_belief`.
"""
from __future__ import annotations

import math

import numpy as np

from companion.base.config import load, PlantConfig
from sim_bridge.plant.config import PlantSetup
from companion.base.layout import MEAS_IDX, NX, NY, PHI, PHID, PSI, PSID, PX, PY, PZ, THETA, THETAD, VX, VY, VZ
from sim_bridge.plant.faults import FaultSchedule, SensorFaults

__all__ = ["FaultSchedule", "RotorPlantAdapter", "SensorFaults", "core_from_ned"]
from sim_bridge.plant.multirotor import RotorPlant

_COS_MIN = 1e-6


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def body_to_euler_rates(phi, theta, p, q, r):
    """ZYX Euler-angle rates from body rates (same frame pair), clamped off gimbal lock."""
    s, c = math.sin(phi), math.cos(phi)
    ct = math.cos(theta)
    if abs(ct) < _COS_MIN:
        ct = math.copysign(_COS_MIN, ct)
    tt = math.sin(theta) / ct
    return p + (q * s + r * c) * tt, q * c - r * s, (q * s + r * c) / ct


def euler_to_body_rates(phi, theta, phid, thetad, psid):
    s, c = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    return phid - psid * st, thetad * c + psid * s * ct, -thetad * s + psid * c * ct


def core_from_ned(roll, pitch, yaw, rates_frd, pos_ned, vel_ned, psi_ref=None) -> np.ndarray:
    """The core's 12-state vector from PX4-frame quantities (psi unwrapped next to psi_ref)."""
    phi, theta = roll, -pitch
    psi = -yaw if psi_ref is None else psi_ref + _wrap(-yaw - psi_ref)
    p, q, r = rates_frd[0], -rates_frd[1], -rates_frd[2]
    phid, thetad, psid = body_to_euler_rates(phi, theta, p, q, r)
    x = np.empty(NX)
    x[PHI], x[PHID], x[THETA], x[THETAD], x[PSI], x[PSID] = phi, phid, theta, thetad, psi, psid
    x[PX], x[PY], x[PZ] = pos_ned[0], -pos_ned[1], -pos_ned[2]
    x[VX], x[VY], x[VZ] = vel_ned[0], -vel_ned[1], -vel_ned[2]
    return x


class RotorPlantAdapter:
    """:class:`sim_bridge.physics.Plant`'s interface on the rotor-level plant.

    ``vehicle`` is the controller's :class:`companion.base.config.VehicleConfig` (its thrust range
    scales the commands; its motor count must match the plant's). ``cfg`` keys set explicitly in
    a scenario override the preset: ``substeps``, ``ground_friction`` and, if positive,
    ``motor_tau_s`` (the rotor time constant). ``preset``: a preset name, path or loaded
    :class:`PlantSetup`."""

    def __init__(self, vehicle, cfg: PlantConfig | None = None, faults: FaultSchedule | None = None,
                 seed: int = 0, x0: np.ndarray | None = None, sensor_faults=None,
                 preset: str | PlantSetup = "matched"):
        self.vehicle = vehicle
        self.cfg = cfg or PlantConfig()
        setup = preset if isinstance(preset, PlantSetup) else load("plant", preset)
        setup = self._override(setup, self.cfg)
        self.setup = setup
        self.n = vehicle.n_motors
        if len(setup.vehicle.rotors) != self.n:
            raise ValueError(f"the controller's vehicle has {self.n} motors, the plant's vehicle "
                             f"'{setup.vehicle.name}' has {len(setup.vehicle.rotors)}")
        self.fault_kind = setup.preset.fault_kind
        self.faults = faults or FaultSchedule(None, self.n)
        self.rng = np.random.default_rng(seed)
        self.plant = RotorPlant(setup, seed)
        x = np.zeros(NX) if x0 is None else np.array(x0, dtype=float)
        if x.shape != (NX,) or not np.all(np.isfinite(x)):
            raise ValueError(f"initial state must be 12 finite numbers, got {x0!r}")
        phi, theta, psi = x[PHI], x[THETA], x[PSI]
        p, q, r = euler_to_body_rates(phi, theta, x[PHID], x[THETAD], x[PSID])
        airborne = x[PZ] > 0.0
        self.plant.set_state(position_ned=(x[PX], -x[PY], -x[PZ]), velocity_ned=(x[VX], -x[VY], -x[VZ]),
                             euler=(phi, -theta, -psi), rates_frd=(p, -q, -r),
                             rotor_speeds=None if airborne else np.zeros(self.n))
        self.t = 0.0
        self._theta_applied = np.full(self.n, -1.0)
        self._apply_fault()
        self.state = np.zeros(NX)
        self._psi = psi
        self._update_state()
        sn = self.cfg.sensor_noise
        self.noise_std = np.array([sn.angle_rad, sn.rate_radps] * 3 + [sn.position_m] * 3)
        self.sensor_faults = SensorFaults(sensor_faults, seed)
        self.k = 0
        self.last_anomaly_mask = np.zeros(NY, dtype=bool)
        self.velocity_measured_ned: np.ndarray | None = None  # set by measure()
        lo, hi = vehicle.thrust_min_n, vehicle.thrust_max_n
        self._lo, self._span = lo, hi - lo

    @staticmethod
    def _override(setup: PlantSetup, cfg: PlantConfig) -> PlantSetup:
        given = cfg.model_fields_set
        pre = {k: getattr(cfg, k) for k in ("substeps",) if k in given}
        if "ground_friction" in given:
            pre["ground_friction"] = cfg.ground_friction
        veh = setup.vehicle
        if "motor_tau_s" in given and cfg.motor_tau_s > 0:
            veh = veh.model_copy(update={"rotor": veh.rotor.model_copy(update={"time_constant_s": cfg.motor_tau_s})})
        if not pre and veh is setup.vehicle:
            return setup
        return PlantSetup(setup.preset.model_copy(update=pre), veh, setup.preset_path, setup.vehicle_path)

    @property
    def theta(self) -> np.ndarray:
        return self.faults(self.t)

    @property
    def theta_effective(self) -> np.ndarray:
        """Each motor's loss of thrust relative to what the controller believes, the truth a fault
        estimate is scored against: 1 - (1 - theta) k_T,true / k_T,believed (the vehicle's
        ``mismatch.thrust_coefficient``). A thrust-coefficient mismatch is a uniform loss of
        effectiveness at every command, the same physics as a fault; equal to ``theta`` on a
        matched vehicle. (For a ``speed_limit`` fault, the loss at full command.)"""
        f = self.setup.vehicle.mismatch.thrust_coefficient
        return 1.0 - (1.0 - self.theta) * f

    def _apply_fault(self) -> None:
        th = self.faults(self.t)
        if not np.array_equal(th, self._theta_applied):
            self.plant.set_fault(th, self.fault_kind)
            self._theta_applied = th.copy()

    def _update_state(self) -> None:
        pl = self.plant
        roll, pitch, yaw = pl.euler
        self.state[:] = core_from_ned(roll, pitch, yaw, pl.s[10:13], pl.s[0:3], pl.s[3:6], self._psi)
        self._psi = self.state[PSI]

    def step(self, u_cmd: np.ndarray, dt: float) -> np.ndarray:
        """Hold the motor thrust commands [N] for dt seconds (clipped to the controller's range)."""
        u = np.asarray(u_cmd, dtype=float)
        if u.shape != (self.n,) or not np.all(np.isfinite(u)):
            raise ValueError(f"motor command must be {self.n} finite numbers, got {u_cmd!r}")
        c = np.clip((u - self._lo) / self._span, 0.0, 1.0)
        self._apply_fault()
        self.plant.step(c, dt)
        self.t += dt
        self._update_state()
        return self.state

    @property
    def vz_measured(self) -> float | None:
        """The velocity sensor's vertical reading of the last ``measure()``, core frame (up)."""
        v = self.velocity_measured_ned
        return None if v is None else float(-v[2])

    def measure(self) -> np.ndarray:
        """The paper's 9 measurements from the plant's sensors, with the scenario's noise and sensor
        faults; which channels a fault touched is left in :attr:`last_anomaly_mask`."""
        s = self.plant.sensors.read(self.plant.t)
        # the velocity sensor's reading (NED) from the same read: what an autopilot's
        # LOCAL_POSITION_NED gives the live companion
        self.velocity_measured_ned = s[12:15].copy()
        roll, pitch, yaw = s[0], s[1], s[2]
        x = core_from_ned(roll, pitch, yaw, s[3:6], s[9:12], s[12:15], self.state[PSI])
        y = x[MEAS_IDX]
        if np.any(self.noise_std > 0):
            y = y + self.noise_std * self.rng.standard_normal(NY)
        y, self.last_anomaly_mask = self.sensor_faults.apply(y, self.t, self.k)
        self.k += 1
        return y

    @property
    def u_act(self) -> np.ndarray:
        """Each rotor's thrust [N] at its present speed with a healthy propeller (k_T w^2); times
        (1 - theta) it is the thrust delivered under a thrust-coefficient fault."""
        w = self.plant.rotor_speeds
        return self.plant.kT0 * w * w

    @property
    def on_ground(self) -> bool:
        return bool(self.plant.on_ground or self.plant.s[2] >= 0.0)
