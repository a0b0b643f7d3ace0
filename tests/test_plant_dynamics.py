"""The rotor-level plant's own behaviour: hover, ground, faults, motor lag, drag, sensors, battery,
wind (Dryden statistics, gust shapes) and determinism."""
import math

import numpy as np
import pytest

from companion.base.config import load
from sim_bridge.plant import RotorPlant
from sim_bridge.plant.config import (Gust, PlantPreset, PlantSetup, SensorChannel, SensorsConfig, Turbulence, WindConfig)
from sim_bridge.plant.wind import DrydenTurbulence, gust_value

DT = 0.01


def setup(vehicle="hexa_x_paper", **preset):
    v = load("vehicle_truth", vehicle)
    return PlantSetup(PlantPreset(name="t", vehicle=vehicle, **preset), v, None, None)


def airborne(plant, alt=10.0, **kw):
    plant.set_state(position_ned=(0.0, 0.0, -alt), **kw)
    return plant


# ----------------------------------------------------------------------------- hover
@pytest.mark.parametrize("vehicle", ["hexa_x_paper", "hexa_x", "quad_x"])
def test_hover_is_an_equilibrium(vehicle):
    pl = airborne(RotorPlant(setup(vehicle)))
    c = pl.hover_command()
    for _ in range(1000):
        pl.step(c, DT)
    assert np.abs(pl.position_ned - [0, 0, -10]).max() < 1e-9
    assert np.abs(pl.rates_frd).max() < 1e-12
    assert np.allclose(pl.specific_force_frd, [0, 0, -9.81], atol=1e-9)


def test_matched_thrust_is_linear_in_the_command():
    pl = RotorPlant(load("plant", "matched"))
    c = np.linspace(0, 1, 6)
    pl.set_state(position_ned=(0, 0, -5), rotor_speeds=pl.esc_speed(c))
    assert np.allclose(pl.rotor_thrusts(), 8.0 * c, atol=1e-12)
    assert np.allclose(pl.command_for_speeds(pl.esc_speed(c)), c)


def test_esc_thrust_model_factor_inverts():
    s = setup("hexa_x")
    v = s.vehicle.model_copy(update={"esc": s.vehicle.esc.model_copy(update={"thrust_model_factor": 0.6})})
    pl = RotorPlant(PlantSetup(s.preset, v, None, None))
    c = np.array([0.0, 0.1, 0.3, 0.5, 0.8, 1.0])
    F = v.rotor.thrust_coefficient_n_per_radps2 * pl.esc_speed(c) ** 2
    Fmax = v.rotor.thrust_coefficient_n_per_radps2 * v.rotor.speed_max_radps ** 2
    assert np.allclose(F, Fmax * (0.4 * c + 0.6 * c * c))
    assert np.allclose(pl.command_for_speeds(pl.esc_speed(c)), c)


# ----------------------------------------------------------------------------- ground
def test_rests_on_the_ground_upright():
    pl = RotorPlant(setup())
    pl.set_state(position_ned=(0, 0, -0.05), euler=(0.3, -0.2, 1.0), rates_frd=(1.0, 0.5, 0.2),
                 rotor_speeds=np.zeros(6))
    for _ in range(100):
        pl.step(np.zeros(6), DT)
    assert pl.on_ground and pl.position_ned[2] == 0.0 and pl.velocity_ned[2] == 0.0
    r, p, y = pl.euler
    assert abs(r) < 1e-12 and abs(p) < 1e-12 and abs(y) > 0.5  # level, heading kept
    assert np.allclose(pl.specific_force_frd, [0, 0, -9.81])


def test_slides_with_friction_and_stops():
    pl = RotorPlant(setup(ground_friction=0.5))
    pl.set_state(velocity_ned=(2.0, 0.0, 0.0))
    for _ in range(20):
        pl.step(np.zeros(6), DT)
    v = pl.velocity_ned[0]
    assert 0.0 < v < 2.0 and v == pytest.approx(2.0 - 0.5 * 9.81 * 0.2, abs=1e-9)
    for _ in range(100):
        pl.step(np.zeros(6), DT)
    assert pl.velocity_ned[0] == 0.0



@pytest.mark.parametrize("dt", [0.004, DT])
def test_the_accelerometer_sees_the_touchdown(dt):
    """A vehicle landing at 0.6 m/s stops through its gear, and the specific force it reports
    integrates to the velocity it lost: an autopilot's estimator that integrates the IMU (PX4's
    EKF2) stops where the vehicle stops instead of believing it still sinks."""
    from sim_bridge.plant.dynamics import GEAR_DECEL, rotation

    pl = RotorPlant(setup())
    pl.set_state(position_ned=(0, 0, -0.05), velocity_ned=(0.3, 0.0, 0.6), rotor_speeds=np.zeros(6))
    c = np.full(6, 0.2)  # lift below the weight: it lands and rests
    v_imu, g, peak = pl.velocity_ned.copy(), np.array([0.0, 0.0, 9.81]), 0.0
    for _ in range(int(0.5 / dt)):
        pl.step(c, dt)
        R = np.empty((3, 3))
        rotation(*pl.quaternion, R)
        a_ned = R @ pl.specific_force_frd + g
        v_imu += a_ned * dt
        peak = max(peak, float(np.linalg.norm(pl.specific_force_frd)))
    assert pl.on_ground and pl.velocity_ned[2] == 0.0 and pl.position_ned[2] == 0.0
    assert np.abs(v_imu - pl.velocity_ned).max() < 0.02, f"IMU-integrated velocity {v_imu}, truth {pl.velocity_ned}"
    assert 9.81 < peak < 9.81 + GEAR_DECEL + 5.0 < 16 * 9.81, f"peak specific force {peak:.1f} m/s^2"

def test_takes_off_with_enough_thrust():
    pl = RotorPlant(setup())
    for _ in range(100):
        pl.step(np.full(6, 0.5), DT)
    assert pl.position_ned[2] < -0.5 and not pl.on_ground


# ----------------------------------------------------------------------------- faults
def test_thrust_coefficient_fault_scales_thrust_at_every_command():
    pl = airborne(RotorPlant(setup()))
    pl.set_fault([0.5, 0, 0, 0, 0, 1.0], kind="thrust_coefficient")
    for c in (0.2, 0.9):
        pl.step(np.full(6, c), DT)
        F = pl.rotor_thrusts()
        assert F[0] == pytest.approx(0.5 * F[1]) and F[5] == 0.0 and F[1] == pytest.approx(8.0 * c)


def test_speed_limit_fault_bites_only_near_full_command():
    pl = airborne(RotorPlant(setup()))
    pl.set_fault([0.5, 0, 0, 0, 0, 1.0], kind="speed_limit")
    pl.step(np.full(6, 0.3), DT)  # below sqrt(0.5) of full speed: no effect on rotor 1
    F = pl.rotor_thrusts()
    assert F[0] == pytest.approx(F[1]) and F[5] == 0.0
    pl.step(np.full(6, 1.0), DT)
    F = pl.rotor_thrusts()
    assert F[0] == pytest.approx(0.5 * 8.0) and F[1] == pytest.approx(8.0)


def test_fault_input_is_checked():
    pl = RotorPlant(setup())
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        pl.set_fault([1.5] * 6)
    with pytest.raises(ValueError, match="fault kind"):
        pl.set_fault(0.1, kind="broken")
    with pytest.raises(ValueError, match="6 finite"):
        pl.step(np.full(5, 0.3), DT)
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        pl.step(np.full(6, 1.2), DT)
    with pytest.raises(ValueError, match=">= 0 rad/s"):
        pl.step_speeds(np.full(6, -10.0), DT)
    with pytest.raises(ValueError, match="dt must be"):
        pl.step(np.full(6, 0.3), 0.0)


# ----------------------------------------------------------------------------- motor lag
def test_motor_lag_is_first_order():
    s = setup("hexa_x")
    pl = RotorPlant(s)
    pl.set_state(position_ned=(0, 0, -50), rotor_speeds=np.full(6, 300.0))
    tau = s.vehicle.rotor.time_constant_s
    target = pl.esc_speed(np.full(6, 0.6))[0]
    n = int(round(tau / DT * 3))
    for _ in range(n):
        pl.step(np.full(6, 0.6), DT)
    expect = target + (300.0 - target) * math.exp(-n * DT / tau)
    assert pl.rotor_speeds[0] == pytest.approx(expect, rel=1e-5)


# ----------------------------------------------------------------------------- drag
def test_drag_opposes_airspeed_and_matches_its_formula():
    """Hovering in a steady 5 m/s north wind, the horizontal specific force is the rotor drag
    n k_d w (in-plane airspeed) plus the body drag c |v| v, both pushing with the wind."""
    s = setup("hexa_x", wind=WindConfig(mean_ned_mps=[5.0, 0.0, 0.0]))
    pl = RotorPlant(s)
    w = pl.hover_speeds()
    pl.set_state(position_ned=(0, 0, -20), rotor_speeds=w)
    pl.step_speeds(w, 1e-6)
    v = s.vehicle
    expect = (6 * v.rotor.drag_coefficient_n_per_radps_mps * w[0] * 5.0
              + v.body_drag.quadratic_n_per_mps2[0] * 25.0) / v.mass_kg
    assert pl.specific_force_frd[0] == pytest.approx(expect, rel=1e-4)
    assert abs(pl.specific_force_frd[1]) < 1e-9


def test_drift_with_the_wind():
    pl = airborne(RotorPlant(setup("hexa_x", wind=WindConfig(mean_ned_mps=[0.0, 3.0, 0.0]))))
    c = pl.hover_command()
    for _ in range(300):
        pl.step(c, DT)
    assert pl.velocity_ned[1] > 0.5


# ----------------------------------------------------------------------------- sensors
def test_sensor_delay_bias_and_noise():
    sens = SensorsConfig(position=SensorChannel(bias=[0.1, 0.0, 0.0], delay_s=0.02),
                         gyro=SensorChannel(noise_std=[0.01, 0.01, 0.01]))
    pl = RotorPlant(setup(sensors=sens), seed=1)
    pl.set_state(position_ned=(0, 0, -10), velocity_ned=(1.0, 0.0, 0.0))
    c = pl.hover_command()
    hist = [pl.position_ned]
    for _ in range(10):
        pl.step(c, DT)
        hist.append(pl.position_ned)
    y = pl.sense()
    assert np.allclose(y["position"], hist[-3] + [0.1, 0, 0], atol=1e-12)  # 2 steps old
    assert np.allclose(y["velocity"], pl.velocity_ned)
    g = np.array([pl.sense()["gyro"] for _ in range(2000)])
    assert g.std(axis=0) == pytest.approx([0.01] * 3, rel=0.1)


def test_realistic_sensors_report_a_biased_attitude():
    pl = airborne(RotorPlant(load("plant", "realistic"), seed=2))
    att = np.array([pl.sense()["attitude"] for _ in range(3000)])
    bias = load("plant", "realistic").preset.sensors.attitude.bias
    assert np.allclose(att.mean(axis=0), bias, atol=3e-4)


# ----------------------------------------------------------------------------- battery
def test_battery_sag_lowers_the_rotor_speed_over_a_flight():
    s = load("plant", "realistic")
    pre = s.preset.model_copy(update={"battery": True, "wind": WindConfig()})
    pl = airborne(RotorPlant(PlantSetup(pre, s.vehicle, None, None)), alt=500.0)
    c = pl.hover_command()
    scale0 = pl.speed_scale
    for _ in range(6000):  # one minute at the full-battery hover command
        pl.step(c, DT)
    assert pl.speed_scale < scale0 - 0.005 and pl.charge < 1.0
    assert pl.position_ned[2] > -490.0  # the same command no longer holds it: it sinks
    assert pl.esc_speed(np.ones(6))[0] < s.vehicle.rotor.speed_max_radps * scale0


# ----------------------------------------------------------------------------- wind
def autocorr(x, lag):
    x = x - x.mean()
    return float(np.dot(x[:-lag], x[lag:]) / (len(x) - lag) / x.var())


@pytest.mark.parametrize("dt", [0.02, 0.2])
def test_dryden_statistics(dt):
    """A long seeded sample has the spec's variances and the Dryden autocorrelations
    (u: exp(-tau/T); v, w: (1 - tau/2T) exp(-tau/T), T = L / V) at the spec's scale lengths, at a
    fine and at a coarse step (the discretisation is exact, so the step does not matter)."""
    t = Turbulence(w20_mps=6.0, altitude_m=3.048, advection_speed_mps=10.0)
    d = DrydenTurbulence(t, 0.0, np.random.default_rng(7))
    n = int(round(8000.0 / dt))
    x = np.array([d.step(dt) for _ in range(n)])
    p = d.params
    sig = np.array([p["sigma_u_mps"], p["sigma_v_mps"], p["sigma_w_mps"]])
    assert x.std(axis=0) == pytest.approx(sig, rel=0.06)
    T = np.array([p["L_u_m"], p["L_v_m"], p["L_w_m"]]) / p["V_mps"]
    for k in range(3):
        lag = max(1, int(round(T[k] / dt)))
        tau = lag * dt
        theory = math.exp(-tau / T[k]) if k == 0 else (1 - tau / (2 * T[k])) * math.exp(-tau / T[k])
        assert autocorr(x[:, k], lag) == pytest.approx(theory, abs=0.04)


def test_dryden_is_seeded():
    t = Turbulence(w20_mps=3.0, altitude_m=5.0, advection_speed_mps=3.0)
    a = [DrydenTurbulence(t, 0.0, np.random.default_rng(1)).step(0.01) for _ in range(3)]
    b = [DrydenTurbulence(t, 0.0, np.random.default_rng(1)).step(0.01) for _ in range(3)]
    c = DrydenTurbulence(t, 0.0, np.random.default_rng(2)).step(0.01)
    assert np.array_equal(a, b) and not np.array_equal(a[0], c)


def test_gust_shapes():
    pulse = Gust(t_start_s=1.0, duration_s=2.0, amplitude_ned_mps=[4.0, 0.0, -2.0])
    step = Gust(t_start_s=1.0, duration_s=2.0, amplitude_ned_mps=[4.0, 0.0, -2.0], shape="step")
    assert np.allclose(gust_value(pulse, 0.5), 0) and np.allclose(gust_value(pulse, 3.5), 0)
    assert np.allclose(gust_value(pulse, 2.0), [4.0, 0.0, -2.0])
    assert np.allclose(gust_value(pulse, 1.5), gust_value(pulse, 2.5))
    assert np.allclose(gust_value(pulse, 1.5), [2.0 * (1 - math.cos(math.pi / 2)), 0, -(1 - math.cos(math.pi / 2))])
    ts = np.linspace(1.0, 3.0, 50)
    v = np.array([gust_value(step, t)[0] for t in ts])
    assert np.all(np.diff(v) >= 0) and v[0] == 0.0 and v[-1] == pytest.approx(4.0)
    assert np.allclose(gust_value(step, 10.0), [4.0, 0.0, -2.0])
    assert gust_value(step, 2.0)[0] == pytest.approx(2.0)


def test_gust_in_the_plant():
    g = Gust(t_start_s=0.5, duration_s=1.0, amplitude_ned_mps=[0.0, 0.0, 0.0])
    s = setup("hexa_x", wind=WindConfig(gusts=[g.model_copy(update={"amplitude_ned_mps": [0.0, 5.0, 0.0]})]))
    pl = airborne(RotorPlant(s))
    c = pl.hover_command()
    winds = []
    for _ in range(200):
        pl.step(c, DT)
        winds.append(pl.wind_ned[1])
    assert max(winds) == pytest.approx(5.0, abs=0.01) and winds[0] == 0.0 and winds[-1] == 0.0
    assert pl.velocity_ned[1] > 0.05


# ----------------------------------------------------------------------------- determinism
def run(seed, n=300):
    pl = airborne(RotorPlant(load("plant", "realistic"), seed=seed))
    rng = np.random.default_rng(0)
    c0 = pl.hover_command()
    out = []
    for _ in range(n):
        pl.step(c0 + 0.01 * rng.standard_normal(6), DT)
        out.append(np.concatenate([pl.s, np.concatenate(list(pl.sense().values()))]))
    return np.array(out)


def test_same_seed_same_trajectory():
    a, b, c = run(5), run(5), run(6)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_turbulence_axes_in_ned():
    """In NED the vertical component has sigma_w and the horizontal ones sigma_u = sigma_v, all
    around the mean wind."""
    from sim_bridge.plant.wind import Wind

    cfg = WindConfig(mean_ned_mps=[0.0, 3.0, 0.0],
                     turbulence=Turbulence(w20_mps=3.0, altitude_m=3.048, advection_speed_mps=10.0))
    w = Wind(cfg, np.random.default_rng(3))
    xs = []
    for k in range(60000):
        xs.append(w.sample(k * 0.05))
        w.advance(0.05)
    xs = np.array(xs)
    p = w.turb.params
    assert xs.mean(axis=0) == pytest.approx([0.0, 3.0, 0.0], abs=0.05)
    assert xs.std(axis=0) == pytest.approx([p["sigma_v_mps"], p["sigma_u_mps"], p["sigma_w_mps"]], rel=0.08)
