"""Vehicle files and plant presets of the rotor-level plant, validated on load.

Two kinds of file, in two folders, because they vary independently:

- ``configs/vehicles/*.yaml``: one airframe as it really is (:class:`VehicleTruth`): mass,
  inertia, rotor geometry, rotor and motor coefficients, ESC map, body drag, an optional battery,
  and a ``mismatch`` block saying how the controller's belief differs from it.
- ``configs/plants/*.yaml``: a plant preset (:class:`PlantPreset`): which vehicle file flies, in
  which wind, with which sensors, which fault model and how finely it is integrated.

Every model is frozen with unknown keys refused; errors go through :func:`companion.base.config.validate`
so they name the file, the dotted key and what was expected, like every other config here.

Units are in the key names. Geometry follows PX4: body FRD (x forward, y right, z down), rotor
positions normalised by ``arm_length_m``; the world is NED.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, model_validator

from companion.base.config import ConfigError, Frozen, read_yaml, resolve, validate, VehicleConfig

PosFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]
NonNegVec3 = Annotated[list[NonNegFloat], Field(min_length=3, max_length=3)]
Factor = Annotated[float, Field(gt=0, le=10, allow_inf_nan=False)]

FT = 0.3048  # metres per foot (MIL-F-8785C states its scale lengths in feet)


# --------------------------------------------------------------------------- vehicle
class RotorPlacement(Frozen):
    """One rotor: hub position in body FRD normalised by the arm length (PX4's convention), spin
    seen from above, and the thrust axis (unit vector in FRD; default straight up, [0, 0, -1])."""

    x: FiniteFloat = Field(ge=-3.0, le=3.0)
    y: FiniteFloat = Field(ge=-3.0, le=3.0)
    z: FiniteFloat = Field(0.0, ge=-3.0, le=3.0)
    spin: Literal["cw", "ccw"]
    axis: Vec3 = [0.0, 0.0, -1.0]

    @model_validator(mode="after")
    def _axis(self) -> "RotorPlacement":
        if math.sqrt(sum(a * a for a in self.axis)) < 1e-6:
            raise ValueError(f"axis must be a non-zero vector, got {self.axis}")
        return self


class RotorModel(Frozen):
    """Rotor, propeller and motor coefficients, the same for every rotor of the airframe."""

    thrust_coefficient_n_per_radps2: PosFloat  # k_T: thrust = k_T w^2
    torque_coefficient_nm_per_radps2: PosFloat  # k_Q: drag torque = k_Q w^2
    speed_min_radps: NonNegFloat = 0.0
    speed_max_radps: PosFloat
    time_constant_s: NonNegFloat = 0.0  # first-order motor lag; 0 = the speed follows at once
    # rotor drag (H force): -k_d w v_inplane, v the hub's airspeed; N per (rad/s * m/s)
    drag_coefficient_n_per_radps_mps: NonNegFloat = 0.0
    # induced-inflow term along the rotor axis: -k_z w v_axial; N per (rad/s * m/s)
    axial_drag_coefficient_n_per_radps_mps: NonNegFloat = 0.0

    @model_validator(mode="after")
    def _check(self) -> "RotorModel":
        if self.speed_min_radps >= self.speed_max_radps:
            raise ValueError(f"speed_min_radps ({self.speed_min_radps}) must be below speed_max_radps "
                             f"({self.speed_max_radps})")
        if self.time_constant_s > 1.0:
            raise ValueError(f"time_constant_s = {self.time_constant_s} s: a motor time constant is "
                             "milliseconds (expected 0..1 s)")
        return self


class EscMap(Frozen):
    """Normalised command c in [0, 1] to a rotor-speed setpoint, PX4's thrust model inverted:

        w_sp = sqrt(w_min^2 + (w_max^2 - w_min^2) ((1 - k) c + k c^2)) * V / V_full

    so thrust k_T w_sp^2 is exactly PX4's ``THR_MDL_FAC`` curve (k = 0: thrust linear in c;
    k = 1: speed linear in c). The battery factor V / V_full is 1 without a battery model.
    """

    thrust_model_factor: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] = 0.0


class BodyDrag(Frozen):
    """Airframe drag at the centre of mass, body axes: -lin * v - quad * |v| * v (per axis), v the
    airspeed in FRD."""

    linear_n_per_mps: NonNegVec3 = [0.0, 0.0, 0.0]
    quadratic_n_per_mps2: NonNegVec3 = [0.0, 0.0, 0.0]


class InertiaTensor(Frozen):
    """The full inertia tensor about the centre of mass, FRD body axes (products of inertia allowed)."""

    jxx_kgm2: PosFloat
    jyy_kgm2: PosFloat
    jzz_kgm2: PosFloat
    jxy_kgm2: FiniteFloat = 0.0
    jxz_kgm2: FiniteFloat = 0.0
    jyz_kgm2: FiniteFloat = 0.0

    def matrix(self) -> np.ndarray:
        return np.array([[self.jxx_kgm2, self.jxy_kgm2, self.jxz_kgm2],
                         [self.jxy_kgm2, self.jyy_kgm2, self.jyz_kgm2],
                         [self.jxz_kgm2, self.jyz_kgm2, self.jzz_kgm2]])

    @model_validator(mode="after")
    def _physical(self) -> "InertiaTensor":
        ev = np.linalg.eigvalsh(self.matrix())
        if ev[0] <= 0:
            raise ValueError(f"the inertia matrix must be positive definite (eigenvalues {ev.round(6).tolist()})")
        a, b, c = ev
        if a + b < c * (1 - 1e-9):  # triangle inequality of principal moments
            raise ValueError(f"principal moments {ev.round(6).tolist()} break the triangle inequality: "
                             "no rigid body has them")
        return self


class Battery(Frozen):
    """Lithium-polymer pack: open-circuit voltage linear in the state of charge, a series
    resistance, current from the rotors' shaft power over an efficiency. Lowers the ESC's speed
    scale V / V_full over a flight."""

    cells: int = Field(ge=1, le=14)
    capacity_mah: PosFloat
    internal_resistance_ohm: NonNegFloat = 0.0
    v_full_per_cell: PosFloat = Field(4.2, le=4.5)
    v_empty_per_cell: PosFloat = Field(3.5, le=4.5)
    efficiency: Annotated[float, Field(gt=0.0, le=1.0, allow_inf_nan=False)] = 0.7
    initial_charge: Annotated[float, Field(gt=0.0, le=1.0, allow_inf_nan=False)] = 1.0

    @model_validator(mode="after")
    def _check(self) -> "Battery":
        if self.v_empty_per_cell >= self.v_full_per_cell:
            raise ValueError(f"v_empty_per_cell ({self.v_empty_per_cell}) must be below v_full_per_cell "
                             f"({self.v_full_per_cell})")
        return self


class Mismatch(Frozen):
    """How the real vehicle differs from the controller's belief, each as a factor truth / belief
    (mass 1.10: the vehicle is 10 % heavier than the controller thinks)."""

    mass: Factor = 1.0
    inertia_xx: Factor = 1.0
    inertia_yy: Factor = 1.0
    inertia_zz: Factor = 1.0
    arm: Factor = 1.0
    thrust_coefficient: Factor = 1.0
    torque_coefficient: Factor = 1.0
    motor_time_constant: Factor = 1.0


class VehicleTruth(Frozen):
    name: str
    mass_kg: PosFloat
    gravity_mps2: PosFloat = 9.81
    arm_length_m: PosFloat
    inertia: InertiaTensor
    rotor: RotorModel
    esc: EscMap = EscMap()
    rotors: list[RotorPlacement] = Field(min_length=1, max_length=16)
    body_drag: BodyDrag = BodyDrag()
    battery: Battery | None = None
    mismatch: Mismatch = Mismatch()

    @model_validator(mode="after")
    def _can_hover(self) -> "VehicleTruth":
        ok, why = hover_feasible(self)
        if not ok:
            raise ValueError(f"the rotors cannot hover this vehicle: {why}")
        return self

    # geometry in metres, FRD
    def rotor_positions_m(self) -> np.ndarray:
        return np.array([[r.x, r.y, r.z] for r in self.rotors]) * self.arm_length_m

    def rotor_axes(self) -> np.ndarray:
        a = np.array([r.axis for r in self.rotors], dtype=float)
        return a / np.linalg.norm(a, axis=1, keepdims=True)

    def spin_signs(self) -> np.ndarray:
        """+1 for a counter-clockwise rotor (spin vector along its thrust axis), -1 for clockwise."""
        return np.array([1.0 if r.spin == "ccw" else -1.0 for r in self.rotors])


def wrench_matrix(v: VehicleTruth) -> np.ndarray:
    """6 x n: body force and moment (FRD) per unit rotor thrust at hover (no airspeed)."""
    pos, ax, spin = v.rotor_positions_m(), v.rotor_axes(), v.spin_signs()
    ratio = v.rotor.torque_coefficient_nm_per_radps2 / v.rotor.thrust_coefficient_n_per_radps2
    W = np.zeros((6, len(v.rotors)))
    for i in range(len(v.rotors)):
        W[:3, i] = ax[i]
        W[3:, i] = np.cross(pos[i], ax[i]) - spin[i] * ratio * ax[i]
    return W


@lru_cache(maxsize=32)
def _thrusts_balance(w_bytes: bytes, n: int, weight: float, fmin: float, fmax: float) -> bool:
    """The linear program of :func:`hover_feasible` (W: 6 x n, as bytes), solved once per vehicle
    and process (~8 ms each; every flight of a campaign validates its vehicle files again)."""
    from scipy.optimize import linprog

    W = np.frombuffer(w_bytes).reshape(6, n)
    b = np.array([0.0, 0.0, -weight, 0.0, 0.0, 0.0])
    res = linprog(np.ones(n), A_eq=W, b_eq=b, bounds=[(fmin, fmax)] * n, method="highs")
    return res.status == 0


def hover_feasible(v: VehicleTruth) -> tuple[bool, str]:
    """Is there a set of rotor thrusts within [k_T w_min^2, k_T w_max^2] giving a force m g up and
    no moment? (A linear feasibility problem; it also catches a layout that cannot balance yaw.)"""
    kT = v.rotor.thrust_coefficient_n_per_radps2
    fmin, fmax = kT * v.rotor.speed_min_radps ** 2, kT * v.rotor.speed_max_radps ** 2
    W = wrench_matrix(v)
    weight = v.mass_kg * v.gravity_mps2
    if _thrusts_balance(W.tobytes(), W.shape[1], weight, fmin, fmax):
        return True, ""
    up = float(-W[2].sum() * fmax)
    if up <= weight:
        return False, f"m g = {weight:.2f} N but all rotors at full speed give {up:.2f} N up"
    return False, (f"no rotor thrusts in [{fmin:.2f}, {fmax:.2f}] N give {weight:.2f} N up with zero "
                   "moment (check the positions, axes and spin directions)")


# --------------------------------------------------------------------------- environment
class Gust(Frozen):
    """A discrete 1-cosine gust in NED. ``pulse``: (A/2)(1 - cos(2 pi tau / T)) for tau in [0, T],
    back to zero after; ``step``: MIL-F-8785C's half-wave (A/2)(1 - cos(pi tau / T)) rising to A
    in T and holding A."""

    t_start_s: NonNegFloat
    duration_s: PosFloat
    amplitude_ned_mps: Vec3
    shape: Literal["pulse", "step"] = "pulse"

    @model_validator(mode="after")
    def _range(self) -> "Gust":
        if max(abs(a) for a in self.amplitude_ned_mps) > 30.0:
            raise ValueError(f"gust amplitude {self.amplitude_ned_mps} m/s is beyond 30 m/s per axis")
        return self


class Turbulence(Frozen):
    """Dryden turbulence, MIL-F-8785C low-altitude form (valid 10 ft <= h <= 1000 ft):

        L_w = h,  L_u = L_v = h / (0.177 + 0.000823 h)^1.2   (h, L in feet)
        sigma_w = 0.1 W20,  sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4

    W20 is the wind speed at 20 ft (the spec's light / moderate / severe: 15 / 30 / 45 kt). The
    frozen field is carried past the vehicle at ``advection_speed_mps`` (default: the mean wind
    speed, Taylor's hypothesis for a vehicle holding position). Axes: u along the mean wind,
    v across it, w vertical."""

    model: Literal["dryden_mil_f_8785c"] = "dryden_mil_f_8785c"
    w20_mps: float = Field(gt=0.0, le=23.2, allow_inf_nan=False)  # 45 kt: the spec's severe
    altitude_m: float = Field(ge=10 * FT, le=1000 * FT, allow_inf_nan=False)
    advection_speed_mps: float | None = Field(None, gt=0.0, le=50.0, allow_inf_nan=False)


class WindConfig(Frozen):
    mean_ned_mps: Vec3 = [0.0, 0.0, 0.0]
    gusts: list[Gust] = []
    turbulence: Turbulence | None = None

    @model_validator(mode="after")
    def _check(self) -> "WindConfig":
        speed = math.hypot(self.mean_ned_mps[0], self.mean_ned_mps[1])
        if speed > 20.0:
            raise ValueError(f"mean wind {speed:.1f} m/s is beyond 20 m/s (no multirotor of this class flies in it)")
        t = self.turbulence
        if t is not None and t.advection_speed_mps is None and speed < 0.5:
            raise ValueError("Dryden turbulence needs an advection speed: give turbulence.advection_speed_mps "
                             f"or a horizontal mean wind of at least 0.5 m/s (got {speed:.2f} m/s)")
        return self


class SensorChannel(Frozen):
    """One sensor group: white noise (std per axis), a constant bias (per axis) and a pure delay."""

    noise_std: NonNegVec3 = [0.0, 0.0, 0.0]
    bias: Vec3 = [0.0, 0.0, 0.0]
    delay_s: float = Field(0.0, ge=0.0, le=1.0, allow_inf_nan=False)


class SensorsConfig(Frozen):
    """Attitude [rad] (roll, pitch, yaw of FRD in NED), gyro [rad/s] (FRD), accelerometer [m/s^2]
    (specific force, FRD), position [m] and velocity [m/s] (NED)."""

    attitude: SensorChannel = SensorChannel()
    gyro: SensorChannel = SensorChannel()
    accel: SensorChannel = SensorChannel()
    position: SensorChannel = SensorChannel()
    velocity: SensorChannel = SensorChannel()


class PlantPreset(Frozen):
    name: str
    vehicle: str  # a file in configs/vehicles (or a path)
    fault_kind: Literal["thrust_coefficient", "speed_limit"] = "thrust_coefficient"
    substeps: int = Field(4, ge=1, le=100)
    ground_friction: NonNegFloat = 0.5
    wind: WindConfig = WindConfig()
    sensors: SensorsConfig = SensorsConfig()
    battery: bool = Field(False, description="use the vehicle's battery model if it has one (opt-in)")


@dataclass(frozen=True)
class PlantSetup:
    """A loaded preset: the preset itself, its vehicle file and where each came from."""

    preset: PlantPreset
    vehicle: VehicleTruth
    preset_path: Path | None
    vehicle_path: Path | None


def with_vehicle(preset: "PlantPreset", path: Path) -> PlantSetup:
    """A validated preset completed with the vehicle file it names (looked up next to the preset
    first, then among the shipped vehicles): what ``load("plant", name)`` returns."""
    local = path.parent / preset.vehicle
    try:
        vpath = resolve(local if local.exists() else preset.vehicle, "vehicles", "vehicle")
        vehicle = validate(VehicleTruth, read_yaml(vpath), str(vpath))
    except ConfigError as err:
        raise ConfigError(f"{path}: key 'vehicle': {err}") from None
    return PlantSetup(preset, vehicle, path, vpath)


# --------------------------------------------------------------------------- belief
@dataclass(frozen=True)
class Belief:
    """What the controller believes about the vehicle: a :class:`companion.base.config.VehicleConfig`
    (mass, inertia, arm, thrust range, yaw moment per newton, rotor layout) and the motor time
    constant it assumes."""

    vehicle: VehicleConfig
    motor_time_constant_s: float


def controller_belief(truth: VehicleTruth | PlantSetup, dt_s: float = 0.01,
                      name: str | None = None) -> Belief:
    """The controller's model of ``truth``: every quantity divided by its ``mismatch`` factor.

    Thrust range from the ESC map at full battery: [k_T w_min^2, k_T w_max^2] with the believed
    k_T; yaw moment per newton b = k_Q / k_T (believed). The core's model has vertical rotors in
    one plane: a vehicle with tilted rotor axes has no such belief and is refused.
    """
    v = truth.vehicle if isinstance(truth, PlantSetup) else truth
    mm = v.mismatch
    ax = v.rotor_axes()
    if not np.allclose(ax, [0.0, 0.0, -1.0], atol=1e-9):
        raise ConfigError(f"vehicle '{v.name}': the controller's model needs every rotor axis straight up "
                          "([0, 0, -1] in FRD)")
    kT = v.rotor.thrust_coefficient_n_per_radps2 / mm.thrust_coefficient
    kQ = v.rotor.torque_coefficient_nm_per_radps2 / mm.torque_coefficient
    data = {
        "name": name or f"{v.name} (controller's belief)",
        "mass_kg": v.mass_kg / mm.mass,
        "arm_length_m": v.arm_length_m / mm.arm,
        "inertia": {"jxx_kgm2": v.inertia.jxx_kgm2 / mm.inertia_xx, "jyy_kgm2": v.inertia.jyy_kgm2 / mm.inertia_yy,
                    "jzz_kgm2": v.inertia.jzz_kgm2 / mm.inertia_zz},
        "drag_coefficient_m": kQ / kT,
        "gravity_mps2": v.gravity_mps2,
        "dt_s": dt_s,
        "thrust_min_n": kT * v.rotor.speed_min_radps ** 2,
        "thrust_max_n": kT * v.rotor.speed_max_radps ** 2,
        "rotors": [{"x": r.x, "y": r.y, "spin": r.spin} for r in v.rotors],
    }
    return Belief(validate(VehicleConfig, data, f"controller's belief of vehicle '{v.name}'"),
                  v.rotor.time_constant_s / mm.motor_time_constant)
