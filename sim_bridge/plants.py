"""Which plant flies: ``paper`` (``sim_bridge.physics``, the controller's own equations) or a
preset of the rotor-level plant (``matched``, ``realistic`` in ``configs/plants/``, or a preset
file by path).

The experiments and the simulator build their plant here, so every one of them flies every plant
the same way. For a rotor-level preset the controller's model is the preset's
:func:`~sim_bridge.plant.config.controller_belief` (what the controller believes about the vehicle,
mismatch included); on ``paper`` it is the scenario's vehicle file, as the plant's own.
"""
from __future__ import annotations


from companion.base.config import ConfigError, load, PlantConfig, VehicleConfig

PAPER = "paper"


def plant_names() -> list[str]:
    """The plant names the command lines offer: ``paper`` and the shipped presets."""
    from companion.base.config import CONFIG_DIR

    return [PAPER] + sorted(p.stem for p in (CONFIG_DIR / "plants").glob("*.yaml"))


def resolve(plant: str | None, cfg: PlantConfig | None = None) -> str:
    """The plant a run flies: ``plant`` if given, else the scenario's ``plant.preset``."""
    return plant or (cfg.preset if cfg is not None else PAPER)


def _setup(name: str):
    

    try:
        return load("plant", name)
    except ConfigError as err:
        raise ConfigError(f"plant {name!r} (key plant.preset of a scenario, or --plant): expected '{PAPER}', "
                          f"one of {plant_names()[1:]} or a plant preset file ({err})") from None


def controller_vehicle(plant: str, vehicle: VehicleConfig) -> VehicleConfig:
    """The controller's model of the vehicle that flies on ``plant`` (``vehicle``: the scenario's
    vehicle file, the belief on ``paper``)."""
    if plant == PAPER:
        return vehicle
    from sim_bridge.plant.config import controller_belief

    belief = controller_belief(_setup(plant), dt_s=vehicle.dt_s).vehicle
    # The belief carries the rotor plant's physics; the scenario's vehicle file carries what only the
    # controller's model has (e.g. its linear drag): keep those, replace what the belief says.
    return vehicle.model_copy(update={k: getattr(belief, k) for k in
                                      ("mass_kg", "arm_length_m", "inertia", "drag_coefficient_m",
                                       "gravity_mps2", "thrust_min_n", "thrust_max_n", "rotors")})


def known_latency(plant: str) -> tuple[float, float]:
    """(sensor delay [s], motor time constant [s]) the controller knows of ``plant``: the
    preset's largest sensor delay (the autopilot's measured telemetry delay) and the believed
    rotor time constant; (0, 0) on ``paper``."""
    if plant == PAPER:
        return 0.0, 0.0
    from sim_bridge.plant.config import controller_belief

    setup = _setup(plant)
    sens = setup.preset.sensors
    delay = max(getattr(sens, ch).delay_s for ch in ("attitude", "gyro", "position", "velocity"))
    return float(delay), float(controller_belief(setup).motor_time_constant_s)


def make_plant(plant: str, vehicle: VehicleConfig, cfg: PlantConfig | None = None, faults=None,
               seed: int = 0, x0=None, sensor_faults=None):
    """The plant object (``step``, ``measure``, ``state``, ``theta``, ``t``, ``on_ground``,
    ``faults``) for ``plant``; ``vehicle`` is the controller's (its thrust range scales commands)."""
    if plant == PAPER:
        from sim_bridge.physics import Plant

        return Plant(vehicle, cfg, faults, seed=seed, x0=x0, sensor_faults=sensor_faults)
    from sim_bridge.plant.adapter import RotorPlantAdapter

    return RotorPlantAdapter(vehicle, cfg, faults, seed=seed, x0=x0, sensor_faults=sensor_faults, preset=_setup(plant))


__all__ = ["PAPER", "plant_names", "resolve", "controller_vehicle", "known_latency", "make_plant"]
