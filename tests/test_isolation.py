"""Single-motor isolation at fault onset: the hypothesis bank names the motor and its loss from the
roll and pitch torque the model does not explain, and keeps quiet on what is not one motor."""
from pathlib import Path

import numpy as np
import pytest

from companion.base.config import FaultStep, load, PlantConfig, SensorNoise
from companion.core.estimation import IsolationConfig
from companion.core.isolation import OnsetIsolator
from companion.core.model import MEAS_IDX, Model
from sim_bridge.physics import FaultSchedule, Plant

CFG = IsolationConfig(enabled=True, warmup_s=0.0)


def _run(vehicle, model, theta, noise=0.0, seed=0, steps=40, t_fault=0.1, cfg=CFG):
    """Open loop at the hover trim from 50 m up (nothing to crash into): the isolator's first
    detection and the step it came at."""
    sn = SensorNoise(angle_rad=noise * 0.3, rate_radps=noise, position_m=noise)
    x0 = np.zeros(12)
    x0[10] = 50.0
    plant = Plant(vehicle, PlantConfig(sensor_noise=sn), FaultSchedule([FaultStep(t_s=t_fault, theta=list(theta))], 6),
                  seed=seed, x0=x0)
    iso = OnsetIsolator(model, cfg)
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


def test_alerts_say_when_the_faults_leave_no_hover(model, ctrl_default):
    """The pipeline reports a fault estimate outside [0, 1] and faults past what the vehicle can fly
    (0.7 on every motor: 6 x 8 x 0.3 = 14.4 N < m g); one lost rotor still hovers on the others."""
    
    from companion.core.nmpc import NMPC
    from companion.core.pipeline import FTCPipeline
    from companion.core.trajectories import Hover
    from companion.base.config import HoverRef

    pipe = FTCPipeline(model, NMPC(model, load("controller", "default")), Hover(HoverRef(type="hover")))
    x = np.zeros(12)
    x[10] = 1.0
    pipe.reset(x)
    assert pipe.step(0.0, x_true=x, theta_true=np.zeros(6)).alerts == ()
    out = pipe.step(0.01, x_true=x, theta_true=np.full(6, 0.7))
    assert "no_hover_margin" in out.alerts
    assert np.all(np.isfinite(out.u)) and np.all((out.u >= 0) & (out.u <= 8))
    # a stopped rotor (the true fault) is declared lost at once: it still hovers on the others
    assert pipe.step(0.02, x_true=x, theta_true=np.array([1.0, 0, 0, 0, 0, 0])).alerts == ("rotor_lost",)
    out = pipe.step(0.03, x_true=x, theta_true=np.full(6, np.nan))
    assert "theta_nonfinite" in out.alerts and np.all(np.isfinite(out.u))
    assert set(FTCPipeline.ALERTS) >= {"theta_out_of_range", "theta_nonfinite", "no_hover_margin", "rotor_lost"}


def _run_pair(vehicle, model, theta, noise=0.01, seed=0, steps=60, t_fault=0.1, cfg=None, estimate=None,
              pairs=True):
    """Open loop from 50 m up with the commands a controller and its excitation give (the hover
    trim plus a seeded 0.5 N per motor and step): a stopped pair shows only in the course of its
    two thrusts' difference, so the commands must move (at the bare trim nothing can name a pair)."""
    sn = SensorNoise(angle_rad=noise * 0.3, rate_radps=noise, position_m=noise)
    x0 = np.zeros(12)
    x0[10] = 50.0
    plant = Plant(vehicle, PlantConfig(sensor_noise=sn), FaultSchedule([FaultStep(t_s=t_fault, theta=list(theta))], 6),
                  seed=seed, x0=x0)
    # the settings the pair test flies with: stopped rotors only (the rotor-level plants), no hold-off
    cfg = cfg or CFG.stopped_only().model_copy(update={"warmup_s": 0.0})
    iso = OnsetIsolator(model, cfg, rate_sigma=(max(noise, 1e-3),) * 2)
    rng = np.random.default_rng(seed + 100)
    x_prev = plant.state.copy()
    for k in range(steps):
        u = model.hover_thrust() + rng.uniform(-0.5, 0.5, 6)
        plant.step(u, model.dt)
        det = iso.step(plant.measure(), x_prev, u, np.zeros(6) if estimate is None else estimate(k), pairs=pairs)
        x_prev = plant.state.copy()
        if det is not None:
            return det, k
    return None, steps


@pytest.mark.parametrize("pair", [(0, 1), (2, 3), (4, 5)])
@pytest.mark.parametrize("seed", [0, 1])
def test_a_stopped_opposite_pair_is_named_from_its_thrust_difference(vehicle, model, pair, seed):
    theta = np.zeros(6)
    theta[list(pair)] = 1.0
    det, k = _run_pair(vehicle, model, theta, seed=seed)
    assert det is not None, f"no isolation within 0.5 s of rotors {pair[0] + 1} and {pair[1] + 1} stopping"
    assert det.partner is not None, f"a single rotor named for a stopped pair: {det}"
    assert {det.motor, det.partner} == set(pair), f"named {det.motor + 1}+{det.partner + 1}: {det}"
    assert det.theta_after == 1.0
    assert (k + 1) * model.dt - 0.1 <= 0.2, f"named {(k + 1) * model.dt - 0.1:.2f} s after the onset"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_no_pair_for_a_single_rotor_a_weak_one_or_none(vehicle, model, seed):
    """A stopped single rotor, a 0.3 loss on one, a healthy vehicle: never a pair. (The
    isolator's first detection is checked; a single rotor may be named, or nothing.)"""
    for theta in (np.array([1.0, 0, 0, 0, 0, 0]), np.array([0, 0, 0.3, 0, 0, 0]), np.zeros(6)):
        det, _ = _run_pair(vehicle, model, theta, seed=seed)
        assert det is None or det.partner is None, f"a pair named for theta {theta}: {det}"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_no_pair_for_a_uniform_loss(vehicle, model, seed):
    """Fig. 3's symmetric fault: every rotor loses the same share, which leaves that share of
    the commanded torque unexplained; a pair's pattern fits it too, the uniform loss better."""
    for level in (0.4, 0.5, 0.6):
        det, _ = _run_pair(vehicle, model, np.full(6, level), seed=seed)
        assert det is None or det.partner is None, f"a pair named for a uniform loss of {level}: {det}"


def test_pairs_are_the_opposite_counter_rotating_rotors(model):
    """Hexa X: 1+2, 3+4, 5+6 (0-based here); a quad X's opposite rotors spin the same way: none."""
    from companion.core.model import Model

    assert model.opposite_pairs() == ((0, 1), (2, 3), (4, 5))
    quad = Model.from_config(load("vehicle", "vehicles/px4_sih_quad"))
    assert quad.n_motors == 4 and quad.opposite_pairs() == ()
    assert OnsetIsolator(quad, CFG.model_copy(update={"pairs": True})).pairs == ()


def test_the_pair_test_waits_while_the_estimates_uniform_part_rises(vehicle, model):
    """While the adaptive law is still learning a large uniform loss (every rotor's estimate rising
    together) the pair test waits; one rotor's estimate rising (a single loss being learned) does
    not hold it. A stopped pair 3+4, the estimate handed to the isolator rising by 0.01 a step."""
    theta = np.zeros(6)
    theta[[2, 3]] = 1.0
    uniform = lambda k: np.full(6, min(0.3, 0.01 * k))  # noqa: E731
    one = lambda k: np.array([min(0.3, 0.01 * k), 0, 0, 0, 0, 0])  # noqa: E731
    cfg = CFG.stopped_only().model_copy(update={"warmup_s": 0.0})
    assert cfg.pair_quiet_s == 0.5 and cfg.pair_quiet_rise == 0.1
    det, k = _run_pair(vehicle, model, theta, estimate=uniform, cfg=cfg)
    assert det is None, f"a pair named {k * model.dt:.2f} s in, the estimate's floor rising: {det}"
    # the same flight with the wait off names it (so it is the wait that held it)
    det, k = _run_pair(vehicle, model, theta, estimate=uniform, cfg=cfg.model_copy(update={"pair_quiet_s": 0.0}))
    assert det is not None and det.partner is not None, f"without the wait: {det}"
    det, k = _run_pair(vehicle, model, theta, estimate=one, cfg=cfg)
    assert det is not None and {det.motor, det.partner} == {2, 3}, f"one rotor's estimate rising held the test: {det}"


def test_no_pair_is_tested_without_its_lost_thrust(vehicle, model):
    """The caller says whether a pair's lost thrust shows (the vertical-drop evidence,
    ``pair_drop_cusum``): without it no pair is named, the same stopped pair 3+4 that is named
    with it (the single-rotor test still runs: it may name a rotor, never a pair)."""
    theta = np.zeros(6)
    theta[[2, 3]] = 1.0
    det, k = _run_pair(vehicle, model, theta, pairs=False)
    assert det is None or det.partner is None, f"a pair named without the evidence of its lost thrust: {det}"
    det, k = _run_pair(vehicle, model, theta, pairs=True)
    assert det is not None and {det.motor, det.partner} == {2, 3}, f"with it: {det}"


STOPPED_ONLY = CFG.stopped_only().model_copy(update={"warmup_s": 0.0})


def test_a_stopped_rotor_is_still_named_with_the_stopped_only_gates(vehicle, model):
    """The gates of the stopped-only settings (``spinup_thrust_n``, ``max_rate_radps``) leave a
    rotor that stops at the hover to be named, as fast as without them."""
    theta = np.zeros(6)
    theta[2] = 1.0
    det, k = _run(vehicle, model, theta, noise=0.01, cfg=STOPPED_ONLY)
    assert det is not None and det.motor == 2 and det.theta_after >= 0.75, det
    det0, k0 = _run(vehicle, model, theta, noise=0.01,
                    cfg=STOPPED_ONLY.model_copy(update={"spinup_thrust_n": 0.0, "max_rate_radps": None}))
    assert (det0.motor, k0) == (det.motor, k), (det0, k0, det, k)
    # the settings for stopped rotors only (rotor-level plants, the real-time clock) carry the gates
    so = IsolationConfig().stopped_only()
    assert IsolationConfig().spinup_thrust_n == 0.0 and IsolationConfig().max_rate_radps is None
    assert so.spinup_thrust_n == 1.0 and so.max_rate_radps == 3.0


def test_no_rotor_is_named_in_a_tumble(model):
    """Open loop on the realistic plant, rotors 5 and 6 at 8 N, then rotor 5 commanded to 0: the
    vehicle tumbles, and what the isolator's model leaves out at 6-8 rad/s was read as a healthy
    rotor stopped (the realistic plant's rotor-level dynamics, not the model's). With
    ``max_rate_radps`` (the stopped-only settings: 3 rad/s) no window of such rates is tested."""
    from sim_bridge.plants import controller_vehicle, make_plant

    veh = controller_vehicle("realistic", load("vehicle"))
    hover = model.hover_thrust()

    def course(k):
        u = hover.copy()
        u[4:] = 8.0
        if k >= 20:
            u[4] = 0.0
        return u

    def first_detection(cfg):
        x0 = np.zeros(12)
        x0[10] = 50.0
        plant = make_plant("realistic", veh, PlantConfig(), FaultSchedule([], 6), seed=0, x0=x0)
        iso = OnsetIsolator(model, cfg)
        a = 1.0 - np.exp(-model.dt / 0.03)  # the estimator's lag on thrust, then its 10 ms measurement delay
        u_eff = course(0)
        u_seen = u_eff.copy()
        x_prev = plant.state.copy()
        for k in range(60):
            cmd = course(k)
            plant.step(cmd, model.dt)
            u_seen, u_eff = u_eff.copy(), u_eff + a * (cmd - u_eff)
            det = iso.step(plant.measure(), x_prev, u_seen, np.full(6, 0.05), u_command=cmd)
            x_prev = plant.state.copy()
            if det is not None:
                return det, float(np.abs(x_prev[[1, 3, 5]]).max())
        return None, None

    det, rate = first_detection(STOPPED_ONLY.model_copy(update={"max_rate_radps": None}))
    assert det is not None and det.motor != 4 and rate > 3.0, (det, rate)  # the hazard: a healthy rotor named
    assert first_detection(STOPPED_ONLY) == (None, None)


def test_a_recovery_after_a_stall_names_no_healthy_rotor():
    """The isolator's inputs recorded in a live flight (realistic plant, real time, the companion
    stopped 0.3 s between a step's telemetry and its setpoint: tests/harness/stall_companion.py,
    simulator seed 11; tests/data/isolation/stall_recovery.npz, 70 steps): in the recovery rotor 1
    was commanded from 7.8 N to 0 and, 50 ms later, named stopped with a loss of 0.77 (it was
    healthy). Replayed through the live settings: without the gates it is named again; the
    rate gate alone names it two steps later; the 1 N floor alone, or both, name none."""
    from companion.assemble import estimator_config
    from companion.core.isolation import RATE_ROWS
    from sim_bridge.plants import controller_vehicle

    model = Model.from_config(controller_vehicle("realistic", load("vehicle")))
    ec = estimator_config("aekf", model.dt, "realistic")
    # the real-time clock's settings (companion.app.session: _isolation_off_grid), no hold-off
    live = ec.isolation.off_grid(ec.isolation.stopped_theta).model_copy(update={"warmup_s": 0.0})
    z = np.load(Path(__file__).parent / "data" / "isolation" / "stall_recovery.npz")

    def first(**update):
        iso = OnsetIsolator(model, live.model_copy(update=update), np.sqrt(np.array(ec.r_diag)[list(RATE_ROWS)]))
        for j in range(len(z["y"])):
            det = iso.step(z["y"][j], z["x_prev"][j], z["u"][j], z["theta"][j], u_command=z["cmd"][j])
            if det is not None:
                return j, det.motor
        return None

    assert first(spinup_thrust_n=0.0, max_rate_radps=None) == (45, 0)
    assert first(spinup_thrust_n=0.0) == (47, 0)
    assert first(max_rate_radps=None) is None
    assert first() is None


def test_a_partial_change_on_several_rotors_names_no_pair():
    """The isolator's and the vertical-drop trigger's inputs recorded in Fig. 4 on the realistic plant
    (seed 2001, 68.5-71.5 s, the estimator's yaw torque on,
    tests/data/isolation/partial_change_pair.npz): at the 70 s change the losses rise by 0.05-0.10
    on four rotors at once, and the pair test, flown without its vertical evidence, named 1+2
    stopped at 70.78 s and the vehicle was lost. Replayed: without the evidence the same pair at the
    same step; with it (the drop sum never reaches pair_drop_cusum there) none."""
    from companion.assemble import estimator_config
    from companion.core.isolation import RATE_ROWS
    from companion.core.pipeline import Excitation
    from sim_bridge.plants import controller_vehicle

    model = Model.from_config(controller_vehicle("realistic", load("vehicle")))
    ec = estimator_config("aekf", model.dt, "realistic")
    cfg = ec.isolation.model_copy(update={"warmup_s": 0.0})  # the rotor-level plants' settings, no hold-off
    assert cfg.pairs and cfg.pair_drop_cusum == 6.0
    z = np.load(Path(__file__).parent / "data" / "isolation" / "partial_change_pair.npz")

    def first(evidence: bool):
        iso = OnsetIsolator(model, cfg, np.sqrt(np.array(ec.r_diag)[list(RATE_ROWS)]))
        ex = Excitation(load("controller").excitation, model.n_motors, model.dt)
        ex.evidence_level = cfg.pair_drop_cusum
        peak = 0.0
        for j in range(len(z["t"])):
            t = float(z["t"][j])
            ex.observe_vz(t, float(z["vz"][j]), float(z["vz_prior"][j]))
            peak = max(peak, ex.drop_sum)
            det = iso.step(z["y"][j], z["x_prev"][j], z["u"][j], z["theta"][j], u_command=z["cmd"][j],
                           pairs=not evidence or ex.drop_seen(t, cfg.pair_drop_memory_s))
            if det is not None:
                return round(t, 2), det.motor, det.partner
        assert peak < cfg.pair_drop_cusum, peak
        return None

    assert first(evidence=False) == (70.78, 0, 1)
    assert first(evidence=True) is None
