"""The adapter: the rotor-level plant behind sim_bridge.physics.Plant's interface, and the plant
package's independence from the controller's core."""
import subprocess
import sys

import numpy as np
import pytest

from companion.base.config import FaultStep, load, PlantConfig, SensorFault, SensorNoise
from companion.core.model import MEAS_IDX
from sim_bridge import physics
from sim_bridge.plant import adapter

DT = 0.01


def test_plant_imports_nothing_from_the_core():
    code = ("import sys, sim_bridge.plant, sim_bridge.plant.adapter; "
            "bad = [m for m in sys.modules if m.startswith('companion.core')]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def x_air(z=5.0, psi=0.3):
    x = np.zeros(12)
    x[10], x[4] = z, psi
    return x


def test_hover_matches_the_old_plant(vehicle, model):
    old = physics.Plant(vehicle, x0=x_air())
    new = adapter.RotorPlantAdapter(vehicle, x0=x_air())
    u = model.hover_thrust()
    for _ in range(200):
        old.step(u, DT)
        new.step(u, DT)
    assert np.allclose(new.state, old.state, atol=1e-9)
    assert np.allclose(new.measure(), old.measure(), atol=1e-9)


def test_single_axis_flight_matches_the_old_plant(vehicle, model):
    """Roll torques only: the old plant (the core's equations) and the rigid body coincide."""
    old = physics.Plant(vehicle, x0=x_air())
    new = adapter.RotorPlantAdapter(vehicle, x0=x_air())
    pinv = np.linalg.pinv(model.A)
    for k in range(300):
        w = np.array([model.weight * (1 + 0.05 * np.sin(0.02 * k)), 0.02 * np.sin(0.03 * k), 0.0, 0.0])
        u = pinv @ w
        old.step(u, DT)
        new.step(u, DT)
    assert abs(old.state[0]) > 0.05
    assert np.allclose(new.state, old.state, atol=1e-8)


def test_measurement_noise_is_the_old_plants(vehicle, model):
    cfg = PlantConfig(sensor_noise=SensorNoise(angle_rad=0.01, rate_radps=0.02, position_m=0.03))
    old = physics.Plant(vehicle, cfg, seed=4, x0=x_air())
    new = adapter.RotorPlantAdapter(vehicle, cfg, seed=4, x0=x_air())
    for _ in range(5):
        assert np.allclose(new.measure(), old.measure(), atol=1e-9)
        old.step(model.hover_thrust(), DT)
        new.step(model.hover_thrust(), DT)


def test_measure_is_the_state_on_the_matched_preset(vehicle, model):
    p = adapter.RotorPlantAdapter(vehicle, x0=x_air(psi=3.0))
    rng = np.random.default_rng(0)
    for _ in range(300):
        p.step(model.hover_thrust() + 0.2 * rng.standard_normal(6), DT)
    assert np.allclose(p.measure(), p.state[MEAS_IDX], atol=1e-12)


def test_sensor_delay_and_bias_reach_the_measurement(vehicle, model):
    from sim_bridge.plant.config import PlantSetup, SensorChannel, SensorsConfig

    base = load("plant", "realistic")
    sens = SensorsConfig(position=SensorChannel(bias=[0.0, 0.0, 0.03], delay_s=0.02),
                         attitude=SensorChannel(delay_s=0.02), gyro=SensorChannel(delay_s=0.02))
    setup = PlantSetup(base.preset.model_copy(update={"sensors": sens}), base.vehicle, None, None)
    p = adapter.RotorPlantAdapter(vehicle, x0=x_air(), preset=setup, seed=1)
    z = []
    for _ in range(50):
        z.append(p.state[10])
        p.step(model.hover_thrust() * 1.2, DT)
    # 20 ms delay: the height of two steps ago, biased 3 cm down (NED +0.03 m is 3 cm lower)
    assert p.measure()[8] == pytest.approx(z[-2] - 0.03, abs=1e-12)
    assert abs(z[-2] - p.state[10]) > 1e-3


def test_yaw_stays_continuous(vehicle, model):
    p = adapter.RotorPlantAdapter(vehicle, x0=x_air(psi=3.0))
    x = x_air(psi=3.0)
    x[5] = 2.0  # spinning at 2 rad/s: psi must pass pi without a jump
    p = adapter.RotorPlantAdapter(vehicle, x0=x)
    psi = []
    for _ in range(100):
        p.step(model.hover_thrust(), DT)
        psi.append(p.state[4])
    assert np.all(np.diff(psi) > 0) and psi[-1] > np.pi + 1.0


def test_fault_schedule_and_full_failure(vehicle):
    fs = adapter.FaultSchedule([FaultStep(t_s=1.0, theta=[0.1] * 6), FaultStep(t_s=2.0, theta=[0.2] * 6)], 6)
    assert np.allclose(fs(0.5), 0) and np.allclose(fs(1.0), 0.1) and np.allclose(fs(3.0), 0.2)
    fs.extra[2] = 1.0
    assert fs(3.0)[2] == 1.0 and fs.change_times() == [1.0, 2.0]
    with pytest.raises(ValueError, match="6 motors"):
        adapter.FaultSchedule([FaultStep(t_s=0.0, theta=[0.1] * 4)], 6)
    p = adapter.RotorPlantAdapter(vehicle, faults=adapter.FaultSchedule.constant(1.0, 6), x0=x_air(10.0))
    for _ in range(100):
        p.step(np.full(6, 8.0), DT)
    assert p.state[11] < -9.0 and np.allclose(p.theta, 1.0)


def test_symmetric_fault_needs_more_thrust(vehicle, model):
    p = adapter.RotorPlantAdapter(vehicle, faults=adapter.FaultSchedule.constant(0.5, 6), x0=x_air(10.0))
    for _ in range(100):
        p.step(model.hover_thrust() / 0.5, DT)
    assert abs(p.state[11]) < 1e-9


def test_sensor_faults_and_mask(vehicle):
    sf = [SensorFault(channel="phi", kind="spike", period_samples=5, beta=3, sigma=0.1),
          SensorFault(channel="z", kind="dropout", t_start_s=0.02)]
    p = adapter.RotorPlantAdapter(vehicle, sensor_faults=sf)
    ys, masks = [], []
    for _ in range(10):
        ys.append(p.measure())
        masks.append(p.last_anomaly_mask.copy())
        p.step(np.zeros(6), DT)
    ys = np.array(ys)
    assert np.allclose(ys[[0, 5], 0], 0.3) and np.allclose(ys[[1, 2, 3], 0], 0.0)
    assert np.isnan(ys[3:, 8]).all() and np.isfinite(ys[:2, 8]).all()
    assert masks[0][0] and not masks[1][0]


def test_ground_and_takeoff(vehicle):
    p = adapter.RotorPlantAdapter(vehicle)
    for _ in range(100):
        p.step(np.zeros(6), DT)
    assert p.on_ground and p.state[10] == 0.0
    for _ in range(100):
        p.step(np.full(6, 4.0), DT)
    assert not p.on_ground and p.state[10] > 0.5


def test_scenario_motor_lag_overrides_the_preset(vehicle, model):
    p = adapter.RotorPlantAdapter(vehicle, PlantConfig(motor_tau_s=0.05), x0=x_air())
    assert p.setup.vehicle.rotor.time_constant_s == 0.05
    assert adapter.RotorPlantAdapter(vehicle, PlantConfig(), x0=x_air()).setup.vehicle.rotor.time_constant_s == 0.0


def test_bad_input(vehicle):
    p = adapter.RotorPlantAdapter(vehicle)
    with pytest.raises(ValueError, match="6 finite"):
        p.step(np.array([1.0, np.nan, 1, 1, 1, 1]), DT)
    with pytest.raises(ValueError, match="12 finite"):
        adapter.RotorPlantAdapter(vehicle, x0=np.zeros(5))
    quad = vehicle.model_copy(update={"rotors": vehicle.rotors[:4]})
    with pytest.raises(ValueError, match="has 6"):
        adapter.RotorPlantAdapter(quad)
