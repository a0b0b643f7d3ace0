"""The rotor-level plant: :class:`RotorPlant`, in PX4's frames (world NED, body FRD).

Build one from a preset (``RotorPlant.from_preset("realistic", seed=1)``) or from a loaded
:class:`~sim_bridge.plant.config.PlantSetup`. Drive it with normalised motor commands
(``step(c, dt)``, c in [0, 1] per motor as in HIL_ACTUATOR_CONTROLS / SET_ACTUATOR_CONTROL_TARGET,
through the vehicle's ESC map) or with rotor-speed setpoints (``step_speeds(w, dt)``). Read the
truth (``position_ned``, ``velocity_ned``, ``quaternion``, ``rates_frd``, ``specific_force_frd``,
``rotor_speeds``) or the sensor block (``sense()``).

Faults (:meth:`set_fault`): ``thrust_coefficient`` scales rotor i's k_T and k_Q by (1 - theta_i),
a damaged propeller; ``speed_limit`` caps rotor i's speed at w_max sqrt(1 - theta_i), a weak
motor whose full-command thrust is (1 - theta_i) of nominal. theta_i = 1 stops the rotor either way.
"""
from __future__ import annotations

import math

import numpy as np

from companion.base.config import load
from sim_bridge.plant import dynamics as D
from sim_bridge.plant.config import PlantSetup, wrench_matrix
from sim_bridge.plant.sensors import SensorBlock
from sim_bridge.plant.wind import Wind

FAULT_KINDS = ("thrust_coefficient", "speed_limit")


class RotorPlant:
    def __init__(self, setup: PlantSetup, seed: int = 0):
        self.setup = setup
        v, pr = setup.vehicle, setup.preset
        self.vehicle, self.preset = v, pr
        self.n = len(v.rotors)
        self.seed = int(seed)
        ss = np.random.SeedSequence([self.seed, 0x5EED])
        wind_seq, sens_seq = ss.spawn(2)
        self.wind = Wind(pr.wind, np.random.default_rng(wind_seq))
        self.sensors = SensorBlock(pr.sensors, np.random.default_rng(sens_seq))
        self.geo = np.zeros((self.n, 7))
        self.geo[:, D.G_POS:D.G_POS + 3] = v.rotor_positions_m()
        self.geo[:, D.G_AXIS:D.G_AXIS + 3] = v.rotor_axes()
        self.geo[:, D.G_SPIN] = v.spin_signs()
        ro = v.rotor
        self.kT0, self.kQ0 = ro.thrust_coefficient_n_per_radps2, ro.torque_coefficient_nm_per_radps2
        self.w_min, self.w_max = ro.speed_min_radps, ro.speed_max_radps
        self.coef = np.zeros((self.n, 5))
        self.coef[:, D.C_KD] = ro.drag_coefficient_n_per_radps_mps
        self.coef[:, D.C_KZ] = ro.axial_drag_coefficient_n_per_radps_mps
        self.coef[:, D.C_TAU] = ro.time_constant_s
        J = v.inertia.matrix()
        self.body = np.zeros(D.B_LEN)
        self.body[D.B_M] = v.mass_kg
        self.body[D.B_G] = v.gravity_mps2
        self.body[D.B_J:D.B_J + 9] = J.ravel()
        self.body[D.B_JINV:D.B_JINV + 9] = np.linalg.inv(J).ravel()
        self.body[D.B_LIN:D.B_LIN + 3] = v.body_drag.linear_n_per_mps
        self.body[D.B_QUAD:D.B_QUAD + 3] = v.body_drag.quadratic_n_per_mps2
        self.k_esc = v.esc.thrust_model_factor
        self.battery = v.battery if pr.battery else None
        self.charge = self.battery.initial_charge if self.battery else 1.0
        self.voltage = self._open_circuit() if self.battery else math.nan
        self._v_full = self.battery.cells * self.battery.v_full_per_cell if self.battery else 1.0
        self.substeps = pr.substeps
        self.mu = pr.ground_friction
        self.ground = True
        self.fault_kind = pr.fault_kind
        self.theta_thrust = np.zeros(self.n)
        self.theta_speed = np.zeros(self.n)
        self._apply_coefficients()
        self.s = np.zeros(D.NS_BASE + self.n)
        self.s[6] = 1.0
        self.sf = np.array([0.0, 0.0, -v.gravity_mps2])
        self.t = 0.0
        self.on_ground = True
        self.w_sp = np.zeros(self.n)
        self._wind_now = self.wind.sample(0.0)
        self._warm_up()
        self.set_state()

    def _warm_up(self) -> None:
        """Compile (or load from numba's cache) every kernel now, on scratch data, so that no first
        step stalls a lockstep simulator for a JIT compile."""
        from sim_bridge.plant import sensors as S
        from sim_bridge.plant import wind as W

        D.esc_setpoints(np.zeros(self.n), self.w_min, self.w_max, self.k_esc, 1.0, self.w_cap, np.empty(self.n))
        D.shaft_power(self.s, self.coef)
        D.advance(self.s.copy(), self.w_sp.copy(), self.geo, self.coef, self.body, np.zeros(3), 1e-4, 1,
                  True, self.mu, np.empty(3))
        ht, hr = np.zeros(2), np.zeros((2, S.ROW))
        S._record(ht, hr, 0, 0.0, self.s, self.sf)
        S._read(ht, hr, 0, 1, 0.0, np.zeros(5), np.zeros(S.ROW), np.zeros(S.ROW), np.zeros(S.ROW), np.empty(S.ROW))
        W._dryden_step(np.zeros(5), np.eye(5), np.eye(5), np.zeros(5), np.zeros((3, 5)), np.eye(3), np.empty(3))

    @classmethod
    def from_preset(cls, name: str = "matched", seed: int = 0) -> "RotorPlant":
        return cls(load("plant", name), seed)

    # ------------------------------------------------------------------ set-up
    def hover_speeds(self) -> np.ndarray:
        """Rotor speeds giving m g up and no moment (least-norm thrusts; no wind, no fault)."""
        W = wrench_matrix(self.vehicle)
        b = np.array([0.0, 0.0, -self.vehicle.mass_kg * self.vehicle.gravity_mps2, 0.0, 0.0, 0.0])
        f = np.linalg.lstsq(W, b, rcond=None)[0]
        return np.sqrt(np.clip(f, 0.0, None) / self.kT0)

    def hover_command(self) -> np.ndarray:
        """The normalised commands whose ESC setpoints are :meth:`hover_speeds` (full battery)."""
        return self.command_for_speeds(self.hover_speeds())

    def set_state(self, position_ned=(0.0, 0.0, 0.0), velocity_ned=(0.0, 0.0, 0.0), quaternion=None,
                  euler=None, rates_frd=(0.0, 0.0, 0.0), rotor_speeds=None) -> None:
        """Place the vehicle. Attitude by ``quaternion`` [w x y z] or ``euler`` (roll, pitch, yaw);
        rotor speeds default to hover in the air and zero on the ground."""
        s = np.zeros(D.NS_BASE + self.n)
        s[0:3] = position_ned
        s[3:6] = velocity_ned
        if quaternion is not None and euler is not None:
            raise ValueError("give the attitude as quaternion or euler, not both")
        q = np.asarray(quaternion, float) if quaternion is not None else (
            D.euler_to_quat(*euler) if euler is not None else np.array([1.0, 0.0, 0.0, 0.0]))
        if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
            raise ValueError(f"quaternion must be 4 finite numbers, not all zero, got {quaternion!r}")
        s[6:10] = q / np.linalg.norm(q)
        s[10:13] = rates_frd
        airborne = s[2] < 0.0
        if rotor_speeds is None:
            rotor_speeds = self.hover_speeds() if airborne else np.zeros(self.n)
        s[D.NS_BASE:] = rotor_speeds
        if not np.all(np.isfinite(s)):
            raise ValueError("initial state must be finite")
        self.s = s
        self.w_sp = s[D.NS_BASE:].copy()
        self.on_ground = not airborne
        self.sf = self._specific_force()
        self.sensors.clear()
        self.sensors.record(self.t, self.s, self.sf)

    def set_fault(self, theta=None, kind: str | None = None) -> None:
        """Per-rotor fault theta in [0, 1] of ``kind`` (default: the preset's ``fault_kind``).
        Each kind keeps its own theta; setting one leaves the other as it was."""
        kind = kind or self.fault_kind
        if kind not in FAULT_KINDS:
            raise ValueError(f"fault kind must be one of {FAULT_KINDS}, got {kind!r}")
        th = np.broadcast_to(np.asarray(0.0 if theta is None else theta, float), (self.n,)).copy()
        if not np.all(np.isfinite(th)) or np.any(th < 0) or np.any(th > 1):
            raise ValueError(f"fault theta must be {self.n} numbers in [0, 1], got {theta!r}")
        if kind == "thrust_coefficient":
            self.theta_thrust = th
        else:
            self.theta_speed = th
        self._apply_coefficients()

    def _apply_coefficients(self) -> None:
        eff = 1.0 - self.theta_thrust
        self.coef[:, D.C_KT] = self.kT0 * eff
        self.coef[:, D.C_KQ] = self.kQ0 * eff
        self.w_cap = self.w_max * np.sqrt(1.0 - self.theta_speed)

    # ------------------------------------------------------------------ ESC and battery
    @property
    def speed_scale(self) -> float:
        """V / V_full: the fraction of the full-battery rotor speed the ESC reaches (1 without a
        battery model)."""
        if self.battery is None:
            return 1.0
        return self.voltage / self._v_full

    def esc_speed(self, c) -> np.ndarray:
        """Rotor-speed setpoints of normalised commands c (clipped to [0, 1]) before the speed
        limits: the ESC map at the battery's present voltage."""
        c = np.clip(np.asarray(c, float), 0.0, 1.0)
        k = self.k_esc
        frac = (1.0 - k) * c + k * c * c
        return np.sqrt(self.w_min ** 2 + (self.w_max ** 2 - self.w_min ** 2) * frac) * self.speed_scale

    def command_for_speeds(self, w) -> np.ndarray:
        """The inverse of :meth:`esc_speed`."""
        w = np.asarray(w, float) / self.speed_scale
        frac = np.clip((w * w - self.w_min ** 2) / (self.w_max ** 2 - self.w_min ** 2), 0.0, 1.0)
        k = self.k_esc
        if k < 1e-12:
            return frac
        return (-(1.0 - k) + np.sqrt((1.0 - k) ** 2 + 4.0 * k * frac)) / (2.0 * k)

    def _open_circuit(self) -> float:
        b = self.battery
        return b.cells * (b.v_empty_per_cell + (b.v_full_per_cell - b.v_empty_per_cell) * self.charge)

    def _battery_step(self, dt: float) -> None:
        b = self.battery
        power = D.shaft_power(self.s, self.coef)
        v_oc = self._open_circuit()
        current = power / (b.efficiency * max(v_oc, 1e-3))
        self.voltage = max(v_oc - b.internal_resistance_ohm * current, 0.0)
        self.charge = max(self.charge - current * dt / (3.6 * b.capacity_mah), 0.0)

    # ------------------------------------------------------------------ stepping
    def step(self, c, dt: float) -> None:
        """Hold normalised motor commands c (n values in [0, 1], else ValueError) for dt seconds."""
        c = np.asarray(c, float)
        if c.shape != (self.n,) or not np.isfinite(c).all() or c.min() < 0.0 or c.max() > 1.0:
            raise ValueError(f"motor command must be {self.n} finite numbers in [0, 1], got {c!r}")
        D.esc_setpoints(c, self.w_min, self.w_max, self.k_esc, self.speed_scale, self.w_cap, self.w_sp)
        self._advance(dt)

    def step_speeds(self, w_sp, dt: float) -> None:
        """Hold rotor-speed setpoints w_sp [rad/s] for dt seconds (clipped to the speed limits)."""
        w = np.asarray(w_sp, float)
        if w.shape != (self.n,) or not np.isfinite(w).all() or w.min() < 0.0:
            raise ValueError(f"rotor speed setpoint must be {self.n} finite numbers >= 0 rad/s, got {w_sp!r}")
        self.w_sp = np.minimum(np.maximum(w, self.w_min), self.w_cap)
        self._advance(dt)

    def _advance(self, dt: float) -> None:
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
        self.wind.sample(self.t, self._wind_now)
        h = dt / self.substeps
        self.on_ground = bool(D.advance(self.s, self.w_sp, self.geo, self.coef, self.body, self._wind_now, h,
                                        self.substeps, self.ground, self.mu, self.sf))
        self.wind.advance(dt)
        if self.battery is not None:
            self._battery_step(dt)
        self.t += dt
        self.sensors.record(self.t, self.s, self.sf)

    # ------------------------------------------------------------------ truth
    @property
    def position_ned(self) -> np.ndarray:
        return self.s[0:3].copy()

    @property
    def velocity_ned(self) -> np.ndarray:
        return self.s[3:6].copy()

    @property
    def quaternion(self) -> np.ndarray:
        """[w, x, y, z] of FRD in NED."""
        return self.s[6:10].copy()

    @property
    def rates_frd(self) -> np.ndarray:
        return self.s[10:13].copy()

    @property
    def rotor_speeds(self) -> np.ndarray:
        return self.s[D.NS_BASE:].copy()

    @property
    def specific_force_frd(self) -> np.ndarray:
        return self.sf.copy()

    @property
    def euler(self) -> tuple[float, float, float]:
        """Roll, pitch, yaw (ZYX) of FRD in NED."""
        return D.quat_to_euler(self.s[6], self.s[7], self.s[8], self.s[9])

    @property
    def wind_ned(self) -> np.ndarray:
        """The wind held over the last step."""
        return self._wind_now.copy()

    def rotor_thrusts(self) -> np.ndarray:
        """Each rotor's thrust k_T w^2 [N] now (with the fault)."""
        w = self.s[D.NS_BASE:]
        return self.coef[:, D.C_KT] * w * w

    def _specific_force(self) -> np.ndarray:
        R, F, M = np.empty((3, 3)), np.empty(3), np.empty(3)
        D.wrench(self.s, self.geo, self.coef, self.body, self._wind_now, R, F, M)
        if self.on_ground and self.s[2] >= 0.0:
            return -R[2, :] * self.body[D.B_G]
        return F / self.body[D.B_M]

    def truth_row(self) -> np.ndarray:
        """[roll pitch yaw | p q r | f_x f_y f_z | pN pE pD | vN vE vD] now (sensor channel order)."""
        r, p, y = self.euler
        return np.concatenate([[r, p, y], self.s[10:13], self.sf, self.s[0:6]])

    def sense(self) -> dict[str, np.ndarray]:
        """The sensor block's reading now: channels attitude, gyro, accel, position, velocity."""
        return SensorBlock.as_dict(self.sensors.read(self.t))
