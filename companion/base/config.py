"""Typed, validated, frozen configuration loaded from YAML.

Every config file maps onto a pydantic model with ``extra="forbid"`` and ``frozen=True``: an
unknown key, a wrong type or a value out of range fails at load time with a :class:`ConfigError`
that names the file, the dotted key and what was expected.

Units are part of every key name (``mass_kg``, ``dt_s``...). Rotor geometry is given the way PX4
documents it (x forward, y right, arm length normalised to 1, spin CW/CCW); the model converts it
to the core's z-up frame (see :mod:`companion.core.model`).
"""
from __future__ import annotations

import copy
import importlib
import json
import math
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

#: The shipped configuration files: the ``configs/`` folder of a source checkout, installed as the
#: package ``companion.configs`` (see setup.py), so a wheel install finds them too.
CONFIG_DIR = Path(str(files("companion.configs")))


class ConfigError(ValueError):
    """A configuration file or value is wrong; the message says where and what was expected."""


class Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


PosFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]


# --------------------------------------------------------------------------- vehicle
class Rotor(Frozen):
    """One rotor in PX4's convention: body x forward, y right, normalised by the arm length."""

    x: FiniteFloat = Field(ge=-1.5, le=1.5)
    y: FiniteFloat = Field(ge=-1.5, le=1.5)
    spin: Literal["cw", "ccw"]


class Inertia(Frozen):
    jxx_kgm2: PosFloat
    jyy_kgm2: PosFloat
    jzz_kgm2: PosFloat


class VehicleConfig(Frozen):
    """Airframe and actuator parameters (paper Table I by default)."""

    name: str = "hexa_x"
    mass_kg: PosFloat
    arm_length_m: PosFloat
    inertia: Inertia
    drag_coefficient_m: PosFloat = Field(description="yaw moment per newton of thrust (b)")
    linear_drag_n_per_mps: NonNegFloat = Field(0.0, description="translational drag force [N] per m/s of "
                                               "velocity, each axis of the local frame (PX4 SIH: SIH_KDV)")
    gravity_mps2: PosFloat = 9.81
    dt_s: PosFloat = Field(le=0.1)
    thrust_min_n: NonNegFloat = 0.0
    thrust_max_n: PosFloat = 8.0
    rotors: list[Rotor] = Field(min_length=3, max_length=12)

    @model_validator(mode="after")
    def _check(self) -> "VehicleConfig":
        if self.thrust_min_n >= self.thrust_max_n:
            raise ValueError(f"thrust_min_n ({self.thrust_min_n}) must be below thrust_max_n ({self.thrust_max_n})")
        hover = self.mass_kg * self.gravity_mps2
        if hover >= len(self.rotors) * self.thrust_max_n:
            raise ValueError(f"the rotors cannot lift the vehicle: m g = {hover:.2f} N >= "
                             f"{len(self.rotors)} x {self.thrust_max_n} N")
        return self

    @property
    def n_motors(self) -> int:
        return len(self.rotors)


# --------------------------------------------------------------------------- controller
class ExcitationConfig(Frozen):
    """Persistent excitation for fault identifiability (ours; not in the paper).

    Six motor faults act on the vehicle through four channels (thrust, three torques): at a steady
    operating point only four combinations of them are observable. A small zero-mean multi-sine on
    each motor (distinct, incommensurate frequencies) makes every motor's loss visible to the
    AEKF. ``always``: ``amplitude_n`` all the time; ``on_change``: ``amplitude_n`` as a floor and
    ``burst_amplitude_n`` for ``burst_s`` after the fault estimate moves by more than
    ``trigger_theta`` within ``trigger_window_s``. In the first ``startup_s`` after a reset what moves
    the estimate is mostly the estimator's own start transient: a burst it triggers is the start-up's
    identification and ends at ``startup_s``, so the vehicle is calm after it. When a burst ends it
    falls back to the floor linearly over ``burst_ramp_s``.
    """

    mode: Literal["off", "always", "on_change"] = "off"
    amplitude_n: NonNegFloat = 0.0
    burst_amplitude_n: NonNegFloat = 0.3
    burst_s: PosFloat = 3.0
    trigger_theta: PosFloat = 0.02
    trigger_window_s: PosFloat = 0.5
    startup_s: NonNegFloat = 0.0
    burst_ramp_s: NonNegFloat | None = Field(
        None, description="how long the burst takes to fall back to the floor when it ends [s] (0: at once). None: "
        "1 s when the estimator estimates a disturbance (a vehicle that is not the controller's model: the "
        "rotor-level plants; there the step from 0.8 to 0.2 N kicked the vehicle 0.18 m off), at once on the "
        "paper's plant, as its figures were flown")
    frequencies_hz: Annotated[list[PosFloat], Field(min_length=1)] = [1.3, 1.9, 2.6, 3.1, 3.7, 4.4]
    drop_cusum: PosFloat | None = Field(
        None, description="a burst also starts when the measured vertical velocity falls below the estimator's "
        "prediction of it: a one-sided CUSUM of (vz_predicted - vz_measured) / drop_std_mps - drop_slack passing "
        "this (None: off; only where a vertical velocity is measured: the rotor-level plants, "
        "LOCAL_POSITION_NED live)")
    drop_std_mps: PosFloat = Field(0.08, description="the CUSUM's scale: the measured vertical velocity's noise "
                                   "and the prediction's error together [m/s]")
    drop_slack: NonNegFloat = Field(1.0, description="the CUSUM's slack per step, in drop_std_mps")


class NMPCConfig(Frozen):
    """Nonlinear MPC of paper eq. (7)-(10); weights and rho are ours (the paper gives none)."""

    preset: str = "default"
    horizon_np: int = Field(ge=1, le=500)
    horizon_nc: int = Field(ge=1, le=50)
    q_tracking: Annotated[list[NonNegFloat], Field(min_length=4, max_length=4)] = [1.0, 1.0, 1.0, 1.0]
    r_rate: NonNegFloat = 0.1
    rho: PosFloat = 50.0
    w_state_soft: NonNegFloat = 1.0
    w_rate_soft: NonNegFloat = 1.0
    state_constraint: Literal["first", "horizon"] = "horizon"
    reference_preview: bool = False
    roll_max_deg: PosFloat = Field(50.0, le=89.0)
    pitch_max_deg: PosFloat = Field(50.0, le=89.0)
    vx_max_mps: PosFloat = 4.0
    vy_max_mps: PosFloat = 4.0
    vz_max_mps: PosFloat = 2.0
    du_max_n_per_s: PosFloat = 4.0
    w_allocation: NonNegFloat = Field(
        0.0, description="weight of the squared distance of u from the minimum-norm fault-aware allocation of "
        "its own wrench (0: the null space of the allocation is left free, as in the paper)")
    rate_reference: Literal["applied", "move"] = Field(
        "applied", description="u_prev of the input-rate terms: the applied (excited) command, or the NMPC's own "
        "last move without the excitation")
    precondition: bool = True
    nlopt_api: Literal["c", "python"] = Field(
        "c", description="drive NLopt through its C API with compiled callbacks (c) or its Python API")
    excitation: ExcitationConfig = ExcitationConfig()
    q_psi_rotor_lost: NonNegFloat = Field(
        0.0, description="yaw tracking weight once a rotor is declared lost: a hexacopter on the rotors left "
        "cannot hold yaw and attitude together, so yaw is given up (0) or only weakly asked for")
    horizon_nc_rotor_lost: int = Field(2, ge=1, le=20, description=(
        "control moves once a rotor is lost on a vehicle whose motors lag (the estimator assumes a motor "
        "time constant), the NMPC then predicting the lag: one held move cannot both start and stop the "
        "roll recovery through the lag (realistic plant: 16 of 18 hover flights survived with 1); 3 moves "
        "held an altitude that oscillated and grew (3 m/s touchdowns), 2 land 18 of 18 below 0.22 m/s; on "
        "the paper's plant (no lag) the configured NMPC flies on (3 moves there: 17 of 18)"))
    horizon_nc_lagging: int = Field(1, ge=1, le=20, description=(
        "control moves of the NMPC flown, healthy, on a vehicle whose motors lag (the estimator assumes a "
        "motor time constant), the NMPC then predicting the lag, from lagging_start_s after the start; the "
        "same as horizon_nc: the configured NMPC throughout. One held move over the 1 s horizon steers the "
        "attitude only through the position terms: in-process on the realistic plant one weak motor flipped "
        "44 of 216 hover flights with it, 12 with 2 moves, the lag and r_rate_lagging 0.3 (the default preset; "
        "docs/estimation.md). With --output rates the live companion flies the single move throughout "
        "(companion.app.session.controller_for_output)"))
    r_rate_lagging: NonNegFloat | None = Field(None, description=(
        "input-rate weight of the NMPC of horizon_nc_lagging moves (None: r_rate). Its 10 ms first move is "
        "nearly free in the plan: at 0.1 the commands chattered (0.13 N step to step in the realistic hover "
        "against 0.034 N with one move; 0.073-0.080 N at 0.3); at 1.0 (0.040 N) a stopped opposite pair was "
        "named 0.61-0.64 s after the loss and 2 of 3 such flights were lost (docs/estimation.md)"))
    start_tilt_max_deg: PosFloat | None = Field(None, le=89.0, description=(
        "with horizon_nc_lagging: the roll and pitch bound of the state soft constraint while the configured "
        "NMPC flies the start (lagging_start_s), then roll_max_deg / pitch_max_deg again (None: those "
        "throughout). On the realistic plant the figure-eight's start (the reference leaving at 1.7 m/s, the "
        "estimator's own start transient) flipped 5 of 86 healthy lemniscates at 0.5-0.6 s with the 50 deg "
        "bound, none of the same 86 with 25 (docs/rotor_loss.md)"))
    lagging_start_s: NonNegFloat = Field(1.0, description=(
        "with horizon_nc_lagging: the configured NMPC flies the start (the estimator's own start-up); with "
        "2 moves from the first step 2 realistic lemniscates of 4 tipped over within 0.25 s (a first move at "
        "the thrust bounds)"))
    multistart_rate_radps: PosFloat | None = Field(None, description=(
        "a roll or pitch rate [rad/s] beyond which each solve is made a second time, from the thrusts of an "
        "attitude loop that turns the vehicle back (NMPC.recovery_start), and the plan of lower cost flown: far "
        "from the hover the warm start can lead SLSQP to a minimum that tumbles the vehicle (None: never)"))
    multistart_tilt_deg: PosFloat | None = Field(None, le=180.0, description=(
        "the same for a roll or pitch angle [deg] (None: never)"))
    multistart_bandwidth_radps: PosFloat = Field(10.0, description=(
        "the natural frequency of that attitude loop (critically damped) [rad/s]"))
    max_eval: int = Field(100, ge=2)
    time_budget_ms: PosFloat = 8.0
    ftol_rel: PosFloat = 1e-6
    xtol_rel: PosFloat = 1e-4

    @model_validator(mode="after")
    def _check(self) -> "NMPCConfig":
        if self.horizon_nc > self.horizon_np:
            raise ValueError(f"horizon_nc ({self.horizon_nc}) must not exceed horizon_np ({self.horizon_np})")
        return self


# --------------------------------------------------------------------------- scenarios
class LemniscateRef(Frozen):
    """Gerono lemniscate of paper eq. (13): x = a sin(w t), y = a sin(w t) cos(w t), z = z0 + c t."""

    type: Literal["lemniscate"]
    amplitude_m: PosFloat = 5.0
    omega_radps: PosFloat = 1.0 / 3.0
    z0_m: FiniteFloat = 1.0
    climb_mps: FiniteFloat = 0.1
    yaw_rad: FiniteFloat = 0.0


class HoverRef(Frozen):
    type: Literal["hover"]
    position_m: Vec3 = [0.0, 0.0, 1.0]
    yaw_rad: FiniteFloat = 0.0


class Waypoint(Frozen):
    t_s: NonNegFloat
    position_m: Vec3
    yaw_rad: FiniteFloat = 0.0


class WaypointsRef(Frozen):
    """Piecewise-linear interpolation between timed waypoints; holds the last one."""

    type: Literal["waypoints"]
    waypoints: list[Waypoint] = Field(min_length=1)

    @field_validator("waypoints")
    @classmethod
    def _increasing(cls, wps: list[Waypoint]) -> list[Waypoint]:
        ts = [w.t_s for w in wps]
        if any(b <= a for a, b in zip(ts, ts[1:])):
            raise ValueError(f"waypoint times must increase strictly, got {ts}")
        return wps


Reference = Annotated[Union[LemniscateRef, HoverRef, WaypointsRef], Field(discriminator="type")]


class FaultStep(Frozen):
    """From ``t_s`` on, motor i delivers (1 - theta[i]) of its commanded thrust."""

    t_s: NonNegFloat
    theta: list[Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)]]


class SensorNoise(Frozen):
    """Standard deviations of the measurement noise, per group of channels."""

    angle_rad: NonNegFloat = 0.0
    rate_radps: NonNegFloat = 0.0
    position_m: NonNegFloat = 0.0


MeasChannel = Literal["phi", "phid", "theta", "thetad", "psi", "psid", "x", "y", "z"]


class SensorFault(Frozen):
    """A fault on one measurement channel (names as in the paper's Y: angles, angle rates, x y z).

    ``spike``: add ``beta * sigma`` every ``period_samples`` samples (paper eq. 17);
    ``bias``: add ``value``; ``noise``: add Gaussian noise of std ``value``;
    ``freeze``: hold the value seen at ``t_start_s``; ``dropout``: the channel is missing (NaN).
    """

    channel: MeasChannel
    kind: Literal["spike", "bias", "noise", "freeze", "dropout"]
    t_start_s: NonNegFloat = 0.0
    t_end_s: PosFloat = 1e9
    period_samples: int = Field(10, ge=1)
    beta: FiniteFloat = 5.0
    sigma: NonNegFloat = 0.1
    value: FiniteFloat = 0.0


class PlantConfig(Frozen):
    # Which plant flies (sim_bridge.plants): "paper" (the controller's own equations,
    # sim_bridge/physics.py) or a rotor-level plant preset (configs/plants: matched, realistic)
    preset: str = Field("paper", min_length=1)
    substeps: int = Field(4, ge=1, le=100)
    motor_tau_s: NonNegFloat = 0.0
    ground_friction: NonNegFloat = 0.5
    sensor_noise: SensorNoise = SensorNoise()


class InitialState(Frozen):
    position_m: Vec3 | None = None  # None: the reference's position at t = 0
    yaw_rad: FiniteFloat = 0.0
    on_ground: bool = False


class ScenarioConfig(Frozen):
    name: str
    duration_s: PosFloat = Field(le=36000)
    seed: int = 0
    vehicle: str = "hexacopter.yaml"
    controller: str = "default"
    reference: Reference
    initial: InitialState = InitialState()
    plant: PlantConfig = PlantConfig()
    actuator_faults: list[FaultStep] = []
    sensor_faults: list[SensorFault] = []

    @field_validator("actuator_faults")
    @classmethod
    def _sorted(cls, steps: list[FaultStep]) -> list[FaultStep]:
        ts = [s.t_s for s in steps]
        if ts != sorted(ts):
            raise ValueError(f"fault steps must be in time order, got times {ts}")
        return steps


# --------------------------------------------------------------------------- loading
M = TypeVar("M", bound=BaseModel)


def _format_errors(src: str, err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"]) or "(top level)"
        got = e.get("input")
        got_s = "" if isinstance(got, dict) else f" (got {got!r})"
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown key"
        lines.append(f"{src}: key '{key}': {msg}{got_s}")
    return "\n".join(lines)


def validate(model: type[M], data: Any, src: str = "<config>") -> M:
    """Validate a mapping into ``model``; raise :class:`ConfigError` naming ``src`` and the key."""
    if not isinstance(data, dict):
        raise ConfigError(f"{src}: expected a mapping at the top level, got {type(data).__name__}")
    try:
        return model.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_errors(src, err)) from None


#: libyaml's parser where PyYAML was built with it (the same safe constructor, ~10x faster than the
#: pure-Python one: a campaign's flight reads its plant preset and vehicle files three times)
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
_PARSED: dict[str, Any] = {}  # file text -> its parsed data (read_yaml)
_PARSED_MAX = 64


def parse_yaml(text: str) -> Any:
    """YAML text as data (a safe load). The same text is parsed once per process; each caller gets
    its own copy, so nothing it changes reaches the next."""
    try:
        data = _PARSED[text]
    except KeyError:
        data = yaml.load(text, Loader=_YAML_LOADER)
        if len(_PARSED) >= _PARSED_MAX:
            _PARSED.pop(next(iter(_PARSED)))
        _PARSED[text] = data
    return copy.deepcopy(data)


def read_yaml(path: str | Path) -> Any:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise ConfigError(f"{path}: cannot read config: {err.strerror or err}") from None
    try:
        return parse_yaml(text)
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from None


def load_file(model: type[M], path: str | Path) -> M:
    """One YAML file validated as ``model`` (no lookup among the shipped files)."""
    return validate(model, read_yaml(path), str(path))


def resolve(name: str | Path, subdir: str = "", what: str = "config") -> Path:
    """A config given by path (a user's own file), or by bare name among the shipped configs in
    ``<subdir>`` (:data:`CONFIG_DIR`)."""
    p = Path(name)
    if p.exists():
        return p
    cand = CONFIG_DIR / subdir / p
    if cand.exists():
        return cand
    if cand.with_suffix(".yaml").exists():
        return cand.with_suffix(".yaml")
    raise ConfigError(f"{name}: no such {what} file (looked in . and {CONFIG_DIR / subdir})")


@dataclass(frozen=True)
class Kind:
    """One kind of config file: its schema (``module:Class``, imported when first loaded, so the
    live app never imports the simulator's schemas), where its shipped files are, which one is
    loaded when no name is given, and an optional ``module:function`` that completes the validated
    object (a plant preset reads the vehicle file it names)."""

    schema: str
    subdir: str = ""
    default: str | None = None
    presets: str | None = None   # the named sections ``presets.<name>`` of this one shipped file
    complete: str | None = None
    label: str = ""              # what an error message calls a file of this kind (default: the kind)


#: Every kind of config file. A schema lives with the code that reads it; this table is the one
#: place that says how each is found and loaded.
KINDS: dict[str, Kind] = {
    "vehicle": Kind("companion.base.config:VehicleConfig", default="hexacopter.yaml"),
    "scenario": Kind("companion.base.config:ScenarioConfig", subdir="scenarios"),
    "controller": Kind("companion.base.config:NMPCConfig", default="default", presets="controller.yaml"),
    "estimator": Kind("companion.core.estimation:EstimatorConfig", default="estimator.yaml"),
    "anomaly": Kind("companion.core.anomaly.config:AnomalyConfig", default="anomaly.yaml"),
    "cascade": Kind("companion.core.cascade:CascadeConfig", default="cascade.yaml"),
    "companion": Kind("companion.app.settings:CompanionConfig", default="companion.yaml"),
    "sim_bridge": Kind("sim_bridge.settings:SimBridgeConfig", default="sim_bridge.yaml"),
    "vehicle_truth": Kind("sim_bridge.plant.config:VehicleTruth", subdir="vehicles", label="vehicle"),
    "plant": Kind("sim_bridge.plant.config:PlantPreset", subdir="plants", default="matched",
                  complete="sim_bridge.plant.config:with_vehicle"),
}


def _attr(ref: str):
    mod, _, name = ref.partition(":")
    return getattr(importlib.import_module(mod), name)


def load(kind: str, name: str | Path | None = None, /, **overrides: Any):
    """The one config loader: a file of ``kind`` (see :data:`KINDS`) by path or by shipped name,
    validated against its schema; keyword ``overrides`` replace top-level keys (``None`` means
    not given) and are validated with the file.

    ``load("vehicle")``, ``load("scenario", "hover")``, ``load("controller", "default")`` (a preset
    of ``controller.yaml``), ``load("estimator", kind="aekf")``, ``load("plant", "realistic")``.
    A wrong kind, a missing file, an unknown key or a bad value raises :class:`ConfigError` with
    the file and the dotted key.
    """
    try:
        k = KINDS[kind]
    except KeyError:
        raise ConfigError(f"no config kind {kind!r} (have {sorted(KINDS)})") from None
    if name is None:
        if k.default is None:
            raise ConfigError(f"a {kind} config needs a name or a path (shipped ones are in {CONFIG_DIR / k.subdir})")
        name = k.default
    model = _attr(k.schema)
    if k.presets is not None:
        data, src, path = _preset(str(name), k)
    else:
        path = resolve(name, k.subdir, k.label or kind)
        data, src = read_yaml(path), str(path)
    over = {key: v for key, v in overrides.items() if v is not None}
    if over:
        if data is not None and not isinstance(data, dict):
            raise ConfigError(f"{src}: expected a mapping at the top level")
        data = dict(data or {}) | over
        src = f"{src} (with overrides {sorted(over)})"
    cfg = validate(model, data, src)
    return _attr(k.complete)(cfg, path) if k.complete else cfg


def _preset(name: str, k: Kind) -> tuple[dict, str, Path]:
    """Section ``presets.<preset>`` of a presets file: ``name`` is a preset of the shipped file,
    or ``FILE.yaml`` (its ``default`` preset) or ``FILE.yaml:PRESET`` for a user's own file."""
    file, preset = k.presets, name
    if name.endswith(".yaml") or ".yaml:" in name:
        file, _, preset = name.partition(".yaml")
        file, preset = file + ".yaml", preset.removeprefix(":") or "default"
    p = resolve(file, k.subdir, "controller")
    data = read_yaml(p)
    if not isinstance(data, dict) or not isinstance(data.get("presets"), dict):
        raise ConfigError(f"{p}: expected a top-level 'presets' mapping")
    unknown = set(data) - {"presets"}
    if unknown:
        raise ConfigError(f"{p}: key '{sorted(unknown)[0]}': unknown key")
    presets = data["presets"]
    if preset not in presets:
        raise ConfigError(f"{p}: key 'presets.{preset}': no such preset (have {sorted(presets)})")
    body = dict(presets[preset] or {})
    body.setdefault("preset", preset)
    return body, f"{p} [presets.{preset}]", p


def dump(obj: BaseModel) -> dict:
    """A JSON-ready dict of a config, for recording what a run used."""
    return json.loads(obj.model_dump_json())


def deg(x: float) -> float:
    return x * math.pi / 180.0
