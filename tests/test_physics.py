"""The plant: RK4 against the model, ground contact, fault schedules, seeded noise, sensor faults."""
import numpy as np
import pytest

from companion.base.config import FaultStep, PlantConfig, SensorFault, SensorNoise
from sim_bridge.physics import FaultSchedule, Plant


def test_rests_on_ground(vehicle):
    p = Plant(vehicle)
    for _ in range(100):
        p.step(np.zeros(6), 0.01)
    assert p.state[10] == 0.0 and p.on_ground


def test_slides_and_stops_on_ground(vehicle):
    x0 = np.zeros(12)
    x0[7] = 2.0
    p = Plant(vehicle, PlantConfig(ground_friction=0.5), x0=x0)
    for _ in range(20):
        p.step(np.zeros(6), 0.01)
    assert 0.0 < p.state[7] < 2.0 and p.state[6] > 0.2
    for _ in range(500):
        p.step(np.zeros(6), 0.01)
    assert p.state[7] == 0.0


def test_matches_model_for_one_step(vehicle, model, rng):
    x0 = rng.normal(0, 0.2, 12)
    x0[10] = 5.0
    u = rng.uniform(2, 3, 6)
    p = Plant(vehicle, PlantConfig(substeps=10), x0=x0)
    p.step(u, 0.01)
    # the model is forward Euler, the plant RK4: they agree to O(dt^2) per step
    assert np.allclose(p.state, model.step(x0, u), atol=0.5 * 0.01 ** 2 * 20)
    assert np.allclose(p.state[[1, 3, 5, 7, 9, 11]], model.step(x0, u)[[1, 3, 5, 7, 9, 11]], atol=2e-4)


def test_fault_schedule(vehicle):
    fs = FaultSchedule([FaultStep(t_s=1.0, theta=[0.1] * 6), FaultStep(t_s=2.0, theta=[0.2] * 6)], 6)
    assert np.allclose(fs(0.5), 0) and np.allclose(fs(1.0), 0.1) and np.allclose(fs(3.0), 0.2)
    fs.extra[2] = 1.0
    assert fs(3.0)[2] == 1.0
    with pytest.raises(ValueError, match="6 motors"):
        FaultSchedule([FaultStep(t_s=0.0, theta=[0.1] * 4)], 6)


def test_full_failure_falls(vehicle):
    x0 = np.zeros(12)
    x0[10] = 10.0
    p = Plant(vehicle, faults=FaultSchedule.constant(1.0, 6), x0=x0)
    for _ in range(100):
        p.step(np.full(6, 8.0), 0.01)
    assert p.state[11] < -9.0


def test_noise_is_seeded(vehicle):
    cfg = PlantConfig(sensor_noise=SensorNoise(angle_rad=0.01, position_m=0.02))
    a = Plant(vehicle, cfg, seed=3).measure()
    b = Plant(vehicle, cfg, seed=3).measure()
    c = Plant(vehicle, cfg, seed=4).measure()
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_sensor_faults(vehicle):
    sf = [SensorFault(channel="phi", kind="spike", period_samples=5, beta=3, sigma=0.1),
          SensorFault(channel="z", kind="dropout", t_start_s=0.02)]
    p = Plant(vehicle, sensor_faults=sf)
    ys, masks = [], []
    for _ in range(10):
        ys.append(p.measure())
        masks.append(p.last_anomaly_mask.copy())
        p.step(np.zeros(6), 0.01)
    ys = np.array(ys)
    assert np.allclose(ys[[0, 5], 0], 0.3) and np.allclose(ys[[1, 2, 3], 0], 0.0)
    assert np.isnan(ys[3:, 8]).all() and np.isfinite(ys[:2, 8]).all()
    assert masks[0][0] and not masks[1][0]


def test_rejects_non_finite_command(vehicle):
    p = Plant(vehicle)
    with pytest.raises(ValueError, match="finite"):
        p.step(np.array([1, 2, np.nan, 1, 1, 1.0]), 0.01)
