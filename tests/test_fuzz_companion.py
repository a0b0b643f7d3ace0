"""Fuzz the companion's MAVLink input: a short seeded campaign of benchmarks/fuzz.py
--target companion: 20,000 datagrams (random bytes, truncated, bit-flipped, bad CRC, NaN / inf /
extreme telemetry impersonating the autopilot, unknown ids, floods) into the companion's port
during a lockstep hover flight. Zero crashes, zero hangs, no non-finite setpoint reached the
simulator (its --stats-json nonfinite_setpoints), the flight went on and completed, its setpoints
went to the simulator and each acted at the step it was planned for (the simulator's ground truth)."""
import importlib.util
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _bench():
    spec = importlib.util.spec_from_file_location("bench_fuzz", REPO / "benchmarks" / "fuzz.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _why(res: dict) -> str:
    """How the flight ended and the companion's own events of it (not the autopilot's texts): a
    failure here must say which failsafe or transition ended the flight."""
    import json
    lines = [f"end {res.get('end')} exit {res.get('companion_exit_code')} flight_continued "
             f"{res.get('flight_continued')} loop {res.get('loop')} measurement "
             f"{(res.get('companion') or {}).get('measurement')} logs {res.get('logs')}"]
    try:
        for raw in (Path(res["logs"]) / "companion" / "events.jsonl").read_text().splitlines():
            ev = json.loads(raw)
            if ev.get("event") not in ("autopilot_text", "motor_fault", "controller_alert"):
                lines.append(f"  t={ev.get('t')} {ev.get('event')}: {str(ev.get('text'))[:160]}")
    except (OSError, ValueError, KeyError) as err:
        lines.append(f"  (no companion events: {err})")
    return "\n".join(lines[:60])


def test_companion_survives_20k_fuzz_frames_in_a_lockstep_flight():
    # a hang here is a companion that stops for good; the benchmark's 2.5 s stall figure is a
    # wall-clock measure that a loaded 2-core machine can reach without anything being wrong.
    # The simulator waits 2 s (not its 0.05 s) before stepping on its own: a busy machine stalls
    # the companion longer than 0.05 s, and the plant's own steps would then take held commands,
    # which is the machine's load and not the companion's timing that the last check judges
    res = _bench().run_companion_campaign(20_000, seed=3, rate=5000.0, scenario="app_hover", clock="lockstep",
                                          log=lambda *a: None, hang_s=30.0, sim_fallback_s=2.0)
    assert res["frames_sent"] == 20_000 and res["all_frames_sent"], res
    assert res["crashes"] == 0 and res["hangs"] == 0, res
    assert res["nan_setpoints_seen"] == 0, res
    assert res["flight_continued"] and res["flight_completed"], _why(res)
    c = res["companion"]
    assert c["link"]["bad_frames"] > 1000 and c["link"].get("handler_errors", 0) == 0, c["link"]
    m = c["measurement"]
    assert m.get("nonfinite_attitude", 0) + m.get("nonfinite_position", 0) > 50, m
    assert c["fallbacks"] == 0 and res["rmse_mission_m"] < 0.3, res
    # the forged frames (1/1 from another port) never became the reply address: the setpoints
    # went to the simulator, not to the fuzzer (before: the simulator flew on held commands)
    assert c["link"].get("other_peer", 0) > 100, c["link"]
    # every command acted on the plant, at the step it was planned for (lockstep: one step per
    # state; before, a late answer stepped the plant once more and every later command acted late)
    ct = res["command_timing"]
    assert ct.get("found", 0) >= 0.98 * ct["rows"] and ct["at_mode"] >= 0.98, ct
