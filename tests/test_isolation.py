"""Single-motor isolation at fault onset: the hypothesis bank names the motor and its loss from the
roll and pitch torque the model does not explain, and keeps quiet on what is not one motor."""
import numpy as np
import pytest

from companion.config import FaultStep, PlantConfig, SensorNoise
from companion.core.estimation import IsolationConfig
from companion.core.isolation import OnsetIsolator
from companion.core.model import MEAS_IDX
from sim_bridge.physics import FaultSchedule, Plant

CFG = IsolationConfig(enabled=True, warmup_s=0.0)


def _run(vehicle, model, theta, noise=0.0, seed=0, steps=40, t_fault=0.1):
    """Open loop at the hover trim from 50 m up (nothing to crash into): the isolator's first
    detection and the step it came at."""
    sn = SensorNoise(angle_rad=noise * 0.3, rate_radps=noise, position_m=noise)
    x0 = np.zeros(12)
    x0[10] = 50.0
    plant = Plant(vehicle, PlantConfig(sensor_noise=sn), FaultSchedule([FaultStep(t_s=t_fault, theta=list(theta))], 6),
                  seed=seed, x0=x0)
    iso = OnsetIsolator(model, CFG)
    u = model.hover_thrust()
    x_prev = plant.state.copy()
    for k in range(steps):
        plant.step(u, model.dt)
        y = plant.measure()
        det = iso.step(y, x_prev, u, np.zeros(6))
        x_prev = plant.state.copy()  # the estimate the next step starts from (here: the truth)
        if det is not None:
            return det, k
    return None, steps


@pytest.mark.parametrize("motor", range(6))
def test_each_motor_is_isolated_with_its_loss(vehicle, model, motor):
    theta = np.zeros(6)
    theta[motor] = 0.3
    det, k = _run(vehicle, model, theta, noise=0.01)
    assert det is not None, "no isolation within 0.4 s of a 0.3 loss"
    assert det.motor == motor, f"isolated motor {det.motor + 1}, the fault is on motor {motor + 1}: {det}"
    assert 0.05 <= det.theta_after <= 0.45, det
    assert (k + 1) * model.dt - 0.1 <= 0.15, f"isolated {(k + 1) * model.dt - 0.1:.2f} s after the onset"


def test_full_window_after_the_onset_gives_the_loss(vehicle, model):
    """With the whole window after the onset the fitted loss is the true one."""
    theta = np.array([0.0, 0.0, 0.0, 0.5, 0.0, 0.0])
    det, _ = _run(vehicle, model, theta, t_fault=0.0)
    assert det is not None and det.motor == 3
    assert det.theta_after == pytest.approx(0.5, abs=0.03), det


@pytest.mark.parametrize("theta", [np.full(6, 0.3),                       # symmetric: no torque at all
                                   np.zeros(6),                            # healthy, with noise
                                   np.array([0.3, 0, 0, 0, 0.3, 0])])      # between two bearings
def test_what_is_not_one_motor_is_not_isolated(vehicle, model, theta):
    det, _ = _run(vehicle, model, theta, noise=0.01, steps=60)
    assert det is None, f"isolated {det} for theta {theta}"


def test_gaps_and_non_finite_input_are_not_detections(model):
    iso = OnsetIsolator(model, CFG)
    y = np.full(9, np.nan)
    for _ in range(20):
        assert iso.step(y, np.zeros(12), model.hover_thrust(), np.zeros(6)) is None
    y = np.zeros(9)
    assert iso.step(y, np.full(12, np.nan), model.hover_thrust(), np.zeros(6)) is None
    assert iso.step(y, np.zeros(12), np.full(6, np.inf), np.zeros(6)) is None
    assert MEAS_IDX[1] == 1 and MEAS_IDX[3] == 3  # the rate rows the isolator reads
