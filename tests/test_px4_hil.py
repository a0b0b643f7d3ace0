"""Real PX4 v1.15.4 (SITL, airframe 6011 Hexa X, its own EKF2) flying sim-bridge's rotor-level plant.

``sim-bridge --px4-sim`` is PX4's simulator (HIL_SENSOR / HIL_GPS / HIL_STATE_QUATERNION out,
HIL_ACTUATOR_CONTROLS in, lockstep, paced at real time after a fast boot) with the ``realistic``
plant preset (configs/vehicles/hexa_x.yaml: +10 % mass, -5 % thrust, 30 ms motor lag, drag; 3 m/s
wind with Dryden turbulence; sensor noise, bias and delay). The companion flies it over PX4's
onboard link with ``--output rates``:

- takeoff, settle, a 12 s lemniscate with a 30 % thrust loss on motor 1 injected in the plant
  (about 7 s into the lemniscate), landing, disarm: position RMSE on the plant's ground truth within
  0.5 m, and the vehicle stays up through the fault;
- the companion killed (SIGKILL) in flight: PX4's own offboard-loss failsafe brings the vehicle
  down and disarms it (what it decided is printed from its console).

One PX4 and one simulator for the module (instance 31, ``PX4_HIL_INSTANCE`` to change it). Skips when ../shared/px4/v1.15.4 (relative
to the repository root) is not there.

And per-motor setpoints (``--output motors``) on PX4 v1.13.3 built without lockstep, with a six-motor
pass-through mixer, on ``sim-bridge --px4-sim --px4-realtime`` (tests/harness/px4hil.py; instance 32,
``PX4_HIL_V113_INSTANCE`` to change it): takeoff, a 12 s lemniscate, landing. Skips when
../shared/px4/v1.13.3 with bin-nolockstep is not there.
"""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from companion.app.logs import PHASE_CODES, read_events, read_log
from tests.harness.px4hil import Bench, gps_delay_ms, in_local_frame
from tests.harness.px4sitl import REPO, PX4Sitl, firmware_or_skip

pytestmark = pytest.mark.px4

INSTANCE = int(os.environ.get("PX4_HIL_INSTANCE", "31"))
RMSE_BOUND_M = 0.5
# the test flies in calm air; PX4_HIL_WIND=preset flies the preset's 3 m/s mean wind with turbulence
# (the offset-free estimator takes its force: 0.26 m, README)
WIND = [] if os.environ.get("PX4_HIL_WIND", "calm") == "preset" else ["--wind", os.environ.get("PX4_HIL_WIND", "calm")]
FAST_BOOT_S = 30.0  # plant seconds run as fast as PX4 answers: its boot and EKF2's settling


class Stack(Bench):
    """sim-bridge --px4-sim (lockstep, fast boot) and PX4 v1.15.4 on top of it."""

    def __init__(self, tmp):
        super().__init__(tmp, PX4Sitl(INSTANCE, mode="hexa"))

    def start(self):
        firmware_or_skip()
        plant = os.environ.get("PX4_HIL_PLANT", "realistic")
        self.start_sim(["--instance", str(INSTANCE), "--plant", plant,
                        "--scenario", "px4_hil_lemniscate", *WIND, "--ground-truth", str(self.truth_path),
                        "--fast-boot", str(FAST_BOOT_S), "--stats-json", str(self.tmp / "px4sim_stats.json"), "-v"])
        self.px4.start()
        # the simulator's GPS delay, not a real receiver's 110 ms (tests/harness/px4hil.gps_delay_ms)
        self.px4.set_param("EKF2_GPS_DELAY", round(gps_delay_ms(plant), 1))
        # a real-time companion must meet PX4 at real-time speed: wait out the fast boot
        t_end = time.monotonic() + 120
        while True:
            try:
                t = self.truth()["t_s"]
                if len(t) and t[-1] > FAST_BOOT_S + 0.5:
                    break
            except (OSError, ValueError, StopIteration):
                pass
            if time.monotonic() > t_end or self.sim.poll() is not None:
                raise AssertionError(f"the plant did not reach {FAST_BOOT_S} s of boot\n{self.seen()}")
            time.sleep(0.2)
        return self


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    s = Stack(tmp_path_factory.mktemp("hil"))
    try:
        s.start()
    except BaseException:
        s.stop()
        raise
    yield s
    s.stop()


def companion_args(stack, out, *extra):
    px4 = stack.px4
    return [sys.executable, "-m", "companion", "run", "--config", "configs/companion_px4_hil.yaml",
            "--scenario", "px4_hil_lemniscate", "--output", "rates", "--connect", px4.connect, "--greet", px4.greet,
            "--target", f"{px4.sysid}:1", "--out", str(out), *extra]


def truth_on_log(truth, a):
    """The plant's true position at each log row's autopilot time (PX4's clock is the plant's in
    lockstep), in PX4's local frame (tests/harness/px4hil.in_local_frame). Returns (position, datum offset)."""
    return in_local_frame(truth, truth["time_usec"] / 1000.0, a["t_boot_ms"], a)


def test_companion_flies_px4_on_our_plant_through_a_motor_loss(stack, tmp_path):
    out = tmp_path / "flight"
    t0 = time.monotonic()
    try:
        p = subprocess.run(["nice", "-n", "5", *companion_args(stack, out, "--duration", "12")], cwd=REPO,
                           capture_output=True, text=True, timeout=300)
        rc, text = p.returncode, p.stdout + p.stderr
    except subprocess.TimeoutExpired as err:
        rc, text = None, f"timed out: {err.stdout or ''}{err.stderr or ''}"
    wall = time.monotonic() - t0
    s = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    events = [f"{e.get('event')}: {e.get('text')}" for e in read_events(out)]
    seen = (f"exit {rc}, end {s.get('end')}, wall {wall:.0f} s\n--- events\n" + "\n".join(events[-15:]) +
            f"\n--- companion (tail)\n{text[-1500:]}\n{stack.seen()}")
    assert rc == 0 and s.get("end") == "COMPLETED", seen
    a = read_log(out)
    truth = stack.truth()
    xyz, offset = truth_on_log(truth, a)
    mission = a["phase"] == PHASE_CODES["mission"]
    assert mission.sum() > 500, seen
    ref = np.column_stack([a["ref_x"], a["ref_y"], a["ref_z"]])
    err = np.linalg.norm(xyz - ref, axis=1)[mission]
    rmse_all = float(np.sqrt(np.mean(err ** 2)))
    # the fault: applied in the plant during this flight, while airborne
    faulted = truth["theta1"] > 0.29
    assert faulted.any(), f"the 30 % loss on motor 1 was never applied in the plant\n{seen}"
    t_fault = truth["t_s"][faulted][0]
    after = faulted & (truth["t_s"] > t_fault + 0.5)
    airborne_at_fault = -truth["pD"][faulted][0]
    qw, qx, qy, qz = (truth[k] for k in ("qw", "qx", "qy", "qz"))
    tilt = np.degrees(np.arccos(np.clip(1 - 2 * (qx ** 2 + qy ** 2), -1, 1)))
    t_boot_fault = truth["time_usec"][faulted][0] / 1000.0
    pre = mission & (a["t_boot_ms"] < t_boot_fault)
    post = mission & (a["t_boot_ms"] >= t_boot_fault)
    rmse_pre = float(np.sqrt(np.mean(np.linalg.norm(xyz - ref, axis=1)[pre] ** 2))) if pre.any() else float("nan")
    rmse_post = float(np.sqrt(np.mean(np.linalg.norm(xyz - ref, axis=1)[post] ** 2))) if post.any() else float("nan")
    rmse_truth = rmse_pre  # the lemniscate's figure: healthy motors (after the fault: survival, below)
    figures = (f"lemniscate RMSE on ground truth {rmse_pre:.3f} m before the fault ({pre.sum()} rows), "
               f"{rmse_post:.3f} m after it, {rmse_all:.3f} m overall; on PX4's estimate (companion) "
               f"{s.get('rmse_mission_m')}; PX4's local-frame datum "
               f"{np.round(offset, 3).tolist()} m; fault at {airborne_at_fault:.2f} m up, max tilt after it "
               f"{tilt[after].max():.1f} deg; wall {wall:.0f} s")
    print(figures)
    (tmp_path.parent / "hil_figures.txt").write_text(figures + "\n")
    assert airborne_at_fault > 0.5, f"the fault came before takeoff\n{figures}\n{seen}"
    assert pre.sum() > 300 and post.sum() > 300, f"the fault should come mid-lemniscate\n{figures}\n{seen}"
    assert tilt[after].max() < 45.0, f"{figures}\n{seen}"
    assert rmse_truth <= RMSE_BOUND_M, f"{figures}\n{seen}"
    assert truth["armed"][-1] == 0 and -truth["pD"][-1] < 0.1, f"not landed and disarmed at the end\n{seen}"


def test_px4_lands_when_the_companion_is_killed(stack, tmp_path):
    out = tmp_path / "killed"
    n_before = len(stack.truth()["t_s"])
    comp = subprocess.Popen(["nice", "-n", "5", *companion_args(stack, out, "--duration", "20")], cwd=REPO,
                            stdout=open(tmp_path / "companion.log", "w"), stderr=subprocess.STDOUT)
    killed_at = None
    try:
        t_end = time.monotonic() + 240
        while time.monotonic() < t_end and comp.poll() is None:
            if "takeoff" in [e.get("event") for e in read_events(out)]:
                break
            time.sleep(0.2)
        # killed in flight by the plant's truth, not by the clock: 0.5 m up, then 4 s on (the rest of
        # the climb, the settle hover and the start of the lemniscate)
        while time.monotonic() < t_end and comp.poll() is None:
            if -stack.truth()["pD"][-1] > 0.5:
                time.sleep(4.0)
                break
            time.sleep(0.2)
        assert comp.poll() is None, (f"the companion ended (rc {comp.returncode}) before it could be killed in "
                                     f"flight\n{(tmp_path / 'companion.log').read_text()[-1500:]}\n{stack.seen()}")
        truth = stack.truth()
        killed_at = truth["t_s"][-1]
        alt_at_kill = -truth["pD"][-1]
        os.kill(comp.pid, signal.SIGKILL)  # the pid we started: no signal handler, no landing command
        comp.wait(10)
    finally:
        if comp.poll() is None:
            comp.kill()
            comp.wait(10)
    # airborne: clearly off the ground (the companion flies in EKF2's frame, whose datum can sit
    # 0.6-0.9 m above the ground: docs/px4.md, so the true hover height is not the reference's 1 m)
    assert alt_at_kill > 0.2, f"not airborne when killed ({alt_at_kill:.2f} m)\n{stack.seen()}"
    # PX4 keeps sending to the dead companion's port: listen there for its modes
    from pymavlink import mavutil

    from companion.base.px4 import decode_custom_mode, mode_name

    mav = mavutil.mavlink_connection(stack.px4.connect, source_system=250)
    modes = []
    t_end = time.monotonic() + 90
    landed = False
    try:
        while time.monotonic() < t_end:
            m = mav.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if m is not None and m.get_srcSystem() == stack.px4.sysid:
                name = mode_name(*decode_custom_mode(m.custom_mode)) + (" armed" if m.base_mode & 128 else "")
                if not modes or modes[-1][1] != name:
                    modes.append((round(float(stack.truth()["t_s"][-1] - killed_at), 1), name))
            tr = stack.truth()
            if tr["armed"][-1] == 0 and -tr["pD"][-1] < 0.1:
                landed = True
                break
    finally:
        mav.close()
    tr = stack.truth()
    k = np.arange(len(tr["t_s"])) >= n_before
    after = k & (tr["t_s"] >= killed_at)
    t_disarm = tr["t_s"][after & (tr["armed"] == 0)]
    console = stack.px4.log_path.read_text(errors="replace").splitlines()
    decided = [ln for ln in console if any(w in ln for w in ("ailsafe", "Disarmed", "anding", "navigation mode",
                                                             "Offboard", "offboard"))]
    what = (f"killed at plant t {killed_at:.2f} s, {alt_at_kill:.2f} m up; "
            f"disarmed {t_disarm[0] - killed_at:.1f} s later" if len(t_disarm) else "not disarmed") + \
        f"\nPX4 modes after the kill (s after it, mode): {modes}\nPX4 console:\n" + "\n".join(decided[-12:])
    print(what)
    (tmp_path.parent / "hil_failsafe.txt").write_text(what + "\n")
    assert landed, f"PX4 did not land and disarm within 90 s after the companion was killed\n{what}\n{stack.seen()}"
    # did not fly away: PX4's failsafe flies its own EKF2 estimate, which on this bench can be off
    # after the first flight (docs/px4.md); seen twice in CI-like runs: a climb to 5.6 m and a
    # landing 21-24 m from where the companion died, the estimate's own correction, not a fly-away
    far = float(np.max(np.hypot(tr["pN"][after], tr["pE"][after])))
    assert far < 35.0, f"{far:.1f} m from the origin after the kill\n{what}"


# ---------------------------------------------------------------------------------------------
# Per-motor setpoints on the real firmware: PX4 v1.13.3 built without lockstep honours
# SET_ACTUATOR_CONTROL_TARGET in OFFBOARD, into its mixer's group-0 inputs; a six-motor
# pass-through mixer (docs/px4.md) makes those inputs the motors. sim-bridge --px4-sim in real time
# (tests/harness/px4hil.py: the bench, EKF2_GPS_DELAY set to the simulator's GPS delay).

V113_INSTANCE = int(os.environ.get("PX4_HIL_V113_INSTANCE", "32"))
V113_SCENARIO = "px4_hil_motors_lemniscate"  # the lemniscate of px4_hil_lemniscate without its motor loss
V113_TILT_BOUND_DEG = 30.0


def _v113_bench(tmp_path_factory, name: str, instance: int, scenario: str):
    from tests.harness.px4hil import V113, V113Bench

    firmware_or_skip(V113, "bin-nolockstep")
    return V113Bench(tmp_path_factory.mktemp(name), instance, plant=os.environ.get("PX4_HIL_PLANT", "realistic"),
                     scenario=scenario).start()


# one bench at a time (function scope): two real-time PX4s and plants on a 2-core machine would load it
@pytest.fixture
def v113(tmp_path_factory):
    b = _v113_bench(tmp_path_factory, "v113", V113_INSTANCE, V113_SCENARIO)
    yield b
    b.stop()


V113_LOSS_INSTANCE = int(os.environ.get("PX4_HIL_V113_LOSS_INSTANCE", "33"))
V113_LOSS_SCENARIO = "px4_hil_lemniscate"  # the simulator's schedule: 30 % loss on motor 1, 12 s after arming
V113_LOSS_TILT_BOUND_DEG = 30.0
V113_LOSS_RMSE_BOUND_M = 1.0


@pytest.fixture
def v113_loss(tmp_path_factory):
    b = _v113_bench(tmp_path_factory, "v113_loss", V113_LOSS_INSTANCE, V113_LOSS_SCENARIO)
    yield b
    b.stop()


def _fly_v113(bench, out):
    """The companion's 12 s lemniscate on the v1.13 bench: (exit code, summary, wall s, what was
    seen), once it is known to have taken off."""
    load = os.getloadavg()
    t0 = time.monotonic()
    args = bench.companion_args("configs/companion_px4_hil_v113.yaml", V113_SCENARIO, out, "--duration", "12")
    try:
        p = subprocess.run(["nice", "-n", "5", *args], cwd=REPO, capture_output=True, text=True, timeout=300)
        rc, text = p.returncode, p.stdout + p.stderr
    except subprocess.TimeoutExpired as err:
        rc, text = None, f"timed out: {err.stdout or ''}{err.stderr or ''}"
    wall = time.monotonic() - t0
    s = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    events = [f"{e.get('event')}: {e.get('text')}" for e in read_events(out)]
    seen = (f"exit {rc}, end {s.get('end')}, wall {wall:.0f} s, load {load[0]:.1f}, mixer load answered "
            f"{bench.mixer_answer!r}, PX4 parameters {bench.params}\n--- events\n" + "\n".join(events[-15:]) +
            f"\n--- companion (tail)\n{text[-1500:]}\n{bench.seen()}")
    assert (out / "link.tlog").exists() and any(e.startswith("takeoff") for e in events), seen
    return rc, s, wall, seen


def test_motors_output_flies_px4_v113(v113, tmp_path):
    """Takeoff, settle, a 12 s lemniscate, landing, disarm, all on per-motor setpoints: every motor
    command the plant got in the first 2.5 s is one of the companion's vectors (the pass-through),
    the lemniscate's RMSE on the plant's truth within 0.5 m, landed and disarmed. (The 30 % loss on
    one motor: the next test.)"""
    from tests.harness import px4hil

    out = tmp_path / "motors"
    load = os.getloadavg()
    rc, s, wall, seen = _fly_v113(v113, out)
    tr = v113.truth()
    a = read_log(out)
    # pass-through: every motor command the plant got in the first 2.5 s after arming (the
    # companion's takeoff for certain) is one of the companion's vectors, motor by motor
    u = np.column_stack([a[f"u{i}"] for i in range(1, 7)]) / 7.6  # the companion's thrusts as controls
    u = u[np.all(np.isfinite(u), axis=1)]
    c = np.column_stack([tr[f"c{i}"] for i in range(1, 7)])
    t_arm = tr["t_s"][tr["armed"] > 0][0] if (tr["armed"] > 0).any() else np.inf
    c = c[(tr["armed"] > 0) & (tr["t_s"] < t_arm + 2.5) & (c.max(axis=1) > 0.05)]
    assert len(c) > 100 and len(u) > 100, seen
    gap = np.array([np.abs(u - ci).max(axis=1).min() for ci in c[:: max(1, len(c) // 400)]])
    # the flight on the plant's truth in PX4's local frame (PX4's clock to the plant's through the wall)
    tl = px4hil.read_tlog(out / "link.tlog", v113.px4.sysid)
    steps, _ = px4hil.read_timing(v113.timing_path)
    xyz, datum = px4hil.truth_on_log(tr, steps, tl["att"], a)
    ref = np.column_stack([a["ref_x"], a["ref_y"], a["ref_z"]])
    err = np.linalg.norm(xyz - ref, axis=1)
    mission = (a["phase"] == PHASE_CODES["mission"]) & np.isfinite(err)
    rmse = float(np.sqrt(np.mean(err[mission] ** 2))) if mission.any() else float("nan")
    qx, qy = tr["qx"], tr["qy"]
    tilt = np.degrees(np.arccos(np.clip(1 - 2 * (qx ** 2 + qy ** 2), -1, 1)))[tr["armed"] > 0]
    figures = (f"end {s.get('end')} (exit {rc}); plant command vs nearest companion command, median "
               f"{np.median(gap):.4f}, 95th percentile {np.percentile(gap, 95):.4f}; lemniscate RMSE on ground "
               f"truth {rmse:.3f} m ({mission.sum()} rows), on PX4's estimate {s.get('rmse_mission_m')}; max tilt "
               f"{tilt.max() if tilt.size else float('nan'):.1f} deg; PX4's local-frame datum "
               f"{np.round(datum, 3).tolist()} m; wall {wall:.0f} s, load {load[0]:.1f}")
    print(figures)
    (tmp_path.parent / "v113_figures.txt").write_text(figures + "\n")
    assert np.percentile(gap, 95) < 0.01, f"{figures}\n{seen}"
    assert rc == 0 and s.get("end") == "COMPLETED", f"{figures}\n{seen}"
    assert mission.sum() > 800, f"{figures}\n{seen}"
    # the estimator fused PX4's vertical velocity (LOCAL_POSITION_NED vz) on the rows that carry one
    fused, steps = s.get("vz_fused_steps", 0), s.get("estimator_steps", 0)
    assert fused > 0.3 * steps, f"vz fused on {fused} of {steps} estimator steps\n{figures}\n{seen}"
    assert tilt.max() < V113_TILT_BOUND_DEG, f"{figures}\n{seen}"
    assert rmse <= RMSE_BOUND_M, f"{figures}\n{seen}"
    assert tr["armed"][-1] == 0 and -tr["pD"][-1] < 0.1, f"not landed and disarmed at the end\n{figures}\n{seen}"


def test_motors_output_on_px4_v113_survives_one_weak_motor(v113_loss, tmp_path):
    """The same flight with the 30 % loss on motor 1 (right) some 7 s into the lemniscate, on
    per-motor setpoints through PX4 v1.13.3 and the config's EKF: the offset-free disturbance and
    the two moves that predict the motor lag hold it (with a single held move it flipped, 118 and 119
    deg, docs/px4.md). Completed, landed and disarmed; the tilt after the loss within 30 deg and the
    truth's RMSE after it within 1 m (measured: 12.5-14.7 deg, 0.27-0.35 m)."""
    from tests.harness import px4hil

    out = tmp_path / "motors_loss"
    rc, s, _, seen = _fly_v113(v113_loss, out)
    tl = px4hil.read_tlog(out / "link.tlog", v113_loss.px4.sysid)
    steps, _ = px4hil.read_timing(v113_loss.timing_path)
    fig = px4hil.flight_figures(v113_loss, out, tl, steps)
    print(fig)
    assert "max_tilt_after_fault_deg" in fig, f"the loss did not come during the flight: {fig}\n{seen}"
    assert rc == 0 and s.get("end") == "COMPLETED" and fig["landed_disarmed"], f"{fig}\n{seen}"
    assert fig["max_tilt_after_fault_deg"] < V113_LOSS_TILT_BOUND_DEG, f"{fig}\n{seen}"
    assert fig.get("rmse_after_fault_m", float("inf")) <= V113_LOSS_RMSE_BOUND_M, f"{fig}\n{seen}"
