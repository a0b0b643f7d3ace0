"""Impaired links between the companion and simulator processes, through the UDP
impairment proxy, on the real-time clock (lockstep would make the link's timing invisible to the
vehicle: the plant waits for each setpoint; benchmarks/link.py explains). RMSE: the companion's
summary.json rmse_mission_m (measured position vs reference over the mission)."""
import importlib.util
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
spec = importlib.util.spec_from_file_location("bench_link", REPO / "benchmarks" / "link.py")
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)


# every flight here is judged by wall time (its RMSE against the clean flight's, the backstop's 20 ms,
# an outage's seconds): `make test` runs them after the parallel part, one at a time. Measured with
# three workers on two cores on a slow day: the delayed link 1.8x the clean flight (held to 1.5x),
# the lossy one 2.4x (held to 2x), the lockstep backstop 834 of 884 rows found (held to 98 %).
pytestmark = pytest.mark.serial


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    return bench.fly_impaired(0.0, 0.0, scenario="app_lemniscate", duration_s=6, out_dir=tmp_path_factory.mktemp("clean"))


def test_lossy_jittery_link_keeps_flying(clean, tmp_path):
    """10 % loss both ways, then 10 % loss with 20 ms jitter on top (uniform +-20 ms, clipped at
    0): the companion flies the lemniscate to the end (no failsafe, no fallback) with the RMSE
    within 2x the clean link's. The jittered samples are fused at their own time
    stamps (docs/companion.md); figures from longer flights in docs/reliability.md."""
    assert clean["end"] == "COMPLETED", clean
    loss = bench.fly_impaired(0.10, 0.0, scenario="app_lemniscate", duration_s=6, out_dir=tmp_path / "loss")
    assert loss["end"] == "COMPLETED" and loss["fallbacks"] == 0, loss
    assert loss["rmse_mission_m"] <= 2.0 * clean["rmse_mission_m"], (loss["rmse_mission_m"], clean["rmse_mission_m"])
    assert sum(v["dropped_loss"] for k, v in loss["proxy"].items() if isinstance(v, dict) and "dropped_loss" in v) > 100
    jit = bench.fly_impaired(0.10, 20.0, scenario="app_lemniscate", duration_s=6, out_dir=tmp_path / "jitter")
    assert jit["end"] == "COMPLETED" and jit["fallbacks"] == 0, jit
    print(f"RMSE clean {clean['rmse_mission_m']:.3f}, 10 % loss {loss['rmse_mission_m']:.3f}, "
          f"+ 20 ms jitter {jit['rmse_mission_m']:.3f} m")
    assert jit["rmse_mission_m"] <= 2.0 * clean["rmse_mission_m"]
    assert jit["late_rows"] is not None and jit["fusion_lag_ms"] > 5.0  # the lag followed the jitter


def test_a_delayed_link_is_measured_and_planned_for(clean, tmp_path):
    """10 ms each way: the samples' stamps alone read a constant delay as a clock offset, so the
    companion measures it from TIMESYNC round trips (sim-bridge answers them, behind the proxy's
    delay) and plans from the autopilot's true now; with the command path's 10 ms given as
    ``motors.delay_ms`` the flight is within 1.5x the clean link's true RMSE (benchmarks/link.py:
    1.01-1.02x in 25 s flights, 1.22-1.26x before the round trips were measured)."""
    assert clean["end"] == "COMPLETED", clean
    assert clean["link_delay"]["answers"] > 20 and clean["link_delay"]["one_way_ms"] < 5.0, clean["link_delay"]
    d = bench.fly_impaired(0.0, 0.0, delay_ms=10.0, scenario="app_lemniscate", duration_s=6,
                           out_dir=tmp_path / "delay", motors_delay_ms=10.0)
    assert d["end"] == "COMPLETED" and d["fallbacks"] == 0, d
    assert 9.5 <= d["link_delay"]["one_way_ms"] <= 16.0, d["link_delay"]
    assert d["rmse_true_m"] <= 1.5 * clean["rmse_true_m"], (d["rmse_true_m"], clean["rmse_true_m"])


def test_lockstep_answers_each_state_once_when_its_telemetry_is_late(tmp_path):
    """Lockstep, 30 ms from the simulator to the companion (in order): each step's telemetry comes
    after the companion's 20 ms backstop, which answers the next state from the estimate's
    prediction; the late telemetry is then fused, not answered again. So every command acts on
    the plant at the step it was planned for (found in the simulator's ground truth at one lag).
    Before, each late ATTITUDE was answered too: each answer stepped the plant once more, and the
    commands acted up to 4 steps late (a quarter of them at the common lag)."""
    from sim_bridge.impair import Impairment

    r = bench.fly_impaired(0.0, 0.0, scenario="app_hover", duration_s=2, clock="lockstep", out_dir=tmp_path,
                           to_companion=Impairment(delay_ms=30.0))
    assert r["end"] == "COMPLETED" and r["fallbacks"] == 0, r
    assert r["timeout_ticks"] > 0.3 * r["ticks"], r  # the backstop answered most states
    ct = r["command_timing"]
    assert ct["found"] >= 0.98 * ct["rows"] and ct["at_mode"] >= 0.98, ct


def test_outage_beyond_stale_threshold_companion_failsafe(tmp_path):
    """A 0.8 s outage (> stale_s 0.1 s + hold_s 0.5 s, < link_lost_s 1 s and COM_OF_LOSS_T 1 s):
    the companion holds, then commands AUTO.LAND (delivered once the link is back), exit 21."""
    r = bench.fly_impaired(0.0, 0.0, scenario="app_hover", duration_s=8, outage=(2.0, 0.8), out_dir=tmp_path,
                           land_wait_s=15)
    assert r["exit_code"] == 21 and r["end"] == "FAILSAFE_STALE", r
    ev = r["events"]
    assert ev.index("stale") < ev.index("failsafe_stale") < ev.index("autopilot_mode")
    assert "AUTO.LAND" in r["sim_modes"] and r["sim_landed_disarmed"], r["sim_modes"]


def test_outage_beyond_com_of_loss_t_simulator_lands(tmp_path):
    """A 4 s outage: the companion goes stale, then link-lost (stops sending, exit 23); the
    simulator's own offboard-loss failsafe (COM_OF_LOSS_T 1 s) lands and disarms the vehicle."""
    # land_wait_s 60: see test_sigkill_leaves_a_readable_log (the simulator's Land can climb first)
    r = bench.fly_impaired(0.0, 0.0, scenario="app_hover", duration_s=8, outage=(2.0, 4.0), out_dir=tmp_path,
                           land_wait_s=60)
    assert r["exit_code"] == 23 and r["end"] == "LINK_LOST", r
    assert "stale" in r["events"] and "link_lost" in r["events"]
    modes = r["sim_modes"]
    # COM_OBL_RC_ACT 0 (PX4's default): Position, which without RC descends and lands
    assert modes[-1] == "POSCTL" and "OFFBOARD" in modes and r["sim_landed_disarmed"], modes
