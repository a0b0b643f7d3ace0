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


def _pipeline(plant):
    scn = load("scenario", "motor_sweep_hover")
    vehicle = controller_vehicle(plant, load("vehicle", scn.vehicle))
    model = Model.from_config(vehicle)
    est, cfg = estimator_for("aekf", model, plant=plant)
    pipe = FTCPipeline(model, NMPC(model, load("controller", scn.controller)), make_trajectory(scn.reference),
                       est, detector_for("none"), r_nominal=np.array(cfg.r_diag))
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
    assert paper._nmpc_rotor_lost is None  # no lag: the configured controller flies on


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
    (docs/rotor_loss.md), so this holds only from a calm hover (no excitation burst at start-up)."""
    s = fly_rotor_loss({"reference": "hover", "plant": plant, "seed": seed, "rotors": list(pair)})["summary"]
    named = sorted(m for _, m in s["declarations"])
    assert named == list(pair) and s["detection_s"] <= 0.3, s
    assert s["false_declarations"] == 0 and s["survived"] and s["landed_upright"], s
    assert s["max_yaw_excursion_rad"] <= 0.2 and s["max_hold_error_m"] < 1.0, s


def test_excitation_burst_is_held_off_after_a_reset_and_fires_after():
    """The estimator's start transient moves the fault estimate: no burst for it in the first
    trigger_holdoff_s after a reset; the same move later is a burst, and a reset starts over."""
    from companion.base.config import ExcitationConfig
    from companion.core.pipeline import Excitation

    cfg = ExcitationConfig(mode="on_change", amplitude_n=0.2, burst_amplitude_n=0.8, burst_s=4.0,
                           trigger_holdoff_s=3.0)
    ex = Excitation(cfg, 6, 0.01)
    th = np.zeros(6)
    t0 = 100.0  # a live flight's clock does not start at 0
    for k in range(200):  # 2 s of a converging estimate, 0.1 per second
        ex(t0 + 0.01 * k, th + 0.001 * k)
    assert not np.isfinite(ex.burst_until) and not ex.bursting
    for k in range(200, 400):  # the estimate jumps at t0 + 3.5 s
        ex(t0 + 0.01 * k, th + (0.2 if k >= 350 else 0.0))
    # burst_s from the last window that shows the move (trigger_window_s 0.5 s)
    assert t0 + 3.5 + 4.0 - 1e-9 <= ex.burst_until <= t0 + 3.5 + 0.5 + 4.0, ex.burst_until
    assert np.abs(ex(t0 + 3.6, th + 0.2)).max() > 0.5
    ex.reset()
    assert not ex.bursting
    ex(t0 + 10.0, th)
    ex(t0 + 10.01, th + 0.5)
    assert not ex.bursting
