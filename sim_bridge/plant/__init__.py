"""The rotor-level plant: the simulated vehicle's own equations, in PX4's frames (NED / FRD).

Independent of the controller's model (nothing here imports ``companion.core``):

- :mod:`~sim_bridge.plant.config`: vehicle files (``configs/vehicles``), plant presets
  (``configs/plants``: ``matched``, ``realistic``), the controller's belief of a vehicle;
- :mod:`~sim_bridge.plant.dynamics`: the numba kernels (Newton-Euler, rotors, drag, ground);
- :mod:`~sim_bridge.plant.wind`: mean wind, 1-cosine gusts, Dryden turbulence (MIL-F-8785C);
- :mod:`~sim_bridge.plant.sensors`: truth with per-channel delay, bias and noise;
- :mod:`~sim_bridge.plant.multirotor`: :class:`RotorPlant`, the plant itself;
- :mod:`~sim_bridge.plant.adapter`: :class:`~sim_bridge.plant.adapter.RotorPlantAdapter`, the same interface
  as :class:`sim_bridge.physics.Plant` (thrusts in newtons, the core's 12-state z-up layout).

Quick use::

    from companion.base.config import load
    from sim_bridge.plant import RotorPlant, controller_belief
    setup = load("plant", "realistic")
    plant = RotorPlant(setup, seed=1)
    belief = controller_belief(setup)          # belief.vehicle is a companion.base.config.VehicleConfig
"""
from sim_bridge.plant.config import (Belief, PlantPreset, PlantSetup, VehicleTruth, controller_belief)


def __getattr__(name):
    # RotorPlant on first use: the configs (which the companion reads for what it knows of a
    # preset, companion.assemble.offset_free) do not load the plant's numba kernels with them
    if name == "RotorPlant":
        from sim_bridge.plant.multirotor import RotorPlant

        return RotorPlant
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["Belief", "PlantPreset", "PlantSetup", "VehicleTruth", "RotorPlant", "controller_belief"]
