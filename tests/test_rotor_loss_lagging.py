"""A whole rotor stops on a vehicle whose motors lag (the rotor-level plants): the onset isolator
for stopped rotors only, fed the thrusts that acted; the controller flown on the rotors left
(more moves, the lag predicted); no second declaration during the recovery."""
import math

import numpy as np
import pytest

from companion.assemble import detector_for, estimator_config, estimator_for
from companion.base.config import load
from companion.core.model import Model
from companion.core.nmpc import NMPC
from companion.core.pipeline import FTCPipeline
from companion.core.trajectories import make_trajectory
from companion.experiments.rotor_loss import fly_rotor_loss
from sim_bridge.plants import controller_vehicle, known_latency

#: the NMPC's second start far from the hover off (the default preset has it on)
NO_SECOND_START = {"multistart_rate_radps": None, "multistart_tilt_deg": None}


def _pipeline(plant, controller=None):
    scn = load("scenario", "motor_sweep_hover")
    vehicle = controller_vehicle(plant, load("vehicle", scn.vehicle))
    model = Model.from_config(vehicle)
    est, cfg = estimator_for("aekf", model, plant=plant)
    nmpc = NMPC(model, load("controller", controller or scn.controller))
    pipe = FTCPipeline(model, nmpc, make_trajectory(scn.reference), est, detector_for("none"),
                       r_nominal=np.array(cfg.r_diag))
    return model, pipe


def test_isolation_on_a_rotor_level_plant_is_for_stopped_rotors_only():
    iso = estimator_config("aekf", 0.01, plant="realistic").isolation
    base = load("estimator").isolation
    assert iso.enabled and iso.min_delta >= iso.stopped_theta and iso.threshold_nm >= base.stopped_threshold_nm
    assert estimator_config("aekf", 0.01, plant="paper").isolation == base  # the paper's settings


def test_the_controller_after_a_loss_predicts_the_lag_with_more_moves():
    model, pipe = _pipeline("realistic")
    nominal = pipe.nmpc
    tau = known_latency("realistic")[1]
    assert tau > 0 and nominal.motor_time_constant_s == 0.0  # the healthy flight: as configured
    x0 = np.zeros(12)
    x0[10] = 2.0
    pipe.reset(x0)
    pipe.declare_lost(1.0, [1])
    after = pipe.nmpc
    assert after is not nominal and after.cfg.horizon_nc == nominal.cfg.horizon_nc_rotor_lost
    assert after.motor_time_constant_s == pytest.approx(tau) and after.lost.tolist() == [False, True] + [False] * 4
    out = pipe.step(1.01, x0[[0, 1, 2, 3, 4, 5, 6, 8, 10]], budget_ms=math.inf)
    assert out.u[1] == model.u_min and np.all(np.isfinite(out.u))
    pipe.reset(x0)  # a new flight: the configured controller again, nothing lost
    assert pipe.nmpc is nominal and not pipe.lost.any() and not after.lost.any()
    _, paper = _pipeline("paper")
    assert paper._nmpc_rotor_lost is None  # the controller's own plant: the configured controller flies on
    _, matched = _pipeline("matched")  # a rotor-level plant whose motors do not lag: the moves, no lag
    lost = matched._nmpc_rotor_lost
    assert lost is not None and lost.cfg.horizon_nc == nominal.cfg.horizon_nc_rotor_lost
    assert lost.motor_time_constant_s == 0.0


@pytest.mark.parametrize("rotor, seed", [(6, 2000), (2, 2000)])
def test_a_stopped_rotor_in_the_matched_lemniscate_is_named_and_landed(rotor, seed):
    """Rotor 6 flipped with the configured single move after the loss (tilt 86 deg, spinning at
    2.7 rad/s); rotor 2, stopped mid-manoeuvre, was named as the pair 1+2 when three windows in a
    row sufficed for a pair (docs/rotor_loss.md)."""
    s = fly_rotor_loss({"reference": "lemniscate", "plant": "matched", "seed": seed, "rotors": [rotor]})["summary"]
    assert [m for _, m in s["declarations"]] == [rotor] and s["detection_s"] <= 0.3, s
    assert s["survived"] and s["landed_upright"] and s["max_hold_error_m"] < 1.0, s


@pytest.mark.parametrize("rotor, seed", [(2, 2002), (3, 2002)])
def test_a_stopped_rotor_on_the_realistic_plant_is_named_and_survived(rotor, seed):
    """The two hover flights that flipped with one held move (docs/rotor_loss.md)."""
    s = fly_rotor_loss({"reference": "hover", "plant": "realistic", "seed": seed, "rotors": [rotor]})["summary"]
    assert s["declarations"] and s["declarations"][0][1] == rotor and s["detection_s"] <= 0.3, s
    assert s["false_declarations"] == 0 and s["survived"] and s["landed_upright"], s
    assert s["max_hold_error_m"] < 1.0, s


def test_an_opposite_pair_keeps_the_configured_controller():
    """A pair lost: the configured single move, not the lagged several (which drove an altitude
    oscillation on the four rotors left, docs/rotor_loss.md); both rotors pinned."""
    model, pipe = _pipeline("realistic")
    nominal = pipe.nmpc
    x0 = np.zeros(12)
    x0[10] = 2.0
    pipe.reset(x0)
    pipe.declare_lost(1.0, [2, 3])
    assert pipe.nmpc is nominal and pipe.lost.tolist() == [False, False, True, True, False, False]
    out = pipe.step(1.01, x0[[0, 1, 2, 3, 4, 5, 6, 8, 10]], budget_ms=math.inf)
    assert out.u[2] == model.u_min and out.u[3] == model.u_min and np.all(np.isfinite(out.u))


@pytest.mark.parametrize("plant, pair, seed", [("realistic", (3, 4), 2000), ("matched", (3, 4), 2000)])
def test_a_stopped_pair_on_a_rotor_level_plant_is_named_and_landed(plant, pair, seed):
    """A pair moves no torque at equal thrusts: named from the course of its thrust difference
    (companion/core/isolation.py), both rotors, then held and landed upright. On the matched plant
    nothing damps yaw: its rate after the loss is what the body rates were at the loss
    (docs/rotor_loss.md), so this holds only from a calm hover (no excitation burst at start-up).
    Named within 0.7 s: the realistic one was named after 0.27 s before the estimator fused the
    measured vertical velocity, 0.65 s since (the worst of the nine realistic hover pairs; the
    matched one 0.21 s), with the yaw and the hold as before (docs/rotor_loss.md)."""
    s = fly_rotor_loss({"reference": "hover", "plant": plant, "seed": seed, "rotors": list(pair)})["summary"]
    named = sorted(m for _, m in s["declarations"])
    assert named == list(pair) and s["detection_s"] <= 0.7, s
    assert s["false_declarations"] == 0 and s["survived"] and s["landed_upright"], s
    assert s["max_yaw_excursion_rad"] <= 0.2 and s["max_hold_error_m"] < 1.0, s


def test_a_burst_in_the_estimators_start_up_ends_with_it_and_later_ones_run_their_length():
    """The estimator's start transient moves the fault estimate: the burst it triggers in the first
    startup_s after a reset ends at startup_s; the same move later is a full burst, and a reset
    starts over."""
    from companion.base.config import ExcitationConfig
    from companion.core.pipeline import Excitation

    cfg = ExcitationConfig(mode="on_change", amplitude_n=0.2, burst_amplitude_n=0.8, burst_s=4.0, startup_s=3.0)
    ex = Excitation(cfg, 6, 0.01)
    th = np.zeros(6)
    t0 = 100.0  # a live flight's clock does not start at 0
    for k in range(200):  # 2 s of a converging estimate, 0.1 per second
        ex(t0 + 0.01 * k, th + 0.001 * k)
    assert ex.burst_until == pytest.approx(t0 + 3.0), ex.burst_until
    assert np.abs(ex(t0 + 2.0, th + 0.2)).max() > 0.5  # bursting in the start-up
    for k in range(201, 400):  # still after it, then the estimate jumps at t0 + 3.5 s
        v = ex(t0 + 0.01 * k, th + (0.4 if k >= 350 else 0.2))
        if 310 <= k < 350:
            assert np.abs(v).max() <= 0.2 + 1e-12, (k, v)  # the start-up's burst is over
    # burst_s from the last window that shows the move (trigger_window_s 0.5 s)
    assert t0 + 3.5 + 4.0 - 1e-9 <= ex.burst_until <= t0 + 3.5 + 0.5 + 4.0, ex.burst_until
    ex.reset()
    assert not ex.bursting
    ex(t0 + 10.0, th)
    ex(t0 + 10.01, th + 0.5)
    assert ex.burst_until == pytest.approx(t0 + 13.0)


def test_a_vertical_drop_starts_a_burst_and_noise_does_not():
    """The vertical-drop trigger: the measured vertical velocity falling below the estimate's (a
    stopped pair: a third of the thrust gone, 3.3 m/s^2 down) starts a burst within a few steps;
    white noise at the configured scale, a NaN (no position sample) and a rise never do; off
    without ``drop_cusum``."""
    from companion.base.config import ExcitationConfig
    from companion.core.pipeline import Excitation

    cfg = ExcitationConfig(mode="on_change", amplitude_n=0.2, burst_amplitude_n=0.8, burst_s=4.0, startup_s=3.0,
                           drop_cusum=20.0, drop_std_mps=0.08, drop_slack=2.0)
    ex = Excitation(cfg, 6, 0.01)
    rng = np.random.default_rng(5)
    th = np.zeros(6)
    for k in range(6000):  # 60 s of healthy noise (and rises) after the start-up
        t = 10.0 + 0.01 * k
        ex(t, th)
        ex.observe_vz(t, float(0.08 * rng.standard_normal() + (0.5 if k % 997 < 30 else 0.0)), 0.0)
        ex.observe_vz(t, math.nan, 0.0)
    assert not ex.bursting and ex.n_drop_triggers == 0
    t_loss = 80.0
    fired = None
    for k in range(100):
        t = t_loss + 0.01 * k
        ex(t, th)
        vz = -3.3 * 0.01 * k + 0.08 * rng.standard_normal()
        if ex.observe_vz(t, vz, 0.0):
            fired = t
            break
    assert fired is not None and fired - t_loss <= 0.2, fired
    assert ex.burst_until == pytest.approx(fired + 4.0) and np.abs(ex(fired + 1.0, th)).max() > 0.5
    off = Excitation(cfg.model_copy(update={"drop_cusum": None}), 6, 0.01)
    assert not any(off.observe_vz(1.0 + 0.01 * k, -1.0, 0.0) for k in range(100))


def test_the_drop_evidence_for_the_pair_test_lasts_its_memory():
    """Excitation.drop_seen: the vertical-drop sum at or above its evidence level (or the trigger
    firing) is evidence for pair_drop_memory_s; healthy noise is not; with no measured vertical
    velocity in that time (none, or only NaN) there is no evidence either way and the test is open."""
    from companion.base.config import ExcitationConfig
    from companion.core.pipeline import Excitation

    cfg = ExcitationConfig(mode="on_change", amplitude_n=0.2, burst_amplitude_n=0.8, burst_s=4.0, startup_s=3.0,
                           drop_cusum=20.0, drop_std_mps=0.05, drop_slack=2.0)
    ex = Excitation(cfg, 6, 0.01)
    ex.evidence_level = 6.0
    assert ex.drop_seen(0.0, 1.0)  # nothing measured yet
    rng = np.random.default_rng(3)
    for k in range(3000):  # 30 s of healthy noise
        t = 10.0 + 0.01 * k
        ex.observe_vz(t, float(0.05 * rng.standard_normal()), 0.0)
        assert not ex.drop_seen(t, 1.0), f"healthy noise taken for a drop at {t:.2f} s (sum {ex.drop_sum:.1f})"
    t_loss = 40.0
    for k in range(30):  # a third of the thrust gone: 3.3 m/s^2 down
        ex.observe_vz(t_loss + 0.01 * k, -3.3 * 0.01 * k, 0.0)
    t = t_loss + 0.29
    assert ex.drop_seen(t, 1.0) and ex.drop_high_t > t_loss
    # it lasts the memory, then only while the sum stays high
    for k in range(1, 150):
        ex.observe_vz(t + 0.01 * k, 0.0, 0.0)
    assert not ex.drop_seen(t + 1.49, 1.0)
    assert ex.drop_seen(t + 3.0, 1.0)  # no vertical velocity for over a second: no evidence either way
    for k in range(100):
        ex.observe_vz(t + 3.0 + 0.01 * k, math.nan, 0.0)
    assert ex.drop_seen(t + 4.0, 1.0)


def test_the_default_flies_two_moves_that_predict_the_lag_after_the_start_on_a_lagging_vehicle():
    assert _pipeline("realistic", "one_move")[1]._nmpc_lagging is None  # the configured NMPC throughout
    model, pipe = _pipeline("realistic")
    nominal, c = pipe.nmpc, pipe.nmpc.cfg
    x0 = np.zeros(12)
    x0[10] = 2.0
    y = x0[[0, 1, 2, 3, 4, 5, 6, 8, 10]]
    pipe.reset(x0)
    tilt = math.radians(c.start_tilt_max_deg)
    for k in range(int(round(c.lagging_start_s / model.dt))):  # the start: the configured NMPC
        pipe.step(k * model.dt, y, budget_ms=math.inf)
        assert pipe.nmpc is nominal, f"switched at step {k}"
        # with the start's tilt bound, in the data block its solver reads too
        assert nominal.sb[0] == nominal.sb[1] == tilt and np.array_equal(nominal._capi.v["sb"], nominal.sb)
    out = pipe.step(c.lagging_start_s, y, budget_ms=math.inf)
    lag = pipe.nmpc
    # after the start the configured NMPC has its own bound again (it flies an opposite pair lost)
    assert nominal.sb[0] == math.radians(c.roll_max_deg) and nominal.sb[1] == math.radians(c.pitch_max_deg)
    assert np.array_equal(nominal._capi.v["sb"], nominal.sb)
    assert lag is not nominal and lag.cfg.horizon_nc == c.horizon_nc_lagging == 2
    assert lag.cfg.r_rate == c.r_rate_lagging == 0.3 and nominal.cfg.r_rate == 0.1  # the first move's chatter
    assert lag.motor_time_constant_s == pytest.approx(known_latency("realistic")[1])
    assert out.result.zeta.shape == (2 * model.n_motors,) and np.all(np.isfinite(out.u))
    pipe.declare_lost(2.0, [4, 5])  # an opposite pair: the configured single move, on four rotors
    assert pipe.nmpc is nominal and nominal.lost.tolist() == [False] * 4 + [True, True]
    pipe.reset(x0)  # a new flight starts on the configured NMPC, nothing lost anywhere
    assert pipe.nmpc is nominal and not nominal.lost.any() and not lag.lost.any()
    pipe.step(0.0, y, budget_ms=math.inf)
    pipe.step(c.lagging_start_s, y, budget_ms=math.inf)
    pipe.declare_lost(c.lagging_start_s, [1])  # one rotor: the rotor-loss NMPC, as before
    assert pipe.nmpc is pipe._nmpc_rotor_lost
    _, paper = _pipeline("paper")  # the controller's own plant (no lag): the configured NMPC
    assert paper._nmpc_lagging is None


@pytest.mark.parametrize("seed", [2111, 2134])
def test_the_realistic_figure_eight_start_holds_with_the_start_tilt_bound(seed):
    """Healthy realistic lemniscates (AEKF + ESN, in-process) that flipped 0.5-0.6 s after the
    start with the configured 50 deg tilt bound throughout: with the start's 25 deg they fly."""
    from companion.experiments.flight import fly

    scn = load("scenario", "fault_sweep").model_copy(update={"duration_s": 3.0})
    r = fly(scn, estimator="aekf", anomaly="esn", seed=seed, plant="realistic")
    assert not r.summary["crashed"], f"seed {seed}: flipped at {r.summary['duration_s']:.2f} s"
    assert r.summary["max_tilt_deg"] < 60.0, f"seed {seed}: tilted to {r.summary['max_tilt_deg']:.1f} deg"
    # (without the NMPC's second start far from the hover: with it these flights fly at 50 deg too)
    wide = load("controller", scn.controller).model_copy(update={"start_tilt_max_deg": None, **NO_SECOND_START})
    r = fly(scn, wide, estimator="aekf", anomaly="esn", seed=seed, plant="realistic")
    assert r.summary["crashed"], f"seed {seed} no longer flips with 50 deg: the test above proves nothing"


def test_with_rates_output_the_single_move_flies_throughout():
    """With --output rates the autopilot's rate loop steers the attitude: no lagging NMPC."""
    from companion.app.session import controller_for_output

    c = load("controller", "default")
    assert c.horizon_nc_lagging == 2
    assert controller_for_output(c, "rates").horizon_nc_lagging == c.horizon_nc
    assert controller_for_output(c, "motors") == c


@pytest.mark.parametrize("seed", [1000, 1002])
def test_a_weak_motor_that_tipped_one_held_move_over_is_held_by_two_moves_that_predict_the_lag(seed):
    """Hover, motor 1 at 0.3 from 5 s (the realistic plant, in-process): with a single held move
    (preset one_move) the roll grows while the estimates spread and the vehicle flips; with the
    default's two moves it is held. (Motor 2 at 0.3 flipped the single move too until the
    estimator's covariance resetting, which holds that one.)"""
    from types import SimpleNamespace

    from companion.experiments.flight import fly
    from sim_bridge.plant.faults import FaultSchedule

    scn = load("scenario", "motor_sweep_hover").model_copy(update={"duration_s": 9.0})
    # (the single move without the NMPC's second start far from the hover, which holds these two too)
    one, two = load("controller", "one_move").model_copy(update=NO_SECOND_START), load("controller", scn.controller)
    tilts = {}
    for name, ctrl in (("one move", one), ("two moves", two)):
        r = fly(scn, controller=ctrl, estimator="aekf", anomaly="esn", seed=seed, plant="realistic",
                faults=FaultSchedule([SimpleNamespace(t_s=5.0, theta=[0.3, 0.0, 0.0, 0.0, 0.0, 0.0])], 6))
        x = r.arrays["x"]
        tilts[name] = (len(x) / 100, float(np.degrees(np.max(np.abs(x[:, [0, 2]])))), r.summary["crashed"])
    assert tilts["one move"][2], f"the single move held it: {tilts}"
    assert not tilts["two moves"][2] and tilts["two moves"][1] < 45.0, f"(flight s, max tilt deg, flipped): {tilts}"
