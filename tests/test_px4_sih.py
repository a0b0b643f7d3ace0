"""The companion against real PX4 v1.15.4 SITL with SIH (PX4's own quadrotor physics).

One PX4 instance for the module (booting to armable takes about 40 s on the 2-core machine; the
companion itself waits for it: streams, then system_status STANDBY). ``companion run --output
rates`` flies takeoff, the settle hover, a short lemniscate and the landing, disarms and exits 0
with a lemniscate RMSE within 0.5 m; ``--output motors`` (SET_ACTUATOR_CONTROL_TARGET, which
v1.15 ignores) is refused by name with exit 15, without flying; and a PX4 slowed to 0.9 of the
wall, as a loaded host slows it, is flown as well. Skips when ../shared/px4/v1.15.4 (relative to
the repository root) is not there.
"""
import json
import subprocess
import sys

import pytest

from tests.harness.processes import read_events
from tests.harness.px4sitl import REPO, px4_fixture

pytestmark = pytest.mark.px4

INSTANCE = 21
RMSE_BOUND_M = 0.5


@pytest.fixture(scope="module")
def px4():
    sitl = px4_fixture(INSTANCE)
    yield sitl
    sitl.stop()


def _run(px4, out, *extra, timeout=180):
    args = [sys.executable, "-m", "companion", "run", "--config", "configs/companion_px4_sih.yaml",
            "--connect", px4.connect, "--greet", px4.greet, "--target", f"{px4.sysid}:1", "--out", str(out), *extra]
    try:
        p = subprocess.run(["nice", "-n", "5", *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)
        rc, text = p.returncode, p.stdout + p.stderr
    except subprocess.TimeoutExpired as err:
        rc, text = None, f"timed out after {timeout} s: {err.stdout or ''}{err.stderr or ''}"
    summary = {}
    if (out / "summary.json").exists():
        summary = json.loads((out / "summary.json").read_text())
    return rc, text, summary


def _seen(rc, text, out, px4, summary) -> str:
    events = [f"{e.get('event')}: {e.get('text')}" for e in read_events(out)] if (out / "events.jsonl").exists() else []
    return (f"exit code {rc}; summary end {summary.get('end')} rmse {summary.get('rmse_mission_m')}\n"
            f"--- companion events (last 15)\n" + "\n".join(events[-15:]) +
            f"\n--- companion output (tail)\n{text[-1500:]}\n--- PX4 console (tail)\n{px4.console_tail(25)}")


def test_companion_flies_px4_sih_with_rates(px4, tmp_path):
    out = tmp_path / "flight"
    rc, text, s = _run(px4, out, "--output", "rates", "--scenario", "px4_sih_lemniscate", "--duration", "8")
    seen = _seen(rc, text, out, px4, s)
    assert rc == 0 and s.get("end") == "COMPLETED", seen
    kinds = [e["event"] for e in read_events(out)]
    for k in ("heartbeat", "streams", "offboard", "takeoff", "touchdown", "disarmed"):
        assert k in kinds, f"no {k!r} event\n{seen}"
    assert s["mission_rows"] > 100, seen  # positions fused during the mission (50 Hz for 8 s)
    assert s["rmse_mission_m"] <= RMSE_BOUND_M, seen
    assert s["late_rows"] < 0.05 * s["ticks"], seen  # rows on the estimator's grid, not dropped as late


def test_motors_output_is_refused_by_name_on_v115(px4, tmp_path):
    """PX4 >= 1.14 ignores SET_ACTUATOR_CONTROL_TARGET: OFFBOARD is accepted while disarmed, then
    the vehicle reports its pre-flight checks failing (no offboard signal). The companion names it
    and exits 15 without ever arming."""
    out = tmp_path / "motors"
    rc, text, s = _run(px4, out, "--output", "motors", "--scenario", "px4_sih_hover", "--duration", "2")
    seen = _seen(rc, text, out, px4, s)
    assert rc == 15 and s.get("end") == "SETPOINT_IGNORED", seen
    ev = {e["event"]: e for e in read_events(out)}
    assert "SET_ACTUATOR_CONTROL_TARGET" in ev["setpoint_ignored"]["text"], seen
    assert "takeoff" not in ev, seen


def test_companion_flies_a_px4_whose_clock_runs_slow(px4, tmp_path):
    """On a loaded CI host PX4 SITL's clock (lockstep with SIH) ran at 0.88-0.92 of the wall, and
    every flight went stale at its takeoff (exit 21): the companion followed a clock rate within
    5 % of the wall's only. Here PX4 is stopped 10 ms in every 100 ms, so its clock runs at about
    0.9 (less on a busy host); the SITL config's clock_rate_tolerance (0.25) follows it, and the
    hover completes without a stale step."""
    out = tmp_path / "slow"
    with px4.throttled(10.0, 100.0):
        rc, text, s = _run(px4, out, "--output", "rates", "--scenario", "px4_sih_hover", "--duration", "4")
    seen = _seen(rc, text, out, px4, s) + f"\nautopilot clock rate {s.get('autopilot_clock_rate')}"
    assert rc == 0 and s.get("end") == "COMPLETED", seen
    assert s["autopilot_clock_rate"] < 0.95, seen  # the throttle slowed PX4's clock
    kinds = [e["event"] for e in read_events(out)]
    assert "stale" not in kinds and "touchdown" in kinds, seen
